"""Rigid transforms between LiDAR scans and the registration of scans t-1, t-2 into the frame of scan t.

Conventions (reference.md §1): ``T_a_b`` maps coordinates in frame b to frame a, x_a = T_a_b · x_b (4x4, homogeneous).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def as_homogeneous(T: np.ndarray) -> np.ndarray:
    """A 3x4 or 4x4 rigid transform as a 4x4 float64 matrix (last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return T
    if T.shape != (3, 4):
        raise ValueError(f"expected a 3x4 or 4x4 transform, got shape {T.shape}")
    out = np.eye(4)
    out[:3] = T
    return out


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform [R t; 0 1] as [R^T, -R^T t; 0 1] (exact for rotations)."""
    T = as_homogeneous(T)
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply the 4x4 (or 3x4) transform ``T`` to (N, 3) points: x' = R·x + t, computed in the points' dtype."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"expected (N, 3) points, got shape {xyz.shape}")
    T = as_homogeneous(T)
    dtype = xyz.dtype if np.issubdtype(xyz.dtype, np.floating) else np.float64
    R = T[:3, :3].astype(dtype)
    t = T[:3, 3].astype(dtype)
    return xyz[:, :3].astype(dtype, copy=False) @ R.T + t


def relative_velo_transform(T_world_imu_t: np.ndarray, T_world_imu_s: np.ndarray, T_velo_imu: np.ndarray) -> np.ndarray:
    """T_velo(t)<-velo(s) = T_velo<-imu · T_w<-imu(t)^-1 · T_w<-imu(s) · T_velo<-imu^-1 (reference.md §1)."""
    Tvi = as_homogeneous(T_velo_imu)
    return Tvi @ invert_rigid(T_world_imu_t) @ as_homogeneous(T_world_imu_s) @ invert_rigid(Tvi)


def previous_scan_indices(
    t: int, lags: Sequence[int] = (1, 2), first: int = 0, available: Sequence[bool] | None = None
) -> list[int]:
    """Scan used for each lag k: t-k if it exists, else the nearest existing scan after it (up to t itself).

    The start-of-drive rule of the 3-channel ADI: at t = first, channels 1 and 2 reuse scan t; at t = first + 1,
    channel 2 reuses scan first.  ``available[i]`` False marks an unreadable scan i (``--skip-bad``), which is
    treated as not existing; scan t itself is always taken as available.
    """
    out = []
    for k in lags:
        s = t - k
        while s < t and (s < first or (available is not None and not available[s])):
            s += 1
        out.append(s)
    return out


def register_scans(scans: Sequence[np.ndarray], transforms: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Transform each (N_i, >=3) scan with its T_velo(t)<-velo(s) into the frame of scan t; (N_i, 3) outputs."""
    if len(scans) != len(transforms):
        raise ValueError(f"{len(scans)} scans but {len(transforms)} transforms")
    return [transform_points(T, np.asarray(s)[:, :3]) for s, T in zip(scans, transforms, strict=True)]
