"""The paper's altitude difference image (reference.md §4), fast (sparse, vectorised) and reference (plain loops).

For each pixel (x, y) that holds a projected point with altitude Z (velodyne z, m; frame t for registered scans):

    V(x, y) = (1/M) · Σ_n |Z(x, y) − Z(n)| / sqrt((n_x − x)² + (n_y − y)²)

over the M occupied pixels n of a ``window_h`` x ``window_w`` window around (x, y) (the centre excluded) whose
3-D point lies within ``max_3d_dist(p, n)`` of the centre's ("correlated in 3D").  V is in metres per pixel;
it is then scaled to [0, 1] by ``V / scale_m_per_px`` clipped to 1.  Pixels without a point are 0 and marked
invalid; an occupied pixel with M = 0 has V = 0 and is valid (it holds a point).

Defaults, for a KITTI HDL-64 scan projected at 375 x 1242 (f = 721 px):

- ``window_h = 15`` (±7 rows): neighbouring laser beams are 1/3 deg (upper block) to 1/2 deg (lower block) apart,
  i.e. 4.2-6.3 px in the image; ±7 rows reaches the next beam everywhere, so the altitude difference *across*
  beams (what separates a wall or a curb from the road) enters V.  ``window_w = 5`` (±2 columns): along a beam
  points are 0.09 deg ~ 1.1-2 px apart, so ±2 columns holds 1-2 neighbours on each side.
- ``max_3d_dist = max_3d_dist_m + max_3d_dist_rel · (r_p + r_n) / 2`` (r = range from the sensor of frame t):
  0.3 m + 5 % of the range.  The spacing of points on one surface grows linearly with range (angular sampling),
  depth jumps at object borders do not: at 10 m the threshold is 0.8 m (a car in front of a wall, > 1 m apart,
  stays uncorrelated; the next beam on the road, 0.5 m away, counts).  The threshold is symmetric in (p, n),
  which the fast version uses to visit each pair once.
- ``scale_m_per_px = 0.05``: a vertical surface at range r gives V ~ r / f (a beam step of Δθ is r·Δθ metres
  of height over f·Δθ pixels), so 0.05 m/px is a wall at ~36 m; a 12 cm curb over 2-5 px gives 0.02-0.06; road
  noise (sigma ~ 2 cm) gives ~0.005-0.01.  Values above saturate at 1.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numba
import numpy as np

from adi_prep.geometry.projection import Projection


@dataclass(frozen=True)
class AdiParams:
    """Parameters of the paper-formula ADI (see the module docstring for the justification of the defaults)."""

    window_h: int = 15  # rows, odd
    window_w: int = 5  # columns, odd
    max_3d_dist_m: float = 0.3  # constant part of the 3-D closeness threshold (m)
    max_3d_dist_rel: float = 0.05  # part proportional to the pair's mean range
    scale_m_per_px: float = 0.05  # V (m/px) mapped to [0, 1] by V / scale, clipped
    min_depth: float = 0.1  # m: points with camera z at or below are dropped before projection

    def __post_init__(self) -> None:
        if self.window_h < 1 or self.window_w < 1 or self.window_h % 2 == 0 or self.window_w % 2 == 0:
            raise ValueError(f"ADI window must be odd and >= 1, got {self.window_h} x {self.window_w}")
        if self.scale_m_per_px <= 0 or self.max_3d_dist_m < 0 or self.max_3d_dist_rel < 0:
            raise ValueError("ADI scale must be > 0 and the 3-D thresholds >= 0")

    def to_dict(self) -> dict:
        """Plain dict for the cache's ``params`` JSON."""
        return asdict(self)


def half_window_offsets(window_h: int, window_w: int) -> np.ndarray:
    """(n, 2) int (dy, dx) offsets of one half of the window: dy > 0, or dy == 0 and dx > 0 (each pair once)."""
    ry, rx = window_h // 2, window_w // 2
    offs = [(dy, dx) for dy in range(0, ry + 1) for dx in range(-rx, rx + 1) if dy > 0 or dx > 0]
    return np.asarray(offs, dtype=np.int64).reshape(-1, 2)


