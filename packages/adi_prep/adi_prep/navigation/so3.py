"""Rotation vectors <-> rotation matrices (Rodrigues' formula and its inverse), vectorised over leading axes."""

from __future__ import annotations

import numpy as np


def exp_so3(r: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors -> (..., 3, 3) matrices, R = I + sin|r| K + (1 - cos|r|) K^2."""
    r = np.asarray(r, dtype=float)
    ang = np.linalg.norm(r, axis=-1)
    safe = np.where(ang > 1e-12, ang, 1.0)
    k = r / safe[..., None]
    K = np.zeros(r.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(ang)[..., None, None], (1 - np.cos(ang))[..., None, None]
    return np.eye(3) + s * K + c * (K @ K)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of (..., 3, 3) rotation matrices, from the trace (clipped)."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def log_so3(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> rotation vectors (angles below pi)."""
    R = np.asarray(R, dtype=float)
    ang = rotation_angle(R)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.where(ang > 1e-9, ang / (2.0 * np.sin(np.maximum(ang, 1e-9))), 0.5)
    return v * s[..., None]
