"""The decoded training cache: an adi-prep cache's training arrays uncompressed, one memory-mapped .npy each.

Reading a KITTI-size frame from an adi-prep cache costs ~23-37 ms of LZF decoding on one core (measured per
dataset on this project's 2-core EPYC: adi 6.8-12.8 ms, normals 6.8-8.1, adi_valid 4.0-6.4, depth 2.6-3.4,
normals_valid 1.7-2.2, label 1.3, rgb (stored raw) 1.2), nearly all of a raw training item. A decoded cache
holds the same arrays as the source stores them (dtype, shape (N, H, W[, 3]), padding and fill values), so a
worker's read is a copy out of the page cache, shared by every worker and every run on the same machine.

Layout of a decoded cache, a folder ``<out>/<source stem>.decoded/``:

- ``<dataset>.npy`` for every frame array a raw item reads (:data:`TRAINING_ARRAYS`, those the source has):
  numpy's .npy format, opened with ``np.load(..., mmap_mode='r')``;
- ``decoded.json``: the format version, the arrays' shapes and dtypes, and the source's stamp
  (:class:`SourceStamp`: resolved path, size, mtime, a digest of its frame ids, written flags and image sizes,
  a digest of its preprocessing parameters); written last, so a folder without it was never finished.

The folder is built under a hidden ``.<name>.<pid>.partial`` beside it and renamed at the end
(adi_prep.base.atomic.replace_dir); an exception (Ctrl-C included) removes the partial folder, and a build
finds and removes those left by a killed process. A decoded cache is used only while its source is unchanged
(:func:`check_decoded`): a stale one (same source path, other stamp) or a damaged one is rebuilt by
:func:`ensure_decoded`, one made from another cache is refused, naming both. The metadata (frame ids, sizes,
calibration) and everything but the training arrays are still read from the source, which must stay in place.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
from adi_prep import cache_format as fmt
from adi_prep.base.atomic import fsync_dir, replace_dir, write_text
from adi_prep.base.hdf5 import as_str
from adi_prep.base.progress import Progress, open_bar

from roadseg_model.data.cache_file import DataError, open_cache

#: the layout described above
DECODED_FORMAT = 1
HEADER_NAME = "decoded.json"
SUFFIX = ".decoded"
#: the frame arrays a raw training item reads (CacheDataset.raw_item), in writing order
TRAINING_ARRAYS = (fmt.RGB, fmt.ADI, fmt.ADI_VALID, fmt.LABEL, fmt.DEPTH, fmt.NORMALS, fmt.NORMALS_VALID)
#: free space kept beyond the estimate before a build starts (the file system's own needs, other writers)
DISK_MARGIN_BYTES = 256 * 2**20

Status = Literal["fresh", "missing", "stale", "foreign", "damaged"]


@dataclass(frozen=True)
class SourceStamp:
    """What identifies a source cache's content: its resolved path, size, mtime (ns), a SHA-256 over its frame ids,
    written flags and image sizes, and one over its preprocessing parameters."""

    path: str
    size: int
    mtime_ns: int
    frames_sha256: str
    params_sha256: str

    def same_content(self, other: SourceStamp) -> bool:
        """Whether ``other`` stamps the same file content (the path aside: a moved cache keeps its decoded one)."""
        return (self.size, self.mtime_ns, self.frames_sha256, self.params_sha256) == (
            other.size,
            other.mtime_ns,
            other.frames_sha256,
            other.params_sha256,
        )

    def differences(self, other: SourceStamp) -> list[str]:
        """The fields in which ``other`` differs ('size 10 -> 12', ...), for the messages."""
        mine, theirs = asdict(self), asdict(other)
        return [f"{k} {mine[k]} -> {theirs[k]}" for k in mine if k != "path" and mine[k] != theirs[k]]


@dataclass(frozen=True)
class ArraySpec:
    """A decoded array: the source dataset's name, full shape (N, H, W[, 3]) and dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: str

    @property
    def nbytes(self) -> int:
        """Bytes of its data (the .npy header aside)."""
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


