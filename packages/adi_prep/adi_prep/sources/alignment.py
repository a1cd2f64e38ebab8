"""The alignment check (geometry.alignment: the label-free scan-to-scan residual) over any source: its scans
through its reader, each pose source it can give through sources.poses, one of them the reference (ratio 1)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache

import numpy as np

from adi_prep.geometry.alignment import AlignmentConfig, AlignmentReport, check_poses
from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.poses import frame_poses
from adi_prep.sources.protocol import Source
from adi_prep.sources.record import NavigationRecords


def default_reference(source: Source) -> str:
    """The pose source a check compares with when none is named: an INS solution's own ('oxts'), else the poses
    the input carries, else the smoother."""
    nav = source.navigation()
    if nav.ins is not None:
        return "oxts"
    return next(iter(nav.given), "smoother")


def speed_of(T_world_imu: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Horizontal speed (m/s) at each frame from the poses: central differences, one-sided at the ends."""
    p = np.asarray(T_world_imu)[:, :2, 3]
    if len(p) < 2:
        return np.zeros(len(p))
    return np.hypot(*np.gradient(p, np.asarray(t, dtype=float), axis=0).T)


def _speed(nav: NavigationRecords, T_reference: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The horizontal speed at each frame that sorts the pairs into speed classes: an INS solution's own velocity
    at the scans where the input has one (as the drive check: position jitter at standstill is no speed), else
    from the reference poses."""
    ins = nav.ins
    rec = None if ins is None else ins.records_at_scans
    if rec is not None and len(rec) == len(t):
        return np.hypot(np.asarray(rec["vn"], dtype=float), np.asarray(rec["ve"], dtype=float))
    return speed_of(T_reference, t)


def check_source(
    source: Source,
    names: Sequence[str],
    reference: str,
    frames: Sequence[int] | None = None,
    config: AlignmentConfig = AlignmentConfig(),
    tick: Callable[[], None] | None = None,
) -> tuple[AlignmentReport, list[str]]:
    """The alignment report of the pose sources ``names`` against ``reference`` on the source's scans, and the
    problems of the navigation (the reference is estimated too when it is not among ``names``)."""
    cam = source.camera()
    if cam.T_lidar_imu is None:
        raise InputFormatError(source.location, "no LiDAR <- IMU extrinsic: the poses cannot move the scans")
    refs = source.frames()
    if any(f.scan is None for f in refs):
        raise InputFormatError(source.location, "frames without a scan: the alignment check needs every scan")
    nav = source.navigation()  # read once (a bag's IMU and GNSS topics) for every pose source and the speed
    poses: dict[str, np.ndarray] = {}
    problems: list[str] = []
    for name in dict.fromkeys([reference, *names]):
        poses[name], probs = frame_poses(source, refs, name, nav)
        problems += [p for p in probs if p not in problems]
    t_ns = np.array([f.t_ns for f in refs], dtype=np.int64)
    t = (t_ns - t_ns[0]) / 1e9
    reader = source.reader()
    scan = lru_cache(maxsize=8)(lambda i: reader.read_scan(str(refs[i].scan)))
    counts = [len(scan(i)) for i in range(len(refs))]  # full or partial scans (geometry.alignment.full_scans)
    chosen = list(range(len(refs))) if frames is None else [int(i) for i in frames if 0 <= int(i) < len(refs)]
    speed = _speed(nav, poses[reference], t)
    rep = check_poses(scan, chosen, counts, poses, cam.T_lidar_imu, speed, reference, config, tick)
    return rep, problems
