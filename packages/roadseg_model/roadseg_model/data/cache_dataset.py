"""`CacheDataset`: lazy torch dataset over one or more adi-prep HDF5 caches (docs/architecture.md, "Cache").

Per item, at the network size (h, w) (multiples of 32, default 384×1280):

- ``rgb`` (3, h, w) float32: bilinear (area when shrinking) resize, /255, ImageNet mean/std (reference §5);
- ``lidar`` (3, h, w) float32: the 3-channel ADI resized nearest; valid pixels normalised per channel as
  (v − mean_c) / std_c with ``AdiNorm`` (mean/std over the valid pixels of the training caches, computed by
  ``compute_adi_norm`` and stored in the run's config), empty pixels stay exactly 0;
- ``label`` (h, w) int64 nearest (1 road, 0 non-road, 255 ignore; all 255 when the cache has no labels);
- ``depth`` (1, h, w) float32 nearest (never blends a valid depth with an unknown 0); 0 = invalid;
- ``normals`` (3, h, w) float32 nearest and renormalised, ``normals_valid`` (1, h, w) bool nearest;
- ``frame_id``, ``category`` (str), ``index`` (position in the dataset), ``orig_size`` (2,) int64 (H, W).

With ``flip=True`` an item is mirrored left-right with probability 1/2, decided by (seed, epoch, index) so a
resumed run sees the same augmentation; the normals' x component is negated with it.

With ``raw=True`` (the training loader) an item is ``{'raw': ..., frame_id, category, index, orig_size}``: the
frame's arrays as stored (uint8 / float16 / bool at the stored size, no float conversion, no resize; the RGB image
resized and mirrored as uint8) and the nearest-resize maps; ``prepare_batch`` (roadseg_model.data.batch) turns a
collated batch of them into the tensors above on the training device, the same bit for bit. Per item that leaves
the decoding of the chunks (measured: ~25 ms of a KITTI-size frame's ~27 ms on one core, against 147 ms for
the per-item preparation at 384x1280). Items without ``raw`` are prepared the same way as a batch of one.

With ``decoded`` (per cache, the folder of its decoded cache or None: roadseg_model.data.decoded, checked against
its source when the dataset is made) the frame arrays of a raw item are copied out of the memory-mapped decoded
cache instead of decoded from the chunks: the same arrays, ~3.5 ms per KITTI-size item on one core.

h5py handles are opened lazily in the process that reads (so each DataLoader worker opens its own after fork)
and are never pickled. A cache is untrusted input: every cache is checked by ``input_guard.validate_cache``
(declared shapes, dtypes, chunking, counts, storage, links, names) when it is first opened, before anything is
read from it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import get_args

import cv2
import h5py
import numpy as np
import torch
from adi_prep import cache_format as fmt
from adi_prep.base.hdf5 import as_str
from torch.utils.data import Dataset

from roadseg_model.data.batch import BatchSpec, prepare_batch
from roadseg_model.data.cache_file import DataError, open_cache
from roadseg_model.data.decoded import array_specs, check_decoded, native_rows, open_arrays, source_stamp
from roadseg_model.fusion import InputMode

#: a raw item's arrays are named as the cache's per-frame datasets they are read from (cache_format)
LIDAR_KEYS = (fmt.ADI, fmt.ADI_VALID)
#: the targets' raw keys, in reading order (normals before normals_valid: a missing mask is derived from them)
TARGET_KEYS = (fmt.LABEL, fmt.DEPTH, fmt.NORMALS, fmt.NORMALS_VALID)
MODALITIES: tuple[InputMode, ...] = get_args(InputMode)


@dataclass(frozen=True)
class AdiNorm:
    """Per-channel mean and std of the ADI over valid pixels (t, t−1, t−2)."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def to_dict(self) -> dict:
        """JSON-able form (for config.json and checkpoints)."""
        return {"mean": list(self.mean), "std": list(self.std)}

    @staticmethod
    def from_dict(d: dict) -> AdiNorm:
        """Inverse of ``to_dict``."""
        m, s = (float(x) for x in d["mean"]), (float(x) for x in d["std"])
        return AdiNorm(_triple(m), _triple(s))


