"""Pose files: one line per pose, 12 numbers = the row-major top 3x4 of a 4x4 rigid transform (KITTI odometry style)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adi_prep.readers.errors import KittiFormatError, read_kitti_text


def read_poses_txt(path: str | Path) -> np.ndarray:
    """Read a poses file -> (N, 4, 4) float64 (bottom row 0 0 0 1); a line without 12 finite numbers raises."""
    path = Path(path)
    lines = read_kitti_text(path, "poses file").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    out = np.tile(np.eye(4), (len(lines), 1, 1))
    for i, line in enumerate(lines):
        tokens = line.split()
        if len(tokens) != 12:
            raise KittiFormatError(path, f"line {i + 1}: expected 12 numbers (row-major 3x4), found {len(tokens)}")
        try:
            values = np.array(tokens, dtype=np.float64)
        except ValueError:
            raise KittiFormatError(path, f"line {i + 1}: not a list of numbers") from None
        if not np.isfinite(values).all():
            raise KittiFormatError(path, f"line {i + 1}: non-finite value")
        out[i, :3, :] = values.reshape(3, 4)
    return out


def write_poses_txt(path: str | Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) (or (N, 3, 4)) transforms as a poses file with shortest round-trip float64 text."""
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {T.shape}")
    if T.shape[1] == 4 and not np.array_equal(T[:, 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (T.shape[0], 4))):
        raise ValueError("poses must have the bottom row 0 0 0 1")
    if not np.isfinite(T).all():
        raise ValueError("poses must be finite")
    Path(path).write_text("".join(" ".join(repr(float(v)) for v in t[:3].reshape(-1)) + "\n" for t in T))
