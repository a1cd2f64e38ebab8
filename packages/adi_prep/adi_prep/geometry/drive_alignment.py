"""The alignment check over a raw drive: its scans, its OXTS reference and the pose sources to compare."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from adi_prep.geometry.alignment import AlignmentConfig, AlignmentReport, check_poses, summarise
from adi_prep.geometry.deskew import deskew_scan, scan_twists
from adi_prep.navigation.ins_gnss import NavConfig, run_filter
from adi_prep.navigation.poses import drive_inputs, estimate_scan_poses, poses_from_run
from adi_prep.readers.errors import KittiFormatError
from adi_prep.readers.raw import RawDrive

#: the reference every source is compared with: the drive's own OXTS solution at its scans
REFERENCE = "oxts"


@dataclass(frozen=True)
class DriveCheck:
    """What to compare on a drive: estimated sources (filter / smoother with a NavConfig) and given pose arrays."""

    sources: tuple[tuple[str, str, NavConfig | None], ...] = (("smoother", "smoother", None),)  # (name, kind, cfg)
    given: tuple[tuple[str, np.ndarray], ...] = ()
    frames: Sequence[int] | None = None
    deskew: bool = False
    config: AlignmentConfig = AlignmentConfig()


def drive_poses(drive: RawDrive, check: DriveCheck) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[str]]:
    """{name: (N, 4, 4) T_world<-imu} (the OXTS reference first), the scan times (s), the OXTS horizontal speed
    at each scan (m/s) and the navigation problems."""
    inp = drive_inputs(drive)
    n = len(inp.t_scans)
    poses = {
        REFERENCE: estimate_scan_poses(
            inp.t_oxts, inp.records, inp.t_scans, "oxts", scan_records=inp.scan_records
        ).T_world_imu
    }
    runs: dict[int, object] = {}
    for name, kind, cfg in check.sources:
        key = id(cfg)
        if key not in runs:  # filter and smoother of one configuration share one forward run
            runs[key] = run_filter(inp.t_oxts, inp.records, cfg, inp.source_name)
        poses[name] = poses_from_run(runs[key], inp.t_scans, kind, t0_ns=inp.t0_ns).T_world_imu  # type: ignore[arg-type]
    for name, T in check.given:
        if len(T) != n:
            raise KittiFormatError(drive.path, f"{len(T)} poses of {name!r} for {n} scans")
        poses[name] = T
    rec = inp.scan_records
    speed = np.hypot(np.asarray(rec["vn"], dtype=float), np.asarray(rec["ve"], dtype=float))
    return poses, inp.t_scans, speed, list(inp.problems)


def check_drive(
    drive: RawDrive, check: DriveCheck, tick: Callable[[], None] | None = None
) -> tuple[AlignmentReport, list[str]]:
    """The alignment report of every source against the OXTS reference on the drive's scans, and the problems.

    With ``deskew`` each source is measured on scans compensated with its own trajectory (geometry.deskew).
    """
    if not drive.has_data("velodyne"):
        raise KittiFormatError(drive.data_dir("velodyne"), "no scans: the alignment check needs velodyne_points/data")
    poses, t_scans, speed, problems = drive_poses(drive, check)
    n = len(t_scans)
    frames = list(range(n)) if check.frames is None else [int(f) for f in check.frames if 0 <= int(f) < n]
    ids = drive.frame_ids
    counts = [drive.velodyne_path(int(i)).stat().st_size // 16 for i in ids]
    raw = lru_cache(maxsize=8)(lambda pos: drive.velodyne(int(ids[pos])))
    Tvi = drive.calib.T_velo_imu
    cfg = check.config
    if not check.deskew:
        return check_poses(raw, frames, counts, poses, Tvi, speed, REFERENCE, cfg, tick), problems
    period = float(np.median(np.diff(t_scans))) if n > 1 else 0.1  # one rotation per scan
    parts = []
    for name, T in poses.items():
        tw = scan_twists(T, t_scans, Tvi)
        scan = lru_cache(maxsize=8)(lambda i, tw=tw: deskew_scan(raw(i), tw[i], period))
        parts.append(check_poses(scan, frames, counts, {name: T}, Tvi, speed, name, cfg, tick))
    lags = parts[0].lags
    for p in parts[1:]:
        for k, lr in p.lags.items():
            lags[k].residuals.update(lr.residuals)
    rep = summarise(lags, REFERENCE, cfg)
    rep.problems = list(dict.fromkeys(q for p in parts for q in p.problems))
    return rep, problems


def pairs_to_check(drive: RawDrive, check: DriveCheck) -> int:
    """How many pair evaluations check_drive makes (for a progress bar)."""
    n = len(drive.frame_ids) if check.frames is None else len(list(check.frames))
    per = len(check.sources) + len(check.given) + 1 if check.deskew else 1
    return n * len(check.config.lags) * per
