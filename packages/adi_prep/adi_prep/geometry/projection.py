"""Projection of velodyne points into image_02: y = P_rect_02 · R_rect_00 · T_velo->cam · x (reference.md §1).

Choices and their effect:

- Depth = the third homogeneous coordinate w of y.  P_rect_02's last row is [0 0 1 t_z] (t_z ~ 3 mm), so w is the
  z of the point in the rectified camera-2 frame.  Points with w <= ``min_depth`` (behind or at the camera) are
  dropped: without that, points behind the camera would project through the centre onto the image.
- Rounding: pixel (u, v) = round-to-nearest of (y0/w, y1/w), i.e. floor(. + 0.5), because KITTI's P matrices put
  pixel centres at integer coordinates.  A point is inside the image when 0 <= u < W and 0 <= v < H after
  rounding (sub-pixel positions in [-0.5, W-0.5)).  Truncation instead would shift the whole point cloud by
  half a pixel to the upper left.
- One point per pixel, nearest to the camera (smallest w) wins: a z-buffer done by sorting packed int64 keys
  (pixel index, float32 bits of w, input index); positive float32 bit patterns order like the values, so the
  first key of each pixel is its nearest point, ties broken by the input order (deterministic).  Keeping the nearest
  point keeps the visible surface; the far points that fall on the same pixel (occluded, or a finer
  horizontal sampling than the pixel grid: the HDL-64 gives ~0.09 deg per point, ~1.1 px at f = 721) are lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adi_prep.geometry.transforms import as_homogeneous

DEFAULT_MIN_DEPTH = 0.1  # m: in front of the camera


@dataclass
class Projection:
    """The points kept by :func:`project_to_image`, one per pixel, sorted by pixel index v * W + u."""

    u: np.ndarray  # (K,) int32 column
    v: np.ndarray  # (K,) int32 row
    xyz: np.ndarray  # (K, 3) float32 velodyne coordinates (of frame t for registered scans); Z = xyz[:, 2]
    depth: np.ndarray  # (K,) float32 camera z (m)
    index: np.ndarray  # (K,) int64 index of the point in the input array
    height: int
    width: int

    def __len__(self) -> int:
        return int(self.u.shape[0])

    @property
    def linear(self) -> np.ndarray:
        """Pixel index v * W + u of each kept point (int64, ascending)."""
        return self.v.astype(np.int64) * self.width + self.u

    def image(self, values: np.ndarray, fill: float = 0.0, dtype=np.float32) -> np.ndarray:
        """Scatter per-point ``values`` (K,) or (K, C) into an (H, W) or (H, W, C) image, ``fill`` elsewhere."""
        values = np.asarray(values)
        shape = (self.height, self.width) + values.shape[1:]
        out = np.full(shape, fill, dtype=dtype)
        out[self.v, self.u] = values
        return out

    def mask(self) -> np.ndarray:
        """(H, W) bool: the pixel holds a kept point."""
        out = np.zeros((self.height, self.width), dtype=bool)
        out[self.v, self.u] = True
        return out


def velo_to_image_matrix(P_rect: np.ndarray, R_rect: np.ndarray, T_velo_cam: np.ndarray) -> np.ndarray:
    """The 3x4 matrix P_rect_02 · R_rect_00 (4x4) · T_velo->cam (4x4) (reference.md §1)."""
    P = np.asarray(P_rect, dtype=np.float64).reshape(3, 4)
    R = np.asarray(R_rect, dtype=np.float64)
    if R.shape == (3, 3):
        R4 = np.eye(4)
        R4[:3, :3] = R
        R = R4
    return P @ R @ as_homogeneous(T_velo_cam)


def zbuffer_nearest(linear: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Indices (into the inputs) of the nearest point of each pixel, ordered by pixel index (see module doc).

    One np.sort of packed int64 keys: pixel index | float32 bits of the depth | input index.  When the three
    do not fit in 63 bits, the lowest mantissa bits of the depth are dropped (at 375 x 1242 and 2^17 points,
    4 bits: depths within 2^-19 relative, 2 um at 10 m, count as equal and the smaller input index wins).
    """
    linear = np.asarray(linear, dtype=np.int64)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    n = linear.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if np.any(depth < 0):
        raise ValueError("z-buffer depths must be >= 0")
    lin_bits = max(1, int(linear.max()).bit_length())
    idx_bits = max(1, (n - 1).bit_length())
    drop = max(0, lin_bits + idx_bits + 31 - 63)
    if drop > 31:
        raise ValueError(f"z-buffer of {n} points over {int(linear.max()) + 1} pixels does not fit 64-bit keys")
    depth_bits = 31 - drop
    dbits = depth.view(np.int32).astype(np.int64) >> drop
    key = (linear << (depth_bits + idx_bits)) | (dbits << idx_bits) | np.arange(n, dtype=np.int64)
    key.sort()
    lin_sorted = key >> (depth_bits + idx_bits)
    first = np.ones(n, dtype=bool)
    first[1:] = lin_sorted[1:] != lin_sorted[:-1]
    return key[first] & ((1 << idx_bits) - 1)


