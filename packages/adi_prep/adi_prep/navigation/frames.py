"""Conversions between KITTI's OXTS conventions and the NED / forward-right-down frames of Groves.

KITTI body axes are forward-left-up (FLU), its navigation frame is ENU (yaw 0 = east, counter-clockwise), with
R_enu<-flu = Rz(yaw) Ry(pitch) Rx(roll). Groves uses a forward-right-down (FRD) body and a NED navigation frame.
reference.md §1: f_b = (ax, -ay, -az), w_b = (wx, -wy, -wz), v_n = (vn, ve, -vu),
C_b^n = T_ned<-enu Rz(yaw) Ry(pitch) Rx(roll) diag(1, -1, -1).
"""

from __future__ import annotations

import numpy as np
import pymap3d

#: T_ned<-enu (its own inverse): swaps east/north and flips up.
T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU <-> FRD body axes (its own inverse).
D_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def kitti_body_to_frd(v: np.ndarray) -> np.ndarray:
    """KITTI body vector (x fwd, y left, z up) -> forward-right-down (x, -y, -z), reference.md §1."""
    v = np.asarray(v, dtype=float)
    return v * np.array([1.0, -1.0, -1.0])


def frd_to_kitti_body(v: np.ndarray) -> np.ndarray:
    """Forward-right-down body vector -> KITTI forward-left-up (the same sign flip)."""
    return kitti_body_to_frd(v)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """ENU vector(s) (..., 3) -> NED: (n, e, d) = (y, x, -z)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """NED vector(s) (..., 3) -> ENU: (e, n, u) = (y, x, -z)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def rot_x(a: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation matrices about x by angle(s) a (rad), shape (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation matrices about y by angle(s) a (rad), shape (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation matrices about z by angle(s) a (rad), shape (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def C_enu_flu_from_kitti_euler(
    roll: np.ndarray | float, pitch: np.ndarray | float, yaw: np.ndarray | float
) -> np.ndarray:
    """KITTI attitude R_enu<-flu = Rz(yaw) Ry(pitch) Rx(roll) (reference.md §1), shape (..., 3, 3)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def C_b_n_from_kitti_euler(roll: np.ndarray | float, pitch: np.ndarray | float, yaw: np.ndarray | float) -> np.ndarray:
    """Groves' C_b^n (FRD body -> NED) = T_ned<-enu Rz(yaw) Ry(pitch) Rx(roll) diag(1,-1,-1), reference.md §1."""
    return T_NED_ENU @ C_enu_flu_from_kitti_euler(roll, pitch, yaw) @ D_FLU_FRD


def C_enu_flu_from_C_b_n(C_b_n: np.ndarray) -> np.ndarray:
    """Inverse of the frame change in C_b_n_from_kitti_euler: R_enu<-flu = T_enu<-ned C_b^n diag(1,-1,-1)."""
    return T_NED_ENU @ np.asarray(C_b_n, dtype=float) @ D_FLU_FRD


def kitti_euler_from_C_enu_flu(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll) (ZYX Euler angles, pitch in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=float)
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw


def kitti_euler_from_C_b_n(C_b_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of C_b_n_from_kitti_euler: KITTI (roll, pitch, yaw) from Groves' C_b^n."""
    return kitti_euler_from_C_enu_flu(C_enu_flu_from_C_b_n(C_b_n))


def C_ecef_enu(lat: np.ndarray | float, lon: np.ndarray | float) -> np.ndarray:
    """Rotation ENU -> ECEF at geodetic (lat, lon) in radians; columns are the east, north, up unit vectors."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    z = np.zeros_like(sl * so)
    east = np.stack([-so + z, co + z, z], -1)
    north = np.stack([-sl * co, -sl * so, cl + z], -1)
    up = np.stack([cl * co, cl * so, sl + z], -1)
    return np.stack([east, north, up], -1)


def T_world_imu_from_geodetic(
    lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, C_enu_body_flu: np.ndarray, lat0: float, lon0: float, alt0: float
) -> np.ndarray:
    """4x4 poses T_world<-imu (N, 4, 4); world = ENU tangent plane at (lat0, lon0, alt0).

    lat/lon in degrees, alt in metres (as in OXTS records). The position uses pymap3d's exact geodetic2enu; the
    rotation maps the body (FLU) attitude given in the local ENU frame at each point into the world ENU frame:
    R_world<-body = C_enu0<-ecef C_ecef<-enu(lat, lon) C_enu<-flu (exact, no small-area approximation).
    """
    lat = np.atleast_1d(np.asarray(lat, dtype=float))
    lon = np.atleast_1d(np.asarray(lon, dtype=float))
    alt = np.atleast_1d(np.asarray(alt, dtype=float))
    C = np.asarray(C_enu_body_flu, dtype=float).reshape(-1, 3, 3)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0, deg=True)
    R0 = np.swapaxes(C_ecef_enu(np.radians(lat0), np.radians(lon0)), -1, -2)
    R = R0 @ C_ecef_enu(np.radians(lat), np.radians(lon)) @ C
    T = np.zeros((lat.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, 0, 3] = e
    T[:, 1, 3] = n
    T[:, 2, 3] = u
    T[:, 3, 3] = 1.0
    return T


def geodetic_from_world(
    T_world_imu: np.ndarray, lat0: float, lon0: float, alt0: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of T_world_imu_from_geodetic: (lat deg, lon deg, alt m, C_enu<-flu local) from world poses."""
    T = np.asarray(T_world_imu, dtype=float).reshape(-1, 4, 4)
    lat, lon, alt = pymap3d.enu2geodetic(T[:, 0, 3], T[:, 1, 3], T[:, 2, 3], lat0, lon0, alt0, deg=True)
    lat, lon, alt = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (lat, lon, alt))
    R0 = C_ecef_enu(np.radians(lat0), np.radians(lon0))
    C = np.swapaxes(C_ecef_enu(np.radians(lat), np.radians(lon)), -1, -2) @ R0 @ T[:, :3, :3]
    return lat, lon, alt, C