def _triple(values) -> tuple[float, float, float]:
    """Exactly three floats (per ADI channel)."""
    a, b, c = values
    return float(a), float(b), float(c)


def _check_cache(path: Path, f: h5py.File, need: Sequence[str], allow_incomplete: bool) -> np.ndarray:
    for name in need:
        if name not in f:
            raise DataError(f"{path}: dataset '{name}' is missing (see docs/architecture.md, Cache)")
    n = f[fmt.FRAME_IDS].shape[0]
    for name in need:
        if f[name].shape[0] != n:
            raise DataError(f"{path}: dataset '{name}' has {f[name].shape[0]} frames, frame_ids has {n}")
    if fmt.WRITTEN not in f:
        raise DataError(f"{path}: dataset 'written' is missing: not a cache adi-prep finished writing, or damaged")
    written = np.asarray(f[fmt.WRITTEN][:], bool)
    if not written.all() and not allow_incomplete:
        raise DataError(
            f"{path}: cache is incomplete ({int(written.sum())} of {n} frames written); "
            "finish it with adi-prep (it resumes) or allow incomplete caches"
        )
    return np.nonzero(written)[0]


def compute_adi_norm(paths: Sequence[str | Path], max_frames: int = 64) -> AdiNorm:
    """Per-channel mean/std of the ADI over valid pixels of up to ``max_frames`` evenly spaced frames."""
    s1 = np.zeros(3)
    s2 = np.zeros(3)
    n = np.zeros(3)
    frames = []
    for p in paths:
        with open_cache(p) as f:
            if fmt.ADI not in f or fmt.ADI_VALID not in f:
                raise DataError(f"{p}: dataset 'adi' or 'adi_valid' is missing")
            frames += [(p, i) for i in range(f[fmt.ADI].shape[0])]
    if not frames:
        raise DataError("no frame in the caches to compute ADI statistics from")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    by_file: dict = {}
    for k in pick:
        by_file.setdefault(frames[k][0], []).append(frames[k][1])
    for p, idx in by_file.items():
        with open_cache(p) as f:
            for i in idx:
                try:
                    adi = f[fmt.ADI][i].astype(np.float64)
                    val = f[fmt.ADI_VALID][i].astype(bool)
                except OSError as exc:
                    raise DataError(f"{p}: frame row {i} of 'adi' cannot be read: damaged cache ({exc})") from None
                for c in range(3):
                    v = adi[..., c][val[..., c]]
                    s1[c] += v.sum()
                    s2[c] += (v * v).sum()
                    n[c] += v.size
    n_safe = np.maximum(n, 1)
    mean = s1 / n_safe
    std = np.sqrt(np.maximum(s2 / n_safe - mean**2, 0.0))
    std = np.where(std > 1e-6, std, 1.0)
    return AdiNorm(_triple(float(x) for x in mean), _triple(float(x) for x in std))


