"""Motion compensation ("untwisting") of a spinning LiDAR's scan: every point moved to the scan's reference time.

A spinning scanner measures its points over one rotation while the vehicle moves, so a raw scan is not a
snapshot (the KITTI raw data readme: raw and synced scans must be "untwisted"; the odometry benchmark's are
already compensated). Each point's time follows from its azimuth: the rotation passes the forward direction
(azimuth 0 in the velodyne frame, x forward, y left) at the reference time t_ref (KITTI: the camera trigger)
and turns once per ``period_s``, so a point at azimuth phi was measured at

    t = t_ref + direction * phi / (2 pi) * period_s,        phi in (-pi, pi]

(``direction`` -1: the azimuth decreases with time, the scanner turns clockwise seen from above, as Velodyne
documents for the HDL-64E; on the real drive 2011_09_26_0052 compensating in that direction registers the
moving scans better than in the other, docs/alignment.md). With the scanner's velocity v and angular rate w
over the rotation (velodyne frame at t_ref, constant twist), the point measured at t_ref + dt in the frame of
that instant is, in the frame of t_ref,

    x_ref = R(w dt) x + v dt,

with R(r) Rodrigues' rotation of vector r. The coupling term (w x v) dt^2 / 2 of a turning scanner is left out: it
reaches 6 mm at the ends of the rotation (dt = +-0.05 s) at 0.5 rad/s and 10 m/s, 3.5 mm at 0.2 rad/s and 14 m/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adi_prep.base import rigid, so3

#: one rotation of the Velodyne HDL-64E at KITTI's 10 Hz (s)
KITTI_PERIOD_S = 0.1


@dataclass(frozen=True)
class ScanTwist:
    """The scanner's constant velocity (m/s) and angular rate (rad/s) over one rotation, velodyne axes."""

    v: np.ndarray
    w: np.ndarray


def point_time_offsets(xyz: np.ndarray, period_s: float = KITTI_PERIOD_S, direction: int = -1) -> np.ndarray:
    """Each point's measurement time relative to the reference (forward) direction (s), from its azimuth."""
    p = np.asarray(xyz)
    phi = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
    return direction * phi / (2.0 * np.pi) * period_s


def deskew_points(xyz: np.ndarray, dt: np.ndarray, twist: ScanTwist) -> np.ndarray:
    """Points measured at t_ref + dt (N, 3) moved into the scanner frame at t_ref: R(w dt) x + v dt (float64)."""
    x = np.asarray(xyz, dtype=np.float64)[:, :3]
    dt = np.asarray(dt, dtype=np.float64)[:, None]
    w = np.asarray(twist.w, dtype=np.float64)
    ang = float(np.linalg.norm(w))
    th = ang * dt  # (N, 1) rotation angle per point
    if ang > 0.0:
        k = w / ang
        kx = np.cross(k, x)
        kdx = x @ k
        rot = x * np.cos(th) + kx * np.sin(th) + np.outer(kdx, k) * (1.0 - np.cos(th))
    else:
        rot = x
    return rot + dt * np.asarray(twist.v, dtype=np.float64)


def scan_twists(T_world_imu: np.ndarray, t: np.ndarray, T_velo_imu: np.ndarray) -> list[ScanTwist]:
    """The scanner's twist at each scan (velodyne axes of that scan) from the scan poses (N, 4, 4) at times t (s).

    Central differences of the neighbouring scans' relative transforms (one-sided at the ends): with
    T_s<-s+1 = T_velo(s)<-velo(s+1), w = (log R_s<-s+1 - log R_s<-s-1) / (t_s+1 - t_s-1), likewise v from the
    translations. A single scan has a zero twist.
    """
    T = np.asarray(T_world_imu, dtype=float)
    t = np.asarray(t, dtype=float)
    Tvi = rigid.as_homogeneous(T_velo_imu)
    Tiv = rigid.invert(Tvi)
    n = len(T)
    T_velo = T @ Tiv  # T_world<-velo
    inv = np.linalg.inv(T_velo)
    out = []
    for s in range(n):
        a, b = max(s - 1, 0), min(s + 1, n - 1)
        if a == b or t[b] == t[a]:
            out.append(ScanTwist(np.zeros(3), np.zeros(3)))
            continue
        Ta = inv[s] @ T_velo[a]  # T_velo(s)<-velo(a)
        Tb = inv[s] @ T_velo[b]
        w = (so3.log(Tb[:3, :3]) - so3.log(Ta[:3, :3])) / (t[b] - t[a])
        v = (Tb[:3, 3] - Ta[:3, 3]) / (t[b] - t[a])
        out.append(ScanTwist(v, w))
    return out


def deskew_scan(
    scan: np.ndarray,
    twist: ScanTwist,
    period_s: float = KITTI_PERIOD_S,
    direction: int = -1,
    dt: np.ndarray | None = None,
) -> np.ndarray:
    """A scan (N, >=3) with x, y, z moved to its reference time; other columns (reflectance) kept, same dtype.

    ``dt``: each point's time relative to the reference (s) where the driver recorded one (a PointCloud2 time
    field); None: from the azimuth (point_time_offsets)."""
    scan = np.asarray(scan)
    out = scan.copy()
    if dt is None:
        dt = point_time_offsets(scan, period_s, direction)
    elif len(dt) != len(scan):
        raise ValueError(f"{len(dt)} point times for {len(scan)} points")
    out[:, :3] = deskew_points(scan[:, :3], dt, twist).astype(scan.dtype)
    return out
