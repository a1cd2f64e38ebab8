"""Per-frame computation: a FrameJob's image, scans and labels -> the ADI channels and targets (FrameRecord)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adi_prep.adi.multi import channels_adi
from adi_prep.adi.plard import plard_adi
from adi_prep.adi.targets import depth_image, normals_image, unknown_label
from adi_prep.base.timer import StageTimer
from adi_prep.cache.allocator import retain_freed_memory
from adi_prep.cache.jobs import FrameJob, PrepConfig
from adi_prep.cache.writer import FrameRecord
from adi_prep.geometry.deskew import ScanTwist, deskew_scan
from adi_prep.geometry.projection import Projection, merge_projections, project_to_image, velo_to_image_matrix
from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.protocol import MIN_SCAN_POINTS


def _read_scan(job: FrameJob, key: str) -> np.ndarray:
    """A scan with at least MIN_SCAN_POINTS points (InputFormatError naming the file otherwise)."""
    pts = job.reader.read_scan(key)
    if len(pts) < MIN_SCAN_POINTS:
        what = "an empty file" if len(pts) == 0 else f"only {len(pts)} points"
        raise InputFormatError(key, f"{what} (a scan needs at least {MIN_SCAN_POINTS}): empty or truncated scan")
    return pts


def _deskewed(pts: np.ndarray, key: str, job: FrameJob) -> np.ndarray:
    """The scan motion-compensated with its twist when the job has one for it (PrepConfig.deskew)."""
    tw = job.twists.get(key) if job.twists else None
    if tw is None:
        return pts
    dt = job.reader.read_point_times(key)  # the driver's own point times where the scan has them
    return deskew_scan(pts, ScanTwist(np.asarray(tw[:3]), np.asarray(tw[3:])), job.scan_period_s, dt=dt)


def _read_channel(
    candidates: list[tuple[str, np.ndarray]], skip_bad: bool, notes: list[str], cache: dict, job: FrameJob
) -> tuple[np.ndarray, np.ndarray, str]:
    """The first readable candidate scan of a channel (only the first one unless skip_bad)."""
    for j, (key, T) in enumerate(candidates):
        try:
            if key not in cache:
                cache[key] = _deskewed(_read_scan(job, key), key, job)
            if j:
                notes.append(f"{candidates[0][0]}: unreadable, channel uses {key} instead")
            return cache[key], T, key
        except InputFormatError as exc:
            if not skip_bad or j == len(candidates) - 1:
                raise
            notes.append(str(exc))
    raise ValueError("a channel without candidate scans")


def _read_label(job: FrameJob, H: int, W: int) -> np.ndarray:
    """The frame's training label from its reader, or all unknown for an unlabelled frame."""
    if job.label is None:
        return unknown_label(H, W)
    return job.reader.read_label(job.label, H, W)


