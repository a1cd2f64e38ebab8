"""Cityscapes split -> HDF5 cache: RGB, a depth-derived second input, depth and normal targets, road labels.

The cache has the KITTI layout of docs/architecture.md (written by :class:`CacheWriter`, so resuming, the
``.partial`` file and the atomic rename are the same as for ``adi-prep kitti``/``road``), with root attribute
``lidar_modality = "depth"``: the model's "lidar" input is computed from stereo depth, not from a LiDAR.

Per frame (readers.cityscapes for the formats):

1. depth from disparity: d = (p − 1)/256 for p > 1, depth = baseline · fx / d; p = 0 (and p = 1) invalid, and
   depths beyond ``max_depth_m`` (default 100 m: d = 4.7 px on the real rig, where ±0.25 px of matching error is
   already ±5 %) are left out as unreliable;
2. resolution: ``full`` keeps the files' size (1024 x 2048 on the real set); ``half`` halves it (512 x 1024):
   RGB by area averaging; depth per 2 x 2 block = the nearest valid depth (the z-buffer rule of the LiDAR
   projection: the visible surface wins, no depth is blended across an object border); labels = the majority
   of the block's four labels, a tie for the majority -> 255; intrinsics scaled with pixel centres on integer
   coordinates (fx/2, (u0 + ½)/2 − ½);
3. points: every valid pixel back-projected, x_S = (u − u0) z/fx, y_S = (v − v0) z/fy, z_S = z, then rotated
   (not translated) into the level frame L: origin at the camera, axes of the vehicle frame (x forward, y left,
   z up), with the extrinsic rotation of the camera file.  L plays the role of the Velodyne frame of frame t:
   its z is the altitude of the ADI and its origin the sensor from which ranges are measured;
4. second input (``adi`` datasets): the paper's ADI formula (reference.md §4, adi_prep.adi.formula) over the
   dense points, with the same window, 3-D test and scaling, stored like KITTI's *standard* ADI (the same image
   in all three channels, as for a frame without earlier scans); ``adi_valid`` = valid depth.  Scaling: the ADI
   is in metres of altitude per pixel, and a vertical surface at range r gives V ≈ r / f, so the same surface
   gives a smaller V at a longer focal length.  To keep values comparable with KITTI ADIs, V is scaled by
   ``scale_m_per_px · focal_ref_px / fx`` (focal_ref_px = 721.5377, KITTI's P_rect_02): the image at half
   resolution (fx ≈ 1131) saturates for a wall at the same range as a KITTI ADI does;
5. targets: depth = the camera z at the cache resolution (0 = unknown); normals = the PCA plane normal of the
   3-D window neighbours (the method of adi_prep.adi.targets, same tests, with a 7 x 7 window because the
   points are dense: 48 neighbours instead of a LiDAR's sparse beams; measured on a synthetic 512 x 1024 frame
   with 0.15 px of disparity noise: 5 x 5 gives valid normals on 11 % of the depth pixels at a median error of
   5.8 deg, 7 x 7 19 % at 3.2 deg, 9 x 9 21 % at 2.1 deg for 1.6 x the time), in the camera frame (x right,
   y down, z forward), facing the camera; stereo noise grows with z^2, so far surfaces fail the flatness test
   and have no normal; label: gtFine id 7 (road) -> 1, ids 0..3 (unlabeled, ego vehicle,
   rectification border, out of roi) -> 255, all other ids -> 0; test split (no gtFine): all 255;
6. calibration: P2 = [K | 0] at the cache resolution, R0_rect = I, Tr_velo_to_cam = optical frame <- L (a
   rotation), Tr_cam_to_road from the extrinsic under a flat-road assumption (the road is the vehicle frame's
   z = 0 plane; road axes x right, y down, z forward, origin at the camera's foot, so the camera sits at
   Y = −z of the camera file), which lets ``roadseg eval --bev`` run; the perspective metrics need none of it.

The dense ADI and normals are vectorised over whole shifted images (no per-point index arrays: a dense
512 x 1024 image has 0.5 M points and 19 M window pairs); tests check them against the sparse library versions
(adi_values, adi_values_reference, normals_image) on the same points.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from adi_prep.adi.formula import AdiParams, half_window_offsets, scale_adi
from adi_prep.adi.targets import NormalParams, symmetric_eig3
from adi_prep.cache.pipeline import PipelineError, RunSummary, frame_handler, parse_shard
from adi_prep.cache.writer import CacheWriter, FrameRecord
from adi_prep.geometry.projection import Projection
from adi_prep.readers.cityscapes import (
    LABEL_IGNORE,
    R_OPTICAL_CAMERA,
    CityscapesCamera,
    CityscapesDataset,
    CityscapesFrame,
    disparity_to_depth,
    road_label_from_ids,
)
from adi_prep.readers.errors import KittiFormatError

RESOLUTIONS = ("half", "full")
CITY_SPLITS = ("train", "val", "test")
KITTI_FOCAL_PX = 721.5377  # P_rect_02[0, 0] of 2011_09_26: the focal length the ADI scale was chosen for
LIDAR_MODALITY = "depth"
DENSE_NORMAL_WINDOW = 7  # px: 48 neighbours of dense points (the LiDAR default, 15 x 15, is for sparse beams)


def dense_normal_params() -> NormalParams:
    """The normal parameters for dense stereo points: the LiDAR ones with a 7 x 7 window."""
    return NormalParams(window_h=DENSE_NORMAL_WINDOW, window_w=DENSE_NORMAL_WINDOW)


@dataclass(frozen=True)
class CityPrepConfig:
    """Every parameter that changes a Cityscapes cache's content (stored as its ``params``)."""

    resolution: str = "half"
    max_depth_m: float = 100.0
    focal_ref_px: float = KITTI_FOCAL_PX
    adi: AdiParams = field(default_factory=AdiParams)
    normals: NormalParams = field(default_factory=dense_normal_params)

    def __post_init__(self) -> None:
        if self.resolution not in RESOLUTIONS:
            raise ValueError(f"resolution must be one of {RESOLUTIONS}, got {self.resolution!r}")
        if not self.max_depth_m > 0 or not self.focal_ref_px > 0:
            raise ValueError("max_depth_m and focal_ref_px must be > 0")

    def to_dict(self) -> dict:
        """The ``params`` JSON of the cache."""
        out = {
            "dataset": "cityscapes",
            "resolution": self.resolution,
            "max_depth_m": self.max_depth_m,
            "adi_focal_ref_px": self.focal_ref_px,
            "lidar_modality": LIDAR_MODALITY,
            "second_input": "standard ADI (paper formula) of the back-projected stereo depth in all three "
            "channels; altitude = z of the level camera frame; scale x focal_ref_px / fx",
            "depth": "baseline * fx / ((p - 1) / 256), p > 1; half resolution: nearest valid depth per 2x2",
            "label": "gtFine id 7 -> 1, ids 0..3 -> 255, else 0; half resolution: 2x2 majority, tie -> 255",
            "normals_method": "PCA of 3-D window neighbours of the dense points, camera frame, facing the camera",
        }
        out.update({f"adi_{k}": v for k, v in asdict(self.adi).items()})
        out.update({f"normals_{k}": v for k, v in asdict(self.normals).items()})
        return out