def _sha256(parts: Sequence[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(8, "little") + p)
    return h.hexdigest()


def source_stamp(path: str | Path, f: h5py.File) -> SourceStamp:
    """The stamp of the source cache ``path``, open as ``f``."""
    path = Path(path)
    st = path.stat()
    ids = [as_str(x).encode() for x in f[fmt.FRAME_IDS][:]]
    written = np.asarray(f[fmt.WRITTEN][:], bool).tobytes() if fmt.WRITTEN in f else b""
    sizes = np.asarray(f[fmt.IMAGE_SIZE][:], np.int64).tobytes() if fmt.IMAGE_SIZE in f else b""
    params = as_str(f.attrs.get(fmt.ATTR_PARAMS, "")).encode()
    frames = _sha256([*ids, written, sizes])
    return SourceStamp(str(path.resolve()), st.st_size, st.st_mtime_ns, frames, _sha256([params]))


def array_specs(f: h5py.File) -> list[ArraySpec]:
    """The decoded arrays of the source ``f``: those of TRAINING_ARRAYS it holds, at its shapes and dtypes."""
    return [ArraySpec(n, tuple(int(x) for x in f[n].shape), f[n].dtype.str) for n in TRAINING_ARRAYS if n in f]


def estimate_bytes(specs: Sequence[ArraySpec]) -> int:
    """Disk bytes of a decoded cache of these arrays (data plus one 128-byte .npy header each)."""
    return sum(s.nbytes + 128 for s in specs)


def decoded_folder(out_dir: str | Path, source: str | Path) -> Path:
    """Where the decoded cache of ``source`` lies under ``out_dir``: ``<out_dir>/<source stem>.decoded``."""
    return Path(out_dir) / f"{Path(source).stem}{SUFFIX}"


def _read_header(folder: Path) -> dict | None:
    """decoded.json of ``folder`` (None when there is none); a damaged one is a DataError naming it."""
    path = folder / HEADER_NAME
    if not path.is_file():
        return None
    try:
        header = json.loads(path.read_text())
        SourceStamp(**header["source"])
        return header
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: damaged decoded-cache header ({exc}); remove {folder} to rebuild it") from None


def _check_npy(path: Path, spec: ArraySpec) -> str | None:
    """Why the .npy at ``path`` is not ``spec``'s array (missing, other shape or dtype, truncated), or None."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(fh)
            offset = fh.tell()
    except (OSError, ValueError) as exc:
        return f"{path.name} cannot be read ({exc})"
    if tuple(shape) != spec.shape or dtype.str != spec.dtype or fortran:
        return f"{path.name} holds {dtype.str} {tuple(shape)}, the source {spec.dtype} {spec.shape}"
    if path.stat().st_size != offset + spec.nbytes:
        return f"{path.name} is {path.stat().st_size} bytes, {offset + spec.nbytes} expected (truncated?)"
    return None


def check_decoded(folder: str | Path, stamp: SourceStamp, specs: Sequence[ArraySpec]) -> tuple[Status, str]:
    """(status, why) of the decoded cache ``folder`` for the source stamped ``stamp`` with arrays ``specs``:
    'fresh' (usable), 'missing' (not built), 'stale' (built from this source path, which has changed since),
    'foreign' (built from another cache) or 'damaged' (arrays that do not match their header)."""
    folder = Path(folder)
    header = _read_header(folder)
    if header is None:
        return "missing", f"{folder}: no decoded cache (no {HEADER_NAME})"
    made_from = SourceStamp(**header["source"])
    if not made_from.same_content(stamp):
        changed = "; ".join(made_from.differences(stamp))
        if made_from.path != stamp.path:
            return "foreign", f"{folder} was decoded from {made_from.path}, not from {stamp.path} ({changed})"
        return "stale", f"{folder} is stale: its source {stamp.path} changed since it was decoded ({changed})"
    if header.get("format") != DECODED_FORMAT:
        return "stale", f"{folder}: decoded-cache format {header.get('format')!r}, this code reads {DECODED_FORMAT}"
    want = {s.name: s for s in specs}
    if sorted(header.get("arrays", {})) != sorted(want):
        return "stale", f"{folder}: holds {sorted(header.get('arrays', {}))}, the source {sorted(want)}"
    for spec in specs:
        why = _check_npy(folder / f"{spec.name}.npy", spec)
        if why:
            return "damaged", f"{folder}: {why}"
    return "fresh", f"{folder}: up to date with {stamp.path}"


def open_arrays(folder: str | Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The decoded arrays ``names`` of ``folder``, memory-mapped read-only (checked by check_decoded before)."""
    folder = Path(folder)
    try:
        return {n: np.load(folder / f"{n}.npy", mmap_mode="r") for n in names}
    except (OSError, ValueError) as exc:
        raise DataError(f"{folder}: decoded cache cannot be opened ({exc}); remove it to rebuild it") from None


def native_rows(arr: np.ndarray, r: int, native: tuple[int, int], stored: tuple[int, int]) -> np.ndarray:
    """Frame ``r`` of a decoded array as CacheDataset's read_native gives it: its native (H, W) top-left in a new
    array of the ``stored`` size, zeros around."""
    H, W = native
    if (H, W) == tuple(stored) == arr.shape[1:3]:
        return np.array(arr[r])
    out = np.zeros(tuple(stored) + arr.shape[3:], arr.dtype)
    out[:H, :W] = arr[r, :H, :W]
    return out


def _remove_leftovers(folder: Path) -> None:
    """Remove partial builds of ``folder`` whose process is gone (a kill left them)."""
    for p in folder.parent.glob(f".{folder.name}.*.partial"):
        try:
            pid = int(p.name.rsplit(".", 2)[1])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


def _check_space(folder: Path, need: int) -> None:
    """A DataError when the file system of ``folder`` has less than ``need`` bytes (and a margin) free."""
    free = shutil.disk_usage(folder).free
    if free < need + DISK_MARGIN_BYTES:
        raise DataError(
            f"{folder}: {need / 1e9:.2f} GB needed for the decoded cache, {free / 1e9:.2f} GB free; "
            "free space or give another folder"
        )


def _allocated_npy(path: Path, spec: ArraySpec) -> np.memmap:
    """A new .npy for ``spec`` memory-mapped for writing, its blocks allocated first (posix_fallocate where there is
    one: a full disk is an OSError here, not a SIGBUS while writing through the map)."""
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.dtype(spec.dtype), shape=spec.shape)
    if hasattr(os, "posix_fallocate"):
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, path.stat().st_size)
        finally:
            os.close(fd)
    return arr