def project_to_image(
    points_velo: np.ndarray,
    P_velo_to_img: np.ndarray,
    height: int,
    width: int,
    T_t_s: np.ndarray | None = None,
    min_depth: float = DEFAULT_MIN_DEPTH,
    nearest_by: str = "depth",
) -> Projection:
    """Project (N, >=3) velodyne points; keep those in front (w > min_depth) and inside, nearest per pixel.

    ``nearest_by``: "depth" (camera z, the default) or "range" (distance from the LiDAR, PLARD's z-buffer).

    ``T_t_s`` (optional 4x4) first registers the points into frame t (T_velo(t)<-velo(s)); it is folded into
    the projection matrix, so the registration costs one extra 3x4 product.  The returned xyz are in frame t.
    """
    pts = np.asarray(points_velo)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"expected (N, 3) or (N, 4) points, got shape {pts.shape}")
    xyz = pts[:, :3].astype(np.float32, copy=False)
    P = np.asarray(P_velo_to_img, dtype=np.float64).reshape(3, 4)
    T = np.eye(4) if T_t_s is None else as_homogeneous(T_t_s)
    M = (P @ T).astype(np.float32)  # registration folded into the projection
    # Explicit multiply-adds, no BLAS call (OpenBLAS threads on a 3x3 product cost more than they save, and badly
    # so on a busy machine).  The depth row first, straight from the strided columns: only the points in front of
    # the camera (about half a 360-degree scan) go on, gathered as whole rows (one take of 12-16-byte rows is
    # cheaper than three strided column takes); then the column test, and the row only for the points inside
    # the image's columns (about half of the front points).
    w_all = _affine_row((xyz[:, 0], xyz[:, 1], xyz[:, 2]), M[2])
    front = np.flatnonzero(w_all > np.float32(min_depth))
    # (take of whole rows of a contiguous float32 array: a strided (N, 3) view would make take slow)
    src = pts if pts.dtype == np.float32 and pts.flags.c_contiguous else np.ascontiguousarray(xyz)
    rows = src.take(front, axis=0)
    cols = (rows[:, 0], rows[:, 1], rows[:, 2])
    w = w_all.take(front)
    x = _affine_row(cols, M[0])
    # Inside test without division: -0.5 w <= x < (W - 0.5) w (the rounded u in [0, W)), the same for y.
    hw = np.float32(0.5) * w
    in_u = np.flatnonzero((x >= -hw) & (x < np.float32(width) * w - hw))
    rows = rows.take(in_u, axis=0)
    w, hw, x = w.take(in_u), hw.take(in_u), x.take(in_u)
    y = _affine_row((rows[:, 0], rows[:, 1], rows[:, 2]), M[1])
    keep_f = np.flatnonzero((y >= -hw) & (y < np.float32(height) * w - hw))
    keep = front.take(in_u.take(keep_f))
    depth = w.take(keep_f)
    inv_w = np.float32(1.0) / depth
    u = np.floor(x.take(keep_f) * inv_w + np.float32(0.5)).astype(np.int32)
    v = np.floor(y.take(keep_f) * inv_w + np.float32(0.5)).astype(np.int32)
    # float32 rounding at the borders: clip the few that land one past the edge.
    np.clip(u, 0, width - 1, out=u)
    np.clip(v, 0, height - 1, out=v)
    if nearest_by == "depth":
        win = zbuffer_nearest(v.astype(np.int64) * width + u, depth)
        sel = keep.take(win)
        xyz_t = _rigid_small(T, src.take(sel, axis=0))
    elif nearest_by == "range":
        xyz_all = _rigid_small(T, src.take(keep, axis=0))
        win = zbuffer_nearest(v.astype(np.int64) * width + u, np.sqrt((xyz_all * xyz_all).sum(axis=1)))
        sel = keep.take(win)
        xyz_t = xyz_all.take(win, axis=0)
    else:
        raise ValueError(f"nearest_by must be 'depth' or 'range', got {nearest_by!r}")
    return Projection(
        u=u.take(win),
        v=v.take(win),
        xyz=np.ascontiguousarray(xyz_t, dtype=np.float32),
        depth=depth.take(win),
        index=sel.astype(np.int64),
        height=int(height),
        width=int(width),
    )


def _affine_row(cols, m: np.ndarray) -> np.ndarray:
    """m[0]·x + m[1]·y + m[2]·z + m[3] over three float32 coordinate rows (a (3, N) array or 3 arrays)."""
    out = cols[0] * np.float32(m[0])
    tmp = cols[1] * np.float32(m[1])
    out += tmp
    np.multiply(cols[2], np.float32(m[2]), out=tmp)
    out += tmp
    out += np.float32(m[3])
    return out


def _rigid_small(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """R·x + t for (K, >=3) float32 points (extra columns ignored) with explicit multiply-adds (no BLAS threads)."""
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    out = np.empty((xyz.shape[0], 3), dtype=np.float32)
    for r in range(3):
        out[:, r] = xyz[:, 0] * R[r, 0] + xyz[:, 1] * R[r, 1] + xyz[:, 2] * R[r, 2] + t[r]
    return out


def merge_projections(projections: list[Projection]) -> Projection:
    """Nearest point per pixel over several projections of the same image (the aggregated t, t-1, t-2 depth)."""
    if not projections:
        raise ValueError("no projections to merge")
    H, W = projections[0].height, projections[0].width
    u = np.concatenate([p.u for p in projections])
    v = np.concatenate([p.v for p in projections])
    depth = np.concatenate([p.depth for p in projections])
    xyz = np.concatenate([p.xyz for p in projections])
    index = np.concatenate([p.index for p in projections])
    win = zbuffer_nearest(v.astype(np.int64) * W + u, depth)
    return Projection(
        u=u.take(win),
        v=v.take(win),
        xyz=xyz.take(win, axis=0),
        depth=depth.take(win),
        index=index.take(win),
        height=H,
        width=W,
    )