# ---- resolution -------------------------------------------------------------------------------------------------
def half_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H//2, W//2, 3) by 2 x 2 area averaging."""
    h, w = rgb.shape[0] // 2, rgb.shape[1] // 2
    return cv2.resize(np.ascontiguousarray(rgb[: 2 * h, : 2 * w]), (w, h), interpolation=cv2.INTER_AREA)


def _blocks(a: np.ndarray) -> np.ndarray:
    """(H, W) -> (H//2, W//2, 4): the four pixels of each 2 x 2 block."""
    h, w = a.shape[0] // 2, a.shape[1] // 2
    b = a[: 2 * h, : 2 * w].reshape(h, 2, w, 2).transpose(0, 2, 1, 3)
    return b.reshape(h, w, 4)


def half_depth(depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest valid depth of each 2 x 2 block (0 and invalid where the block has none)."""
    d = np.where(valid, depth, np.inf).astype(np.float32)
    m = _blocks(d).min(axis=-1)
    ok = np.isfinite(m)
    return np.where(ok, m, np.float32(0.0)).astype(np.float32), ok


def half_label(label: np.ndarray) -> np.ndarray:
    """Majority of each 2 x 2 block's labels (values 0, 1, 255); a tie for the most votes -> 255."""
    b = _blocks(np.asarray(label))
    values = np.array([0, 1, LABEL_IGNORE], dtype=np.uint8)
    counts = np.stack([(b == v).sum(axis=-1) for v in values], axis=-1)  # (h, w, 3)
    top = counts.max(axis=-1)
    winners = (counts == top[..., None]).sum(axis=-1)
    out = values[np.argmax(counts, axis=-1)]
    return np.where(winners == 1, out, np.uint8(LABEL_IGNORE)).astype(np.uint8)


# ---- points -----------------------------------------------------------------------------------------------------
def R_level_optical(camera: CityscapesCamera) -> np.ndarray:
    """3x3 rotation optical frame S -> level frame L (vehicle axes at the camera): R_VC · R_SC^T."""
    return camera.R_vehicle_camera() @ R_OPTICAL_CAMERA.T


def back_project(depth: np.ndarray, valid: np.ndarray, camera: CityscapesCamera) -> np.ndarray:
    """(H, W, 3) float32 points in the level frame L (module doc, step 3); 0 where invalid."""
    H, W = depth.shape
    z = np.where(valid, depth, 0.0).astype(np.float64)
    u = np.arange(W, dtype=np.float64)[None, :]
    v = np.arange(H, dtype=np.float64)[:, None]
    xs = (u - camera.u0) * z / camera.fx
    ys = (v - camera.v0) * z / camera.fy
    pts = np.stack([xs, ys, z], axis=-1) @ R_level_optical(camera).T
    return np.where(valid[..., None], pts, 0.0).astype(np.float32)


def dense_projection(points: np.ndarray, valid: np.ndarray, depth: np.ndarray) -> Projection:
    """The valid pixels as a :class:`Projection` (one point per pixel, pixel order): for the sparse oracles."""
    H, W = valid.shape
    v, u = np.nonzero(valid)
    return Projection(
        u=u.astype(np.int32),
        v=v.astype(np.int32),
        xyz=points[v, u].astype(np.float32),
        depth=depth[v, u].astype(np.float32),
        index=np.arange(v.shape[0], dtype=np.int64),
        height=H,
        width=W,
    )


def _pair_slices(dy: int, dx: int, H: int, W: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices of p (the centre) and q = p + (dy, dx) over the pixels where both lie inside the image."""
    rows_p, rows_q = slice(0, H - dy), slice(dy, H)
    if dx >= 0:
        cols_p, cols_q = slice(0, W - dx), slice(dx, W)
    else:
        cols_p, cols_q = slice(-dx, W), slice(0, W + dx)
    return (rows_p, cols_p), (rows_q, cols_q)


def _dense_pairs(
    points: np.ndarray, valid: np.ndarray, window_h: int, window_w: int, max_3d_dist_m: float, max_3d_dist_rel: float
):
    """Yield (dy, dx, p-slices, q-slices, ok, diffs) per half-window offset: the correlated pairs of the 3-D test.

    The test is the one of adi_prep.adi.formula.window_pairs, |X_p − X_q| <= a + b (r_p + r_q)/2, in float32 in
    the same order of operations, so both find the same pairs.
    """
    H, W = valid.shape
    cols = [np.ascontiguousarray(points[..., c]) for c in range(3)]
    r = np.sqrt(cols[0] * cols[0] + cols[1] * cols[1] + cols[2] * cols[2])
    a = np.float32(max_3d_dist_m)
    b = np.float32(0.5 * max_3d_dist_rel)
    for dy, dx in half_window_offsets(window_h, window_w):
        dy, dx = int(dy), int(dx)
        if dy >= H or abs(dx) >= W:
            continue
        sp, sq = _pair_slices(dy, dx, H, W)
        diffs = [cols[c][sq] - cols[c][sp] for c in range(3)]
        d2 = diffs[0] * diffs[0]
        d2 += diffs[1] * diffs[1]
        d2 += diffs[2] * diffs[2]
        thr = a + b * (r[sp] + r[sq])
        ok = valid[sp] & valid[sq] & (d2 <= thr * thr)
        yield dy, dx, sp, sq, ok, diffs


def dense_adi_values(points: np.ndarray, valid: np.ndarray, params: AdiParams | None = None) -> np.ndarray:
    """Unscaled V (m/px, (H, W) float32, 0 where invalid) of dense points: the paper's formula (reference.md §4)."""
    params = params or AdiParams()
    H, W = valid.shape
    sums = np.zeros((H, W), dtype=np.float64)
    cnt = np.zeros((H, W), dtype=np.int32)
    z = np.ascontiguousarray(points[..., 2])
    for dy, dx, sp, sq, ok, _ in _dense_pairs(
        points, valid, params.window_h, params.window_w, params.max_3d_dist_m, params.max_3d_dist_rel
    ):
        inv = np.float32(1.0 / np.sqrt(dy * dy + dx * dx))
        val = np.where(ok, np.abs(z[sp] - z[sq]) * inv, np.float32(0.0))
        sums[sp] += val
        sums[sq] += val
        cnt[sp] += ok
        cnt[sq] += ok
    out = np.zeros((H, W), dtype=np.float32)
    has = cnt > 0
    out[has] = sums[has] / cnt[has]
    return out


def dense_adi(
    points: np.ndarray,
    valid: np.ndarray,
    fx: float,
    params: AdiParams | None = None,
    focal_ref_px: float = KITTI_FOCAL_PX,
) -> np.ndarray:
    """Scaled ADI (H, W) float32 in [0, 1]: V / (scale_m_per_px · focal_ref_px / fx), clipped (module doc, step 4)."""
    params = params or AdiParams()
    scaled = AdiParams(
        window_h=params.window_h,
        window_w=params.window_w,
        max_3d_dist_m=params.max_3d_dist_m,
        max_3d_dist_rel=params.max_3d_dist_rel,
        scale_m_per_px=params.scale_m_per_px * focal_ref_px / float(fx),
        min_depth=params.min_depth,
    )
    img = scale_adi(dense_adi_values(points, valid, params), scaled)
    return np.where(valid, img, np.float32(0.0))


def dense_normals(
    points: np.ndarray, valid: np.ndarray, R_optical_level: np.ndarray, params: NormalParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals (H, W, 3) float32 in the optical frame, facing the camera, and their mask (module doc, step 5).

    The computation of adi_prep.adi.targets.point_normals over dense images: window neighbours that pass the
    3-D test plus the centre, covariance, eigenvector of the smallest eigenvalue (symmetric_eig3), the same
    planarity and curvature tests; then rotated by ``R_optical_level`` and turned toward the camera (n · p < 0).
    """
    params = params or dense_normal_params()
    H, W = valid.shape
    # float32 sums (each of at most window_h * window_w offsets of a few metres), the covariance in float64
    cnt = np.ones((H, W), dtype=np.float32)  # the centre
    s1 = [np.zeros((H, W), np.float32) for _ in range(3)]
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    s2 = {ij: np.zeros((H, W), np.float32) for ij in pairs}
    for _, _, sp, sq, ok, d in _dense_pairs(
        points, valid, params.window_h, params.window_w, params.max_3d_dist_m, params.max_3d_dist_rel
    ):
        okf = ok.astype(np.float32)
        cnt[sp] += okf
        cnt[sq] += okf
        dm = [d[c] * okf for c in range(3)]
        for c in range(3):
            s1[c][sp] += dm[c]
            s1[c][sq] -= dm[c]
        for i, j in pairs:
            w = dm[i] * dm[j]
            s2[i, j][sp] += w
            s2[i, j][sq] += w
    idx = np.flatnonzero(valid.ravel() & (cnt.ravel() >= params.min_points))
    c = cnt.ravel()[idx].astype(np.float64)
    m1 = [s.ravel()[idx] / c for s in s1]
    l0, l1, l2, vec = symmetric_eig3(*(s2[i, j].ravel()[idx] / c - m1[i] * m1[j] for i, j in pairs))
    ok = (c >= params.min_points) & (l2 > 0) & (l1 >= params.min_planarity * l2)
    ok &= l0 <= params.max_curvature * np.maximum(l1, 1e-30)
    R = np.asarray(R_optical_level, dtype=np.float64)
    n = vec @ R.T
    p = points.reshape(-1, 3)[idx].astype(np.float64) @ R.T
    n[np.einsum("ij,ij->i", n, p) > 0] *= -1.0
    n[~ok] = 0.0
    img = np.zeros((H * W, 3), dtype=np.float32)
    mask = np.zeros(H * W, dtype=bool)
    img[idx] = n
    mask[idx] = ok
    return img.reshape(H, W, 3), mask.reshape(H, W)


def road_plane_transform(camera: CityscapesCamera) -> np.ndarray:
    """4x4 Tr_cam_to_road (optical frame -> road frame) under the flat-road assumption of the module doc, step 6."""
    T_vs = camera.T_vehicle_optical()
    T_rv = np.eye(4)
    T_rv[:3, :3] = R_OPTICAL_CAMERA  # road axes: x right = -y_V, y down = -z_V, z forward = x_V
    T_rv[:3, 3] = -R_OPTICAL_CAMERA @ np.array([camera.x, camera.y, 0.0])
    return T_rv @ T_vs


# ---- one frame --------------------------------------------------------------------------------------------------
def compute_city_frame(frame: CityscapesFrame, config: CityPrepConfig) -> FrameRecord:
    """Read one frame's files and compute everything the cache holds for it (module doc)."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    data = frame.read()
    rgb, camera, ids = data["rgb"], data["camera"], data["label_ids"]
    depth, valid = disparity_to_depth(data["disparity"], camera.baseline, camera.fx)
    label = road_label_from_ids(ids) if ids is not None else np.full(depth.shape, LABEL_IGNORE, np.uint8)
    timings["reading"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    if config.resolution == "half":
        rgb = half_rgb(rgb)  # an odd last row / column is dropped: the origin stays, the scale is exactly 1/2
        depth, valid = half_depth(depth, valid)
        label = half_label(label)
        camera = camera.scaled(0.5, 0.5)
    valid &= depth <= np.float32(config.max_depth_m)
    depth = np.where(valid, depth, np.float32(0.0))
    points = back_project(depth, valid, camera)
    timings["points"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    adi1 = dense_adi(points, valid, camera.fx, config.adi, config.focal_ref_px)
    adi = np.repeat(adi1[..., None], 3, axis=2)
    adi_valid = np.repeat(valid[..., None], 3, axis=2)
    timings["adi"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    R_sl = R_level_optical(camera).T
    normals, normals_valid = dense_normals(points, valid, R_sl, config.normals)
    timings["targets"] = time.perf_counter() - t3
    P2 = np.hstack([camera.K, np.zeros((3, 1))])
    T_sl = np.eye(4)
    T_sl[:3, :3] = R_sl
    return FrameRecord(
        rgb=rgb,
        adi=adi.astype(np.float16),
        adi_valid=adi_valid,
        depth=depth.astype(np.float16),
        normals=normals.astype(np.float16),
        normals_valid=normals_valid,
        label=label,
        P2=P2,
        R0_rect=np.eye(4),
        Tr_velo_to_cam=T_sl,
        Tr_cam_to_road=road_plane_transform(camera),
        timings=timings,
        problems=[],
    )


# ---- the run ----------------------------------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(config: CityPrepConfig) -> None:
    _WORKER["config"] = config


def _worker_run(item: tuple[int, CityscapesFrame]):
    slot, frame = item
    try:
        return slot, compute_city_frame(frame, _WORKER["config"]), None
    except KittiFormatError as exc:
        return slot, None, exc


def _png_size(path: Path) -> tuple[int, int]:
    """(H, W) from a PNG header without decoding."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        raise KittiFormatError(path, "not a PNG file")
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def run_cityscapes(
    root: str | Path,
    split: str,
    out: str | Path,
    config: CityPrepConfig | None = None,
    shard: str | None = None,
    workers: int = 1,
    skip_bad: bool = False,
    overwrite: bool = False,
    progress: Callable[[int], object] | None = None,
    compression: str = "lzf",
) -> RunSummary:
    """`adi-prep cityscapes`: one split -> one cache (resumable; the first bad frame stops unless ``skip_bad``)."""
    config = config or CityPrepConfig()
    if split not in CITY_SPLITS:
        raise ValueError(f"split must be one of {CITY_SPLITS}, got {split!r}")
    try:
        dataset = CityscapesDataset(root, split)
        si, sn = parse_shard(shard)
        frames = [f for j, f in enumerate(dataset) if j % sn == si]
        if not frames:
            raise PipelineError(dataset.root, f"no frames in split {split!r} (shard {shard!r})")
        sizes = {f.image_path: _png_size(f.image_path) for f in frames}
    except KittiFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    except OSError as exc:
        raise PipelineError(getattr(exc, "filename", None) or root, f"cannot read ({exc})") from None
    div = 2 if config.resolution == "half" else 1
    H = max(s[0] for s in sizes.values()) // div
    W = max(s[1] for s in sizes.values()) // div
    root_abs = str(Path(root).resolve())
    params = config.to_dict() | {"root": root_abs, "split": split, "shard": f"{si}/{sn}", "compression": compression}
    source = str(Path(root_abs) / "leftImg8bit" / split)
    writer = CacheWriter(
        out,
        [f.name for f in frames],
        [source] * len(frames),
        [f.city for f in frames],
        H,
        W,
        params,
        {"cityscapes_root": root_abs, "split": split},
        overwrite=overwrite,
        compression=compression,
    )
    summary = RunSummary(out=Path(out), total=len(frames), resumed=writer.resumed, up_to_date=writer.up_to_date)
    if writer.up_to_date:
        return summary
    try:
        writer.file.attrs["lidar_modality"] = LIDAR_MODALITY
        pending = set(writer.pending())
        todo = [(i, f) for i, f in enumerate(frames) if i in pending]
        t_start = time.perf_counter()

        handle = frame_handler(writer, summary, skip_bad, lambda slot: frames[slot].name)

        bar_cm = progress(len(todo)) if progress is not None else nullcontext()
        try:
            with bar_cm as bar:
                if workers <= 1:
                    for slot, frame in todo:
                        try:
                            rec = compute_city_frame(frame, config)
                        except KittiFormatError as exc:
                            handle(slot, None, exc)
                        else:
                            handle(slot, rec, None)
                        if bar is not None:
                            bar.update(1)
                else:
                    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(config,)) as pool:
                        queue = list(reversed(todo))
                        running: set = set()
                        while queue or running:
                            while queue and len(running) < 2 * workers:
                                running.add(pool.submit(_worker_run, queue.pop()))
                            done, running = wait(running, return_when=FIRST_COMPLETED)
                            for fut in done:
                                handle(*fut.result())
                                if bar is not None:
                                    bar.update(1)
        finally:
            summary.seconds += time.perf_counter() - t_start
            writer.add_problems(summary.problems)
        writer.finalize()
    finally:
        writer.close()
    summary.total = len(frames) - len(summary.skipped)
    return summary
