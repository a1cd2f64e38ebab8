"""Evidence primitives of the matcher: image fingerprints, file digests, luma, NCC and scan comparison."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adi_prep.readers.errors import KittiFormatError, KittiMissingError
from adi_prep.readers.images import decode_image
from adi_prep.readers.road_match.config import (
    SCAN_CLOSE,
    SCAN_DIFFERS,
    THUMB_SHAPE,
    MatchConfig,
)


def thumbnail(grey: np.ndarray, shape: tuple[int, int] = THUMB_SHAPE) -> np.ndarray:
    """(H, W) grey image -> flat float32 thumbnail of ``shape``, zero mean and unit norm (zeros if constant)."""
    small = cv2.resize(np.asarray(grey, dtype=np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    v = small.ravel() - small.mean()
    norm = float(np.linalg.norm(v))
    return (v / norm if norm > 0 else np.zeros_like(v)).astype(np.float32)


def fingerprint_image(path: str | Path) -> tuple[int, int, np.ndarray]:
    """Image file -> (height, width, thumbnail); an unreadable file raises KittiFormatError."""
    path = Path(path)
    if not path.is_file():
        raise KittiMissingError(path, "image not found")
    grey = decode_image(path, cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise KittiFormatError(path, "cannot be decoded as an image")
    return int(grey.shape[0]), int(grey.shape[1]), thumbnail(grey)


def file_digest(path: str | Path) -> str:
    """128-bit BLAKE2b hex digest of a file's bytes."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def luma(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB -> (H, W) float32 luma (BT.601 weights); (H, W) grey passes through as float32."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        return rgb.astype(np.float32)
    return rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two equal-shape images over every pixel and channel."""
    if a.shape != b.shape:
        raise ValueError(f"images of different shapes {a.shape} and {b.shape}")
    # float32 with BLAS dot products: 8x faster than float64 on a KITTI image, equal to ~1e-6 (margins are 1e-4)
    x = a.astype(np.float32).ravel()
    y = b.astype(np.float32).ravel()
    x -= x.mean(dtype=np.float64)
    y -= y.mean(dtype=np.float64)
    den = float(np.sqrt(float(np.dot(x, x)) * float(np.dot(y, y))))
    if den == 0.0:  # a constant image: correlated only with an identical one
        return 1.0 if np.array_equal(a, b) else 0.0
    return float(min(1.0, max(-1.0, float(np.dot(x, y)) / den)))


def compare_scans(
    road: np.ndarray, raw: np.ndarray, cfg: MatchConfig, road_tree: Callable[[], Any] | None = None
) -> tuple[str, str]:
    """(SCAN_CLOSE or SCAN_DIFFERS, detail) for two (M, 4) scans: the same points in file order within
    scan_tol_m, else the share of sampled raw points whose nearest road point is within scan_tol_m
    (``road_tree()`` returns a cKDTree over road[:, :3], so that a caller can build it once per road frame)."""
    n_road, n_raw = len(road), len(raw)
    if n_road == n_raw:
        if n_road == 0:
            return SCAN_CLOSE, "both scans empty"
        diff = float(np.abs(road[:, :3] - raw[:, :3]).max())
        if diff < cfg.scan_tol_m:
            return SCAN_CLOSE, f"velodyne points within {diff:.1e} m (same {n_road} points)"
    if min(n_road, n_raw) == 0 or abs(n_road - n_raw) > cfg.scan_count_rel * max(n_road, n_raw):
        return SCAN_DIFFERS, f"{n_raw} points vs the road scan's {n_road}"
    if road_tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(road[:, :3])
    else:
        tree = road_tree()
    rng = np.random.default_rng(0)
    sample = raw[rng.choice(n_raw, size=min(n_raw, cfg.scan_nn_samples), replace=False), :3]
    dist, _ = tree.query(sample, k=1, distance_upper_bound=cfg.scan_tol_m)
    frac = float(np.mean(dist <= cfg.scan_tol_m))
    detail = f"{frac:.1%} of sampled velodyne points within {cfg.scan_tol_m:g} m ({n_raw} vs {n_road} points)"
    return (SCAN_CLOSE if frac >= cfg.scan_nn_fraction else SCAN_DIFFERS), detail
