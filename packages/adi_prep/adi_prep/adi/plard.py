"""PLARD's published ADI recipe (its public MATLAB re-implementation; reference.md §4), for reproducing its files.

1. drop points with velodyne x < ``min_x_m``; project; the z-buffer keeps the point with the smallest range;
2. fill empty pixels by inverse-distance weighting (weights 1/d, d in pixels) of the occupied pixels of a
   ``fill_window`` x ``fill_window`` window (pixels without any occupied pixel in the window stay empty);
3. ADI over a ``window`` x ``window`` window of the filled height image: per neighbour
   ad = |dh| · sqrt(1/dx² + 1/dy²), an axis term 0 where dx or dy is 0, averaged over the non-empty pixels of
   the window *including the centre* (which contributes 0);
4. v <- (v - min positive v) · ``gain`` (negative results, i.e. the empty pixels, clipped to 0), sqrt,
   Gaussian blur sigma = ``blur_sigma``, clip to [0, 1], quantised to 8 bits.

The cache stores the 8-bit value / 255 (the quantised image on [0, 1]); PLARD's loader would compute
value8 / 128 minus the mean of the positive pixels from the same numbers.  The blur spreads values into
empty pixels: the validity mask is the filled-pixel mask of step 2.  PLARD is single-scan: the cache's three
channels hold the same image.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from adi_prep.geometry.projection import project_to_image


@dataclass(frozen=True)
class PlardParams:
    """PLARD's published constants (reference.md §4)."""

    min_x_m: float = 5.0
    fill_window: int = 21
    window: int = 7
    gain: float = 20.0
    blur_sigma: float = 2.0

    def to_dict(self) -> dict:
        """Plain dict for the cache's ``params`` JSON."""
        return asdict(self)


def idw_fill(height_img: np.ndarray, occupied: np.ndarray, fill_window: int) -> tuple[np.ndarray, np.ndarray]:
    """Fill empty pixels by 1/d-weighted means of the occupied pixels of a window; returns (filled, mask)."""
    r = fill_window // 2
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    dist = np.hypot(yy, xx)
    kernel = np.zeros_like(dist)
    kernel[dist > 0] = 1.0 / dist[dist > 0]
    occ = occupied.astype(np.float64)
    num = cv2.filter2D(height_img.astype(np.float64) * occ, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    den = cv2.filter2D(occ, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    filled = np.where(occupied, height_img, np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0))
    mask = occupied | (den > 1e-12)
    return filled.astype(np.float32), mask


def plard_window_adi(h: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """Step 3: mean over the window's non-empty pixels (centre included) of |dh|·sqrt(1/dx² + 1/dy²)."""
    r = window // 2
    H, W = h.shape
    hp = np.pad(h.astype(np.float32), r)
    mp = np.pad(mask, r)
    total = np.zeros((H, W), dtype=np.float32)
    count = mask.astype(np.float32).copy()  # the centre counts
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                continue
            w = np.float32(np.sqrt((1.0 / dx**2 if dx else 0.0) + (1.0 / dy**2 if dy else 0.0)))
            nh = hp[r + dy : r + dy + H, r + dx : r + dx + W]
            nm = mp[r + dy : r + dy + H, r + dx : r + dx + W] & mask
            total += np.where(nm, np.abs(nh - h) * w, np.float32(0.0))
            count += nm
    return np.where(mask, total / np.maximum(count, 1.0), 0.0).astype(np.float32)


def plard_adi(
    scan: np.ndarray, P_velo_to_img: np.ndarray, height: int, width: int, params: PlardParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """PLARD's ADI of one scan: (H, W) float32 in [0, 1] (8-bit quantised) and the filled-pixel mask."""
    params = params or PlardParams()
    pts = np.asarray(scan)[:, :3]
    pts = pts[pts[:, 0] >= params.min_x_m]
    proj = project_to_image(pts, P_velo_to_img, height, width, nearest_by="range")
    h = proj.image(proj.xyz[:, 2])
    filled, mask = idw_fill(h, proj.mask(), params.fill_window)
    v = plard_window_adi(filled, mask, params.window)
    positive = v[v > 0]
    vmin = float(positive.min()) if positive.size else 0.0
    v = np.sqrt(np.maximum(v - vmin, 0.0) * params.gain).astype(np.float32)
    v = cv2.GaussianBlur(v, (0, 0), sigmaX=params.blur_sigma, sigmaY=params.blur_sigma, borderType=cv2.BORDER_REPLICATE)
    v8 = np.round(np.clip(v, 0.0, 1.0) * 255.0)
    return (v8 / 255.0).astype(np.float32), mask