def _read_scans(
    job: FrameJob, skip_bad: bool, notes: list[str], scan_cache: dict | None
) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(points, T_t<-s, key) per channel ([] for a frame written without scans); evicts unused cache entries."""
    scans: list[tuple[np.ndarray, np.ndarray, str]] = []
    cache: dict = {} if scan_cache is None else scan_cache
    if job.channels and job.channels[0]:
        for cands in job.channels:
            got = _read_channel(cands, skip_bad if scans else False, notes, cache, job)
            scans.append(got)
    elif not job.allow_missing_scans:
        raise InputFormatError(
            job.missing_scan or job.source,
            "velodyne scan not found (pass --allow-missing-scans to write the frame with empty LiDAR channels)",
        )
    else:
        notes.append(f"{job.frame_id}: no velodyne scan; LiDAR channels left empty")
    if scan_cache is not None:
        used = {key for _, _, key in scans}
        for key in [k for k in scan_cache if k not in used]:
            del scan_cache[key]
    return scans


def _record(job: FrameJob, rgb: np.ndarray, label: np.ndarray, arrays: tuple, notes: list[str], timer: StageTimer):
    """The FrameRecord of a job: (adi, adi_valid, depth, normals, normals_valid), the wall and CPU timings."""
    adi, adi_valid, depth, normals, normals_valid = arrays
    return FrameRecord(
        rgb=rgb,
        adi=adi,
        adi_valid=adi_valid,
        depth=depth,
        normals=normals,
        normals_valid=normals_valid,
        label=label,
        timestamp_ns=job.timestamp_ns,
        pose=job.pose,
        P2=job.calib.P2,
        R0_rect=job.calib.R0_rect,
        Tr_velo_to_cam=job.calib.Tr_velo_to_cam,
        Tr_cam_to_road=job.calib.Tr_cam_to_road,
        timings=timer.wall_totals(),
        problems=notes,
        timings_cpu=timer.cpu_totals(),
    )


def _no_scan_arrays(H: int, W: int) -> tuple:
    """ADI, depth and normals of a frame without scans: all 0 and invalid."""
    zeros3 = np.zeros((H, W, 3), dtype=np.float32)
    return zeros3, np.zeros((H, W, 3), bool), np.zeros((H, W)), zeros3, np.zeros((H, W), bool)


def _adi(job: FrameJob, config: PrepConfig, scans: list, projections: list, P: np.ndarray, H: int, W: int):
    """The 3-channel ADI and its mask per the ADI mode (PLARD, standard: channel t thrice, temporal)."""
    if config.adi_mode == "plard":
        img1, valid1 = plard_adi(scans[0][0], P, H, W, config.plard)
        return np.repeat(img1[..., None], 3, axis=2), np.repeat(valid1[..., None], 3, axis=2)
    if config.adi_mode == "standard" or job.standard:
        return channels_adi([projections[0]] * 3, config.adi, np.float16)
    return channels_adi(projections, config.adi, np.float16)


def compute_frame(
    job: FrameJob, config: PrepConfig, skip_bad: bool = False, scan_cache: dict | None = None
) -> FrameRecord:
    """Read a frame's image, scans and ground truth; compute the ADI channels and the targets.

    ``scan_cache`` (path -> points), when given, keeps the scans read for the next frames (a sequential run
    reads each scan once instead of three times); entries not used by this frame are evicted.
    """
    retain_freed_memory()  # once per process: no page faults on each frame's fresh temporaries
    timer = StageTimer()  # wall and process CPU seconds per stage (CPU: the honest figure on a shared machine)
    notes: list[str] = []
    rgb = job.reader.read_image(job.image)
    if rgb.ndim != 3:
        raise InputFormatError(job.image, f"expected a colour image, got shape {rgb.shape}")
    H, W = rgb.shape[:2]
    if job.drive_image_size is not None and (H, W) != tuple(job.drive_image_size):
        h0, w0 = job.drive_image_size
        raise InputFormatError(job.image, f"image is {W}x{H}, the drive's images are {w0}x{h0}: damaged or foreign")
    label = _read_label(job, H, W)
    scans = _read_scans(job, skip_bad, notes, scan_cache)
    timer.lap("reading")
    c = job.calib
    P = velo_to_image_matrix(c.P2, c.R0_rect, c.Tr_velo_to_cam)
    T_cam_velo = np.asarray(c.R0_rect) @ np.asarray(c.Tr_velo_to_cam)
    if not scans:
        return _record(job, rgb, label, _no_scan_arrays(H, W), notes, timer)
    timer.restart()
    by_path: dict[str, Projection] = {}
    projections: list[Projection] = []
    for pts, T, key in scans:
        if key not in by_path:
            by_path[key] = project_to_image(pts, P, H, W, T_t_s=T, min_depth=config.adi.min_depth)
        projections.append(by_path[key])
    timer.lap("projection")
    adi, adi_valid = _adi(job, config, scans, projections, P, H, W)
    timer.lap("adi")
    unique = list({id(p): p for p in projections}.values())
    merged = merge_projections(unique)
    depth = depth_image(merged, np.float16)  # scattered straight into the cache's float16
    normals, normals_valid = normals_image(merged, T_cam_velo, config.normals, dtype=np.float16)
    timer.lap("targets")
    arrays = (adi.astype(np.float16, copy=False), adi_valid, depth, normals, normals_valid)
    return _record(job, rgb, label, arrays, notes, timer)


@dataclass(frozen=True)
class JobCompute:
    """The runner's compute for KITTI and road jobs (picklable): ``compute_frame`` with the run's config."""

    config: PrepConfig
    skip_bad: bool = False

    def __call__(self, job: FrameJob, state: dict | None) -> FrameRecord:
        """One job's record; ``state`` is the scan cache of a sequential run (None in a worker)."""
        return compute_frame(job, self.config, self.skip_bad, state)
