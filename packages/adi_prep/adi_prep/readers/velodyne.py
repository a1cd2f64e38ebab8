"""Velodyne scans: little-endian float32 x, y, z, reflectance records of 16 bytes (x fwd, y left, z up, metres).

Unsynced drives may hold scans as text instead (one point per line, 'x y z reflectance'): ``read_velodyne_txt``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from adi_prep.readers.errors import KittiFormatError, KittiMissingError, read_kitti_text

POINT_BYTES = 16


def read_velodyne_bin(path: str | Path) -> np.ndarray:
    """Read a KITTI .bin scan -> (M, 4) float32; a byte size that is not a multiple of 16 raises."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size % POINT_BYTES:
                raise KittiFormatError(
                    path,
                    f"size {size} bytes is not a multiple of {POINT_BYTES} "
                    "(4 float32 per point): truncated or not a KITTI scan",
                )
            # read straight into a writable array (no bytes object and copy: ~2 MB a KITTI scan)
            raw = np.fromfile(fh, dtype="<f4")
    except FileNotFoundError:
        raise KittiMissingError(path, "velodyne scan not found") from None
    if raw.shape[0] * 4 != size:
        raise KittiFormatError(path, f"read {raw.shape[0] * 4} of {size} bytes: the file changed while read")
    points = raw.reshape(-1, 4).astype(np.float32, copy=False)
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        raise KittiFormatError(path, f"{bad} point(s) with non-finite coordinates")
    return points


def write_velodyne_bin(path: str | Path, points: np.ndarray) -> None:
    """Write an (M, 4) array as a KITTI .bin scan (float32, little-endian)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"a scan is (M, 4) x, y, z, reflectance; got shape {pts.shape}")
    Path(path).write_bytes(np.ascontiguousarray(pts, dtype="<f4").tobytes())


def read_velodyne_txt(path: str | Path) -> np.ndarray:
    """Read a text scan (one 'x y z reflectance' line per point) -> (M, 4) float32; other line shapes raise."""
    path = Path(path)
    lines = [line.split() for line in read_kitti_text(path, "velodyne scan").splitlines() if line.strip()]
    bad = next((i for i, tokens in enumerate(lines) if len(tokens) != 4), None)
    if bad is not None:
        raise KittiFormatError(path, f"line {bad + 1}: expected 4 numbers (x y z reflectance), found {len(lines[bad])}")
    try:
        points = np.array(lines, dtype=np.float64).reshape(-1, 4)
    except ValueError:
        raise KittiFormatError(path, "a line holds something that is not a number") from None
    if not np.isfinite(points).all():
        raise KittiFormatError(path, "non-finite coordinates")
    return points.astype(np.float32)