def _decode_frames(f: h5py.File, source: Path, partial: Path, specs: Sequence[ArraySpec], bar) -> None:
    """Every frame of every array of ``f`` decoded into ``partial``/<name>.npy, flushed and fsync'ed."""
    arrays = {s.name: _allocated_npy(partial / f"{s.name}.npy", s) for s in specs}
    n = specs[0].shape[0] if specs else 0
    ids = f[fmt.FRAME_IDS]
    for r in range(n):
        for s in specs:
            try:
                f[s.name].read_direct(arrays[s.name], np.s_[r], np.s_[r])
            except (OSError, KeyError) as exc:
                raise DataError(
                    f"{source}: dataset '{s.name}', frame {as_str(ids[r])} (row {r}) cannot be read: damaged or "
                    f"truncated cache ({exc}); nothing was decoded; `adi-prep inspect --verify` lists every "
                    "damaged frame"
                ) from None
        bar.update(1)
    for s in specs:
        arrays[s.name].flush()
        fd = os.open(partial / f"{s.name}.npy", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    del arrays


def build_decoded(
    source: str | Path, folder: str | Path, progress: Progress | None = None, say: Callable[[str], None] = print
) -> Path:
    """Decode the training arrays of ``source`` into the decoded cache ``folder`` (replacing one there), atomically:
    the disk size is said before writing, refused when the file system lacks it; returns ``folder``."""
    source, folder = Path(source), Path(folder)
    try:
        return _build(source, folder, progress, say)
    except OSError as exc:  # no permission, disk full, ...: nothing is left behind
        raise DataError(f"{folder}: the decoded cache of {source} cannot be written ({exc})") from None


def _build(source: Path, folder: Path, progress: Progress | None, say: Callable[[str], None]) -> Path:
    """build_decoded's steps (OSError for the file system's refusals)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(folder)
    with open_cache(source) as f:
        stamp, specs = source_stamp(source, f), array_specs(f)
        n = int(f[fmt.FRAME_IDS].shape[0])
        need = estimate_bytes(specs)
        say(
            f"decoding {source} into {folder}: {n} frames x {need / max(n, 1) / 1e6:.2f} MB = {need / 1e9:.2f} GB "
            f"uncompressed ({shutil.disk_usage(folder.parent).free / 1e9:.1f} GB free)"
        )
        _check_space(folder.parent, need)
        partial = folder.with_name(f".{folder.name}.{os.getpid()}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir()
        try:
            with open_bar(progress, f"decoding {source.name}", n) as bar:
                _decode_frames(f, source, partial, specs, bar)
            if source_stamp(source, f) != stamp:
                raise DataError(f"{source}: changed while it was being decoded into {folder}; run again")
            header = {
                "format": DECODED_FORMAT,
                "source": asdict(stamp),
                "arrays": {s.name: {"shape": list(s.shape), "dtype": s.dtype} for s in specs},
            }
            write_text(partial / HEADER_NAME, json.dumps(header, indent=1))
            fsync_dir(partial)
            replace_dir(partial, folder)
        finally:
            shutil.rmtree(partial, ignore_errors=True)
    return folder


def ensure_decoded(
    sources: Sequence[str | Path],
    out_dir: str | Path,
    progress: Progress | None = None,
    say: Callable[[str], None] = print,
) -> list[Path]:
    """The decoded cache of each source under ``out_dir`` (decoded_folder): a fresh one reused, a missing or stale
    or damaged one (re)built, one made from another cache refused with a DataError naming both."""
    folders = [decoded_folder(out_dir, s) for s in sources]
    seen: dict[Path, Path] = {}
    for s, d in zip(sources, folders, strict=True):
        if d in seen and Path(seen[d]).resolve() != Path(s).resolve():
            raise DataError(f"{s} and {seen[d]} would share the decoded cache {d} (same file name): rename one")
        seen[d] = Path(s)
    for s, d in zip(sources, folders, strict=True):
        with open_cache(s) as f:
            status, why = check_decoded(d, source_stamp(s, f), array_specs(f))
        if status == "fresh":
            say(f"decoded cache {d}: up to date with {s}")
            continue
        if status == "foreign":
            raise DataError(f"{why}; remove it or give another decoded folder")
        if status != "missing":
            say(f"{why}: rebuilding it")
        build_decoded(s, d, progress, say)
    return folders