def index_workspace(height: int, width: int, window_h: int, window_w: int) -> np.ndarray:
    """An empty (all -1) padded index image for :func:`window_pairs`, reusable across calls of the same size."""
    return np.full((height + 2 * (window_h // 2)) * (width + 2 * (window_w // 2)), -1, dtype=np.int32)


def window_pairs(
    proj: Projection,
    window_h: int,
    window_w: int,
    max_3d_dist_m: float,
    max_3d_dist_rel: float,
    workspace: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All correlated neighbour pairs (p, q) of a projection, each unordered pair once.

    Returns p, q (int64 indices into the projection's points), the index of each pair's window offset and the
    (n, 2) offsets (dy, dx) of q's pixel from p's (:func:`half_window_offsets`).  Neighbours are found through
    a dense index image padded by the window radius, looked up only at the occupied pixels (one gather of K
    entries per offset, no full-image temporaries).  ``workspace`` (from :func:`index_workspace`) saves the
    image's allocation; it is left all -1 again on return.  Pairs come grouped by offset, each group ordered by
    p; :func:`adi_values_reference` / ``targets.point_normals_reference`` are the plain-loop oracles.

    Speed (KITTI-size frame, 2-core CPU): the index image is cropped to the rows that hold points and is uint16
    when K < 65535 (half the memory, fewer cache misses); the 3-D test runs on groups of offsets whose
    temporaries stay in cache: 15 x 5 on one scan ~1.4 ms, 15 x 15 on the merged t, t-1, t-2 points ~17 ms.
    """
    K = len(proj)
    ry, rx = window_h // 2, window_w // 2
    offsets = half_window_offsets(window_h, window_w)
    if K == 0 or offsets.shape[0] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, offsets
    index_img, plin, empty_val, Wp = _index_image(proj, ry, rx, workspace)
    # gather through shifted views of the index image (no per-offset index arithmetic)
    lin_off = offsets[:, 0] * Wp + offsets[:, 1]
    base = int(-min(0, lin_off.min()))
    xt, g = pair_thresholds(proj, max_3d_dist_m, max_3d_dist_rel)
    # offsets in groups of about 2^18 candidate lookups: the temporaries of a group stay in cache, and there are
    # few enough groups that the per-call overhead stays small
    group = max(1, (1 << 18) // K)
    ps, qs, offs = [], [], []
    for g0 in range(0, lin_off.shape[0], group):
        p, q, o = _group_pairs(index_img, empty_val, plin - base, lin_off[g0 : g0 + group] + base, xt, g)
        ps.append(p)
        qs.append(q)
        offs.append(o + g0)
    index_img[plin] = empty_val  # leave the workspace empty for the next call
    return (
        np.concatenate(ps).astype(np.int64, copy=False),
        np.concatenate(qs).astype(np.int64, copy=False),
        np.concatenate(offs),
        offsets,
    )


def _index_image(
    proj: Projection, ry: int, rx: int, workspace: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(flat index image padded by the window radius, each point's flat position, the empty value, its width).

    The image covers only the rows that hold points (the LiDAR sees the lower ~2/3 of the image), and is uint16
    (sentinel 65535) when the indices fit: half the memory, so the gathers hit the cache more often.
    """
    K = len(proj)
    Wp = proj.width + 2 * rx
    v0 = int(proj.v.min())
    size = (int(proj.v.max()) - v0 + 1 + 2 * ry) * Wp
    dt, empty_val = (np.uint16, 65535) if K < 65535 else (np.int32, -1)
    if (
        workspace is not None
        and workspace.dtype == np.int32
        and workspace.ndim == 1
        and workspace.nbytes >= size * np.dtype(dt).itemsize
    ):
        index_img = workspace.view(dt)[:size]  # all -1 int32 = all 65535 uint16: empty either way
    else:
        index_img = np.full(size, empty_val, dtype=dt)
    plin = (proj.v.astype(np.intp) + (ry - v0)) * Wp + (proj.u.astype(np.intp) + rx)
    index_img[plin] = np.arange(K, dtype=dt)
    return index_img, plin, empty_val, Wp


def pair_thresholds(proj: Projection, max_3d_dist_m: float, max_3d_dist_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """(3, K) coordinate rows and g = a/2 + (b/2)·r per point, so that a pair's 3-D threshold a + b (r_p + r_q)/2
    is g_p + g_q."""
    xt = np.ascontiguousarray(proj.xyz.T)
    g = np.sqrt(xt[0] * xt[0] + xt[1] * xt[1] + xt[2] * xt[2])
    g *= np.float32(0.5 * max_3d_dist_rel)
    g += np.float32(0.5 * max_3d_dist_m)
    return xt, g


def _group_pairs(
    index_img: np.ndarray, empty_val: int, plin_b: np.ndarray, starts: np.ndarray, xt: np.ndarray, g: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs (p, q, offset index within the group) of a group of offsets that pass the 3-D test."""
    hits, nbs, counts = [], [], []
    for start in starts:
        nb = index_img[int(start) :][plin_b]
        hit = np.flatnonzero(nb != empty_val)
        hits.append(hit)
        nbs.append(nb.take(hit))
        counts.append(hit.shape[0])
    hit = np.concatenate(hits)
    qn = np.concatenate(nbs).astype(np.intp)
    thr = g.take(hit)
    thr += g.take(qn)
    thr *= thr
    diff = xt[0].take(qn)
    diff -= xt[0].take(hit)
    d2 = diff * diff
    for c in (1, 2):
        diff = xt[c].take(qn)
        diff -= xt[c].take(hit)
        diff *= diff
        d2 += diff
    ok = np.flatnonzero(d2 <= thr)
    return hit.take(ok), qn.take(ok), np.repeat(np.arange(len(counts)), counts).take(ok)


def window_pairs_by_point(
    proj: Projection, window_h: int, window_w: int, max_3d_dist_m: float, max_3d_dist_rel: float
) -> tuple[np.ndarray, np.ndarray]:
    """The correlated pairs of :func:`window_pairs` (the same set, p before q in pixel order), sorted by (p, q).

    Sorted by (p, q), each point's pairs as first member come in ascending q and, read backwards, each point's
    pairs as second member in descending p: exactly the order in which :func:`window_pairs` meets them, so a
    sequential per-point sum over either gives the same bits.  The neighbours of a point in row v + dy
    (dy = 0..window_h // 2) are a contiguous run of the (pixel-sorted) points, found through a prefix count of
    the occupied pixels (the points must be sorted by pixel index, as :class:`Projection` holds them); no
    per-offset pass over the points.  Returns int32 p, q.
    """
    K = len(proj)
    W = proj.width
    ry, rx = window_h // 2, window_w // 2
    if K == 0 or (ry == 0 and rx == 0):
        empty = np.zeros(0, dtype=np.int32)
        return empty, empty
    v = proj.v.astype(np.intp)
    u = proj.u.astype(np.intp)
    v0 = int(v.min())
    rows = int(v.max()) - v0 + 1 + ry
    row0 = (v - v0) * W
    # before[i] = number of points whose (cropped) pixel index is below i
    occupied = np.zeros(rows * W + 1, dtype=np.int32)
    occupied[row0 + u + 1] = 1
    before = np.cumsum(occupied, dtype=np.int32)
    # the run of each (point, dy) as [lo, hi) in the sorted points, point-major (K, ry + 1)
    dy_w = W * np.arange(ry + 1, dtype=np.intp)
    lo_pix = (row0 + np.maximum(u - rx, 0))[:, None] + dy_w
    lo_pix[:, 0] = row0 + u + 1  # own row: the pixels right of the point only
    hi_pix = (row0 + np.minimum(u + rx, W - 1) + 1)[:, None] + dy_w
    start = before.take(lo_pix).ravel()
    count = before.take(hi_pix).ravel()
    count -= start
    by_dy = count.reshape(K, ry + 1)
    per_point = by_dy[:, 0].copy()
    for dy in range(1, ry + 1):  # column adds: numpy's reduction over a short axis is slow
        per_point += by_dy[:, dy]
    n = int(per_point.sum())
    # expand the runs (p-major, dy-minor, ascending q): q steps by 1 inside a run and jumps to the next run's
    # start, so it is the running sum of those steps
    runs = np.flatnonzero(count)
    r_start, r_count = start.take(runs), count.take(runs)
    step = np.ones(n, dtype=np.intp)
    first = np.cumsum(r_count) - r_count
    step[first[1:]] = r_start[1:] - (r_start[:-1] + r_count[:-1] - 1)
    if n:
        step[0] = r_start[0]
    q = np.cumsum(step, out=step)
    p = np.repeat(np.arange(K, dtype=np.int32), per_point)
    # the 3-D test of window_pairs, operation for operation (float32): |X_q - X_p|^2 <= (g_p + g_q)^2;
    # the p side is a repeat of the point's values (p-major order), the q side a near-sequential gather
    xt, g = pair_thresholds(proj, max_3d_dist_m, max_3d_dist_rel)
    thr = np.repeat(g, per_point)
    thr += g.take(q)
    thr *= thr
    diff = xt[0].take(q)
    diff -= np.repeat(xt[0], per_point)
    d2 = diff * diff
    for c in (1, 2):
        diff = xt[c].take(q)
        diff -= np.repeat(xt[c], per_point)
        diff *= diff
        d2 += diff
    ok = d2 <= thr
    return p[ok], q[ok].astype(np.int32)


def adi_values(proj: Projection, params: AdiParams | None = None, workspace: np.ndarray | None = None) -> np.ndarray:
    """Unscaled V (m/px, float32) of every point of the projection: one compiled pass over the half window.

    The pairs of :func:`window_pairs` in its order (offset-major, p ascending), the same float32 3-D test and
    value |Z_p - Z_q| / |offset|, summed per point in float64 as ``bincount(p) + bincount(q)`` would: the same
    bits as the vectorised formulation (a test keeps it as the oracle), without its pair arrays.
    ``workspace`` (:func:`index_workspace`) saves the index image's allocation; it is left all -1 again.
    """
    params = params or AdiParams()
    K = len(proj)
    ry, rx = params.window_h // 2, params.window_w // 2
    offsets = half_window_offsets(params.window_h, params.window_w)
    if K == 0 or offsets.shape[0] == 0:
        return np.zeros(K, dtype=np.float32)
    # uint16 indices (empty 65535) when they fit: the 37 passes over the image move half the memory
    index_img, plin, empty, Wp = _index_image(proj, ry, rx, workspace)
    xt, g = pair_thresholds(proj, params.max_3d_dist_m, params.max_3d_dist_rel)
    inv_dist = (1.0 / np.sqrt((offsets**2).sum(axis=1))).astype(np.float32)
    lin_off = offsets[:, 0] * Wp + offsets[:, 1]
    try:
        return _adi_kernel(index_img, empty, plin, lin_off, xt, g, inv_dist)
    finally:
        index_img[plin] = empty  # leave the workspace empty for the next call


@numba.njit(cache=True, nogil=True)
def _adi_kernel(
    index_img: np.ndarray,
    empty: int,
    plin: np.ndarray,
    lin_off: np.ndarray,
    xt: np.ndarray,
    g: np.ndarray,
    inv_dist: np.ndarray,
) -> np.ndarray:  # pragma: no cover
    """V per point: the loop of :func:`adi_values` (float32 test and values, float64 sums per side)."""
    K = plin.shape[0]
    sum_p = np.zeros(K)
    sum_q = np.zeros(K)
    count = np.zeros(K, dtype=np.int64)
    for o in range(lin_off.shape[0]):
        shift = lin_off[o]
        w = inv_dist[o]
        for p in range(K):
            q = index_img[plin[p] + shift]
            if q == empty:
                continue
            thr = g[p] + g[q]
            thr = thr * thr
            d = xt[0, q] - xt[0, p]
            d2 = d * d
            d = xt[1, q] - xt[1, p]
            d2 = d2 + d * d
            d = xt[2, q] - xt[2, p]
            d2 = d2 + d * d
            if d2 <= thr:
                val = np.float64(abs(xt[2, p] - xt[2, q]) * w)
                sum_p[p] += val
                sum_q[q] += val
                count[p] += 1
                count[q] += 1
    out = np.zeros(K, dtype=np.float32)
    for k in range(K):
        if count[k] > 0:
            out[k] = (sum_p[k] + sum_q[k]) / count[k]
    return out


def scale_adi(values: np.ndarray, params: AdiParams | None = None) -> np.ndarray:
    """V (m/px) -> [0, 1]: V / scale_m_per_px, clipped to 1 (float32)."""
    params = params or AdiParams()
    return np.minimum(np.asarray(values, dtype=np.float32) / np.float32(params.scale_m_per_px), np.float32(1.0))


def adi_image(proj: Projection, params: AdiParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scaled ADI (H, W) float32 in [0, 1] and its validity mask (the pixel holds a point)."""
    params = params or AdiParams()
    img = proj.image(scale_adi(adi_values(proj, params), params))
    return img, proj.mask()


def adi_values_reference(proj: Projection, params: AdiParams | None = None) -> np.ndarray:
    """Slow, obviously-correct V (m/px) with plain loops over pixels and window offsets (the tests' oracle)."""
    params = params or AdiParams()
    H, W = proj.height, proj.width
    owner = -np.ones((H, W), dtype=np.int64)
    for k in range(len(proj)):
        owner[int(proj.v[k]), int(proj.u[k])] = k
    pts = proj.xyz.astype(np.float64)
    ry, rx = params.window_h // 2, params.window_w // 2
    out = np.zeros(len(proj), dtype=np.float32)
    for k in range(len(proj)):
        y, x = int(proj.v[k]), int(proj.u[k])
        cx, cy, cz = pts[k]
        r_c = (cx * cx + cy * cy + cz * cz) ** 0.5
        total, m = 0.0, 0
        for ny in range(y - ry, y + ry + 1):
            for nx in range(x - rx, x + rx + 1):
                if (ny == y and nx == x) or ny < 0 or ny >= H or nx < 0 or nx >= W:
                    continue
                n = owner[ny, nx]
                if n < 0:
                    continue
                qx, qy, qz = pts[n]
                dist3 = ((qx - cx) ** 2 + (qy - cy) ** 2 + (qz - cz) ** 2) ** 0.5
                r_n = (qx * qx + qy * qy + qz * qz) ** 0.5
                if dist3 > params.max_3d_dist_m + params.max_3d_dist_rel * 0.5 * (r_c + r_n):
                    continue
                total += abs(cz - qz) / ((nx - x) ** 2 + (ny - y) ** 2) ** 0.5
                m += 1
        out[k] = total / m if m else 0.0
    return out