def nearest_indices(src: int, dst: int) -> np.ndarray:
    """Source index of every destination index for a nearest resize (pixel centres aligned)."""
    return np.minimum(((np.arange(dst) + 0.5) * (src / dst)).astype(np.int64), src - 1)


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear (area when shrinking) resize of an (H, W, 3) uint8 image."""
    H, W = rgb.shape[:2]
    h, w = size
    if (H, W) == (h, w):
        return rgb
    interp = cv2.INTER_AREA if h < H and w < W else cv2.INTER_LINEAR
    return cv2.resize(rgb, (w, h), interpolation=interp)


def nearest_maps(native: tuple[int, int], size: tuple[int, int], flip: bool) -> dict[str, torch.Tensor]:
    """The nearest resize of a native (H, W) frame to ``size`` as a raw item's 'rows' (h,) and 'cols' (w,) source
    indices, the columns mirrored for a flipped item (resize, then flip: the per-item path's order)."""
    cols = nearest_indices(native[1], size[1])
    return {
        "rows": torch.from_numpy(nearest_indices(native[0], size[0])),
        "cols": torch.from_numpy(np.ascontiguousarray(cols[::-1]) if flip else cols),
    }


def frame_inputs(
    rgb: np.ndarray | None,
    adi: np.ndarray | None,
    adi_valid: np.ndarray | None,
    size: tuple[int, int],
    modality: InputMode,
    adi_norm: AdiNorm | None,
) -> dict[str, torch.Tensor]:
    """Network inputs (1, 3, h, w) of one native-size frame, prepared exactly as CacheDataset does ('rgb', 'lidar')."""
    use_rgb, use_lidar = "rgb" in modality, "lidar" in modality
    raw: dict[str, torch.Tensor] = {}
    if use_rgb:
        if rgb is None:
            raise ValueError("an RGB model needs the camera image")
        raw["rgb"] = torch.from_numpy(np.ascontiguousarray(resize_rgb(rgb, size)))[None]
    if use_lidar:
        if adi is None or adi_valid is None:
            raise ValueError("a LiDAR model needs the ADI and its valid mask")
        if adi_norm is None:
            raise ValueError("a LiDAR model needs the ADI normalisation of its training caches")
        maps = nearest_maps(adi.shape[:2], size, flip=False)
        raw.update({k: v[None] for k, v in maps.items()})
        raw["adi"] = torch.from_numpy(np.ascontiguousarray(adi))[None]
        raw["adi_valid"] = torch.from_numpy(np.ascontiguousarray(adi_valid, dtype=bool))[None]
    spec = BatchSpec(use_rgb, use_lidar, False, *(adi_norm.mean, adi_norm.std) if adi_norm else (None, None))
    return prepare_batch(raw, spec)


class CacheDataset(Dataset):
    """Frames of one or more HDF5 caches, resized to ``size``; see the module docstring for the items."""

    def __init__(
        self,
        paths: Sequence[str | Path],
        size: tuple[int, int] = (384, 1280),
        flip: bool = False,
        modality: InputMode = "rgb+lidar",
        adi_norm: AdiNorm | None = None,
        targets: bool = True,
        seed: int = 0,
        allow_incomplete: bool = False,
        raw: bool = False,
        decoded: Sequence[str | Path | None] | None = None,
    ) -> None:
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        h, w = int(size[0]), int(size[1])
        if h <= 0 or w <= 0 or h % 32 or w % 32:
            raise ValueError(f"size must be positive multiples of 32, got {h}x{w}")
        if not paths:
            raise DataError("no cache given")
        self.paths = [Path(p) for p in paths]
        if decoded is not None and len(decoded) != len(self.paths):
            raise ValueError(f"decoded: one folder (or None) per cache, got {len(decoded)} for {len(self.paths)}")
        self.decoded = [Path(d) if d is not None else None for d in (decoded or [None] * len(self.paths))]
        self.size = (h, w)
        self.flip = flip
        self.modality = modality
        self.targets = targets
        self.raw = raw
        self.seed = seed
        self.epoch = 0
        self.use_rgb = "rgb" in modality
        self.use_lidar = "lidar" in modality
        need = (
            [fmt.FRAME_IDS] + ([fmt.RGB] if self.use_rgb else []) + ([fmt.ADI, fmt.ADI_VALID] if self.use_lidar else [])
        )
        self.items: list[tuple[int, int]] = []
        self.frame_ids: list[str] = []
        self.categories: list[str] = []
        self.has: list[dict[str, bool]] = []
        self.native_sizes: list[tuple[int, int]] = []  # per item: the frame's own (H, W)
        self.lidar_modalities: list[str] = []  # per cache: 'adi' (LiDAR ADI, KITTI) or 'depth' (stereo, Cityscapes)
        self.array_shapes: list[tuple[int, int]] = []  # per cache: (H, W) of its frame arrays
        self.decoded_names: dict[int, list[str]] = {}  # per cache with a decoded one: the arrays it holds
        for ci, p in enumerate(self.paths):
            self._index_cache(ci, p, need, allow_incomplete)
        self.lidar_modality = self.lidar_modalities[0]  # what the model's "lidar" input is computed from
        for p, m in zip(self.paths, self.lidar_modalities, strict=True):
            if self.use_lidar and m != self.lidar_modality:
                raise DataError(
                    f"{p}: its second input has lidar_modality '{m}', {self.paths[0]} has "
                    f"'{self.lidar_modality}'; caches of LiDAR ADIs and of stereo depth cannot be mixed"
                )
        if self.use_lidar and adi_norm is None:
            adi_norm = compute_adi_norm(self.paths)
        self.adi_norm = adi_norm
        # raw items of every cache share one array size (collated in a batch): the largest of the caches
        self.stored_shape = (max(a[0] for a in self.array_shapes), max(a[1] for a in self.array_shapes))
        self.spec = BatchSpec(
            self.use_rgb,
            self.use_lidar,
            targets,
            adi_norm.mean if adi_norm else None,
            adi_norm.std if adi_norm else None,
        )
        self._files: dict[int, h5py.File] = {}
        self._arrays: dict[int, dict[str, np.ndarray]] = {}  # per cache: its decoded arrays, memory-mapped
        self._pid = os.getpid()

    def _index_cache(self, ci: int, p: Path, need: list[str], allow_incomplete: bool) -> None:
        """Append cache ``ci``'s usable frames (ids, categories, native sizes) and what it holds."""
        if not p.is_file():
            raise DataError(f"{p}: cache file not found")
        with open_cache(p) as f:
            rows = _check_cache(p, f, need, allow_incomplete)
            ids = [as_str(x) for x in f[fmt.FRAME_IDS][:]]
            cats = [as_str(x) for x in f[fmt.CATEGORIES][:]] if fmt.CATEGORIES in f else [""] * len(ids)
            ref = f[fmt.RGB] if fmt.RGB in f else f[fmt.ADI]
            # frames of different sizes are stored top-left in arrays of the largest size; image_size holds
            # each frame's own (H, W) (adi_prep.cache.writer)
            sizes = (
                np.asarray(f[fmt.IMAGE_SIZE][:], np.int64)
                if fmt.IMAGE_SIZE in f
                else np.tile([ref.shape[1], ref.shape[2]], (len(ids), 1))
            )
            self.has.append({k: k in f for k in (fmt.LABEL, fmt.DEPTH, fmt.NORMALS, fmt.NORMALS_VALID, fmt.CALIB)})
            self.lidar_modalities.append(as_str(f.attrs.get(fmt.ATTR_LIDAR_MODALITY, fmt.LIDAR_FROM_ADI)))
            self.array_shapes.append((int(ref.shape[1]), int(ref.shape[2])))
            folder = self.decoded[ci]
            if folder is not None:
                specs = array_specs(f)
                status, why = check_decoded(folder, source_stamp(p, f), specs)
                if status != "fresh":
                    raise DataError(f"{why}; rebuild it with `roadseg decode-cache {p} --out {folder.parent}`")
                self.decoded_names[ci] = [s.name for s in specs]
        for r in rows:
            self.items.append((ci, int(r)))
            self.frame_ids.append(ids[r])
            self.categories.append(cats[r])
            self.native_sizes.append((int(sizes[r][0]), int(sizes[r][1])))

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_files"] = {}
        state["_arrays"] = {}
        return state

    def set_epoch(self, epoch: int) -> None:
        """Epoch number for the flip decisions (call before each epoch's DataLoader iterator)."""
        self.epoch = int(epoch)

    def _this_process(self) -> None:
        """Forget the handles of another process (a forked worker never reuses its parent's)."""
        if os.getpid() != self._pid:
            self._files, self._arrays = {}, {}
            self._pid = os.getpid()

    def _file(self, ci: int) -> h5py.File:
        self._this_process()
        f = self._files.get(ci)
        if f is None:
            f = h5py.File(self.paths[ci], "r")
            self._files[ci] = f
        return f

    def close(self) -> None:
        """Close the file handles this process opened."""
        for f in self._files.values():
            f.close()
        self._files, self._arrays = {}, {}

    def flipped(self, index: int) -> bool:
        """Whether item ``index`` is mirrored in the current epoch."""
        if not self.flip:
            return False
        return bool(np.random.default_rng([self.seed, self.epoch, index]).random() < 0.5)

    def original(self, index: int) -> dict[str, np.ndarray]:
        """Native-size arrays of an item (label, depth, normals, normals_valid, rgb when present) for evaluation."""
        ci, r = self.items[index]
        f = self._file(ci)
        H, W = self.native_sizes[index]
        out: dict[str, np.ndarray] = {}
        for name in (fmt.LABEL, fmt.DEPTH, fmt.NORMALS, fmt.NORMALS_VALID, fmt.RGB):
            if name in f:
                out[name] = read_rows(f, name, r, H, W, self.paths[ci], self.frame_ids[index])
        return out

    def calib(self, index: int) -> dict[str, np.ndarray]:
        """P2, R0_rect, Tr_velo_to_cam, Tr_cam_to_road of an item (those the cache holds)."""
        ci, r = self.items[index]
        f = self._file(ci)
        if fmt.CALIB not in f:
            raise DataError(f"{self.paths[ci]}: group 'calib' is missing")
        return {k: np.asarray(f[fmt.CALIB][k][r], np.float64) for k in f[fmt.CALIB]}

    def source(self, index: int) -> tuple[Path, int]:
        """(cache path, row) of an item."""
        ci, r = self.items[index]
        return self.paths[ci], r

    def _meta(self, index: int) -> dict:
        """frame_id, category, index and orig_size of an item."""
        H, W = self.native_sizes[index]
        return {
            "frame_id": self.frame_ids[index],
            "category": self.categories[index],
            "index": index,
            "orig_size": torch.tensor([H, W], dtype=torch.int64),
        }

    def raw_item(self, index: int) -> dict[str, torch.Tensor]:
        """The compact arrays of an item (roadseg_model.data.batch): stored dtypes at the stored size, the RGB image
        resized and mirrored, the nearest-resize maps; targets filled as unknown where the cache has none."""
        ci, r = self.items[index]
        H, W = self.native_sizes[index]
        flip = self.flipped(index)
        dec = self._decoded_arrays(ci)
        f = self._file(ci) if dec is None else None
        held = dec if dec is not None else f

        def rd(key: str, padded: bool = True) -> np.ndarray:
            if dec is not None:  # a copy out of the memory-mapped decoded cache
                return native_rows(dec[key], r, (H, W), self.stored_shape) if padded else np.array(dec[key][r, :H, :W])
            if padded:
                return read_native(f, key, r, (H, W), self.stored_shape, self.paths[ci], self.frame_ids[index])
            return read_rows(f, key, r, H, W, self.paths[ci], self.frame_ids[index])

        raw: dict[str, torch.Tensor] = {"flip": torch.tensor(flip)}
        raw.update(nearest_maps((H, W), self.size, flip))
        if self.use_rgb:
            rgb = resize_rgb(rd(fmt.RGB, padded=False), self.size)
            raw["rgb"] = torch.from_numpy(np.ascontiguousarray(rgb[:, ::-1] if flip else rgb))
        keys = (list(LIDAR_KEYS) if self.use_lidar else []) + (list(TARGET_KEYS) if self.targets else [])
        for key in keys:
            raw[key] = torch.from_numpy(rd(key) if key in held else self._unknown(key, raw))  # type: ignore[operator]
        return raw

    def _decoded_arrays(self, ci: int) -> dict[str, np.ndarray] | None:
        """Cache ``ci``'s decoded arrays, memory-mapped in this process (None without a decoded cache)."""
        folder = self.decoded[ci]
        if folder is None:
            return None
        self._this_process()
        arrays = self._arrays.get(ci)
        if arrays is None:
            arrays = open_arrays(folder, self.decoded_names[ci])
            self._arrays[ci] = arrays
        return arrays

    def _unknown(self, key: str, raw: dict[str, torch.Tensor]) -> np.ndarray:
        """A target the cache does not hold, as the per-item path filled it: label 255, depth and normals 0, and
        normals_valid from the normals (norm > 0) when only that mask is missing."""
        shape = self.stored_shape
        if key == "label":
            return np.full(shape, 255, np.uint8)
        if key == "normals_valid":
            return np.linalg.norm(raw["normals"].numpy().astype(np.float32), axis=-1) > 0
        return np.zeros(shape + ((3,) if key == "normals" else ()), np.float16)

    def prepare_batch(self, batch: dict, device: str | torch.device = "cpu", non_blocking: bool = False) -> dict:
        """A collated batch of raw items with the prepared tensors (rgb, lidar, targets) on ``device`` in place of
        'raw'; the other entries (frame ids, indices, sizes) as they are."""
        out = {k: v for k, v in batch.items() if k != "raw"}
        out.update(prepare_batch(batch["raw"], self.spec, device, non_blocking))
        return out

    def __getitem__(self, index: int) -> dict:
        item = self._meta(index)
        raw = self.raw_item(index)
        if self.raw:
            item["raw"] = raw
            return item
        ready = prepare_batch({k: v[None] for k, v in raw.items()}, self.spec)
        item.update({k: v[0] for k, v in ready.items()})
        return item

    def describe(self) -> str:
        """One line: frames, caches, size, modality, ADI normalisation."""
        norm = json.dumps(self.adi_norm.to_dict()) if self.adi_norm else "-"
        return (
            f"{len(self)} frames from {len(self.paths)} cache(s), size {self.size[0]}x{self.size[1]}, "
            f"modality {self.modality}, ADI norm {norm}"
        )


def read_native(
    f: h5py.File, name: str, r: int, native: tuple[int, int], stored: tuple[int, int], path: Path, frame_id: str
) -> np.ndarray:
    """Frame ``r`` of a per-frame dataset in its stored dtype, its native (H, W) top-left in an array of the
    ``stored`` size (zeros around); damage is a DataError as in ``read_rows``."""
    H, W = native
    ds = f[name]
    out = np.zeros(tuple(stored) + tuple(ds.shape[3:]), ds.dtype)
    try:
        ds.read_direct(out, np.s_[r, :H, :W], np.s_[:H, :W])
    except (OSError, KeyError) as exc:
        raise DataError(
            f"{path}: dataset '{name}', frame {frame_id} (row {r}) cannot be read: damaged or "
            f"truncated cache ({exc}); `adi-prep inspect --verify` lists every damaged frame"
        ) from None
    return out


def read_rows(f: h5py.File, name: str, r: int, H: int, W: int, path: Path, frame_id: str) -> np.ndarray:
    """One frame of a per-frame dataset; a damaged chunk (checksum or decompression error) or a truncated file is
    a DataError naming the cache, the dataset and the frame."""
    try:
        return f[name][r, :H, :W]
    except (OSError, KeyError) as exc:
        raise DataError(
            f"{path}: dataset '{name}', frame {frame_id} (row {r}) cannot be read: damaged or "
            f"truncated cache ({exc}); `adi-prep inspect --verify` lists every damaged frame"
        ) from None


def cache_has_labels(path: str | Path, sample: int = 3) -> bool:
    """Whether a cache holds road labels: some evaluated pixel (0 or 1) in one of its first ``sample`` frames."""
    with open_cache(path) as f:
        if fmt.LABEL not in f:
            return False
        lab = f[fmt.LABEL]
        try:
            return any(bool((lab[i] != 255).any()) for i in range(min(sample, lab.shape[0])))
        except OSError as exc:
            raise DataError(f"{path}: dataset 'label' cannot be read: damaged cache ({exc})") from None
