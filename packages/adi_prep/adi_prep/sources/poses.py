"""Poses T_world<-imu at a source's scan times from its navigation records (sources.record), by pose source.

- a name among the given poses ('groundtruth', 'given'): those poses, interpolated to the scan times (taken as
  they are where their stamps are the scan times);
- 'oxts' / 'filter' / 'smoother' with an INS solution: navigation.poses.estimate_scan_poses (the INS solution
  itself, or the loosely coupled filter with the IMU as input and the solution as aiding, RTS-smoothed);
- 'filter' / 'smoother' with a raw IMU and GNSS fixes: navigation.gnss_ins (the textbook loosely coupled
  INS/GNSS), then the same smoother.
"""

from __future__ import annotations

import numpy as np

from adi_prep.navigation.epochs import NavigationError
from adi_prep.navigation.ins_gnss import NavConfig
from adi_prep.navigation.poses import MAX_EXTRAPOLATION_S, estimate_scan_poses, interpolate_poses, poses_from_run
from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.protocol import Source
from adi_prep.sources.record import FrameRef, GivenPoses, ImuGnss, NavigationRecords

ESTIMATED = ("oxts", "filter", "smoother")


def given_scan_poses(given: GivenPoses, t_scans_ns: np.ndarray) -> np.ndarray:
    """Given poses at the scan times: themselves where the stamps are the scan times, else interpolated."""
    t = np.asarray(given.t_ns, dtype=np.int64)
    ts = np.asarray(t_scans_ns, dtype=np.int64)
    if len(t) == len(ts) and np.array_equal(t, ts):
        return np.asarray(given.T_world_imu, dtype=float)
    t0 = int(min(t.min(), ts.min()))
    return interpolate_poses((t - t0) / 1e9, np.asarray(given.T_world_imu, float), (ts - t0) / 1e9, MAX_EXTRAPOLATION_S)


def _imu_gnss_poses(rec: ImuGnss, t_scans_ns: np.ndarray, pose_source: str) -> tuple[np.ndarray, list[str]]:
    """Filter or smoother poses from a raw IMU and GNSS fixes (navigation.gnss_ins)."""
    from adi_prep.navigation.gnss_ins import GnssInsConfig, fixes_from_ros, imu_from_ros, run_gnss_ins

    if pose_source == "oxts":
        raise ValueError("pose source 'oxts' needs an INS solution; a raw IMU and GNSS give 'filter' or 'smoother'")
    t0 = int(min(rec.t_imu_ns[0], rec.t_fix_ns[0]))
    fixes, notes = fixes_from_ros(rec.t_fix_ns, rec.lat_deg, rec.lon_deg, rec.alt_m, rec.cov_enu, rec.status, t0)
    # the filter runs in the vehicle's axes (its alignment takes the heading of body x from the GNSS track): a
    # rotated IMU's samples and lever arm are turned into them, its poses turned back (the IMU's origin stays
    # the navigation point: T_vehicle<-imu is a rotation only)
    R = np.eye(3) if rec.R_vehicle_imu is None else np.asarray(rec.R_vehicle_imu, dtype=float)
    gyro, accel = np.asarray(rec.gyro, float) @ R.T, np.asarray(rec.accel, float) @ R.T
    x, y, z = (float(v) for v in R @ np.asarray(rec.lever_arm_m, dtype=float))
    cfg = GnssInsConfig(lever_arm_b=(x, -y, -z))  # the forward-left-up axes -> the filter's FRD body axes
    try:
        run = run_gnss_ins(imu_from_ros(rec.t_imu_ns, gyro, accel, t0), fixes, cfg, rec.name)
    except NavigationError as exc:  # e.g. a track too short to align the heading: the input's problem
        raise InputFormatError(rec.name, str(exc)) from None
    res = poses_from_run(run, (np.asarray(t_scans_ns, dtype=np.int64) - t0) / 1e9, pose_source, t0_ns=t0)
    T = res.T_world_imu
    if rec.R_vehicle_imu is not None:
        T_vehicle_imu = np.eye(4)
        T_vehicle_imu[:3, :3] = R
        T = T @ T_vehicle_imu
    return T, notes + list(res.problems)


def scan_poses(
    nav: NavigationRecords,
    t_scans_ns: np.ndarray,
    pose_source: str,
    scan_problems: list[str],
    where: str,
    config: NavConfig | None = None,
) -> tuple[np.ndarray, list[str]]:
    """(N, 4, 4) T_world<-imu at the scan times and the problems met (module docstring); ``scan_problems``: the
    scan times' own (reported once); ``where``: the source's path, for the errors."""
    n = len(t_scans_ns)
    # the records' problems first, then the scan times' ones they do not already hold, then the estimator's
    found = list(nav.problems) + [p for p in dict.fromkeys(scan_problems) if p not in nav.problems]
    if pose_source in nav.given:
        g = nav.given[pose_source]
        if len(g.T_world_imu) != len(g.t_ns):
            raise InputFormatError(
                where, f"{len(g.T_world_imu)} poses from source {pose_source!r} for {len(g.t_ns)} scans"
            )
        T, problems = given_scan_poses(nav.given[pose_source], t_scans_ns), list(dict.fromkeys(scan_problems))
    elif pose_source in ESTIMATED and nav.ins is not None:
        ins = nav.ins
        t0 = int(min(np.asarray(ins.t_ns).min(), np.asarray(t_scans_ns).min()))
        res = estimate_scan_poses(
            (np.asarray(ins.t_ns, dtype=np.int64) - t0).astype(np.float64) / 1e9,
            ins.records,
            (np.asarray(t_scans_ns, dtype=np.int64) - t0).astype(np.float64) / 1e9,
            source=pose_source,
            config=config,
            scan_records=ins.records_at_scans if pose_source == "oxts" else None,
            source_name=ins.name,
            t0_ns=t0,
        )
        T, problems = res.T_world_imu, found + list(res.problems)
    elif pose_source in ESTIMATED and nav.imu_gnss is not None:
        T, more = _imu_gnss_poses(nav.imu_gnss, t_scans_ns, pose_source)
        problems = found + more
    else:
        have = sorted(nav.given) + (["an INS solution"] if nav.ins is not None else [])
        have += ["a raw IMU and GNSS"] if nav.imu_gnss is not None else []
        raise InputFormatError(
            where, f"no {pose_source!r} poses: the input has {', '.join(have) if have else 'no navigation records'}"
        )
    if len(T) != n:
        raise InputFormatError(where, f"{len(T)} poses from source {pose_source!r} for {n} scans")
    return T, problems


def frame_poses(
    source: Source, frames: list[FrameRef], pose_source: str, nav: NavigationRecords | None = None
) -> tuple[np.ndarray, list[str]]:
    """(N, 4, 4) T_world<-imu of a source's frames from ``pose_source`` and the problems met (scan_poses; ``nav``:
    the source's navigation records when the caller has read them). Pose source 'none' gives identity poses and
    the source's own problems: nothing is registered (cache.source_run takes each frame's own scan alone)."""
    if pose_source == "none":
        return np.tile(np.eye(4), (len(frames), 1, 1)), source.problems()
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    nav = source.navigation() if nav is None else nav
    return scan_poses(nav, t, pose_source, source.problems(), source.location)
