"""Training targets: aggregated depth, surface normals and road labels (reference.md §4, docs/architecture.md).

- Depth: camera z of the aggregated t, t-1, t-2 points (all registered into frame t), nearest per pixel
  (:func:`adi_prep.geometry.merge_projections`); 0 = unknown.
- Normals: the projected LiDAR depth is sparse (beams 4-6 px apart), so SNE's central differences of inverse
  depth would be undefined almost everywhere.  Instead each depth pixel's normal is the plane normal of its 3-D
  neighbours: the points of a 15 x 15 px window (wider than the ADI's 15 x 5: five columns span only ~3 cm
  across a beam at 10 m, too narrow for a plane fit; measured on a simulated scan with 2 cm range noise:
  15 x 5 gives 4 % valid ground pixels at 69 deg error, 15 x 15 58 % at 8 deg) that pass the ADI's 3-D test,
  plus the centre; normal = eigenvector of the smallest eigenvalue of their covariance (closed form for 3x3
  symmetric matrices), rotated into the camera frame (x right, y down, z forward) and turned toward the
  camera (n · p < 0).  Invalid (normals 0, mask False) where fewer than ``min_points`` points, or the points
  are nearly collinear (λ_mid < ``min_planarity`` · λ_max), or not flat (λ_min > ``max_curvature`` · λ_mid).
- Label: 1 road, 0 non-road, 255 not evaluated (road benchmark: the valid area of gt_image_2; synthetic raw
  drives: groundtruth/road_mask, 255 = road -> 1, else 0, all pixels evaluated; no ground truth: all 255).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from adi_prep.adi._kernels import window_moment_sums
from adi_prep.geometry.projection import Projection
from adi_prep.geometry.transforms import as_homogeneous

LABEL_IGNORE = 255


@dataclass(frozen=True)
class NormalParams:
    """Neighbourhood and acceptance tests of the PCA normals (window and 3-D threshold as the ADI's)."""

    window_h: int = 15
    window_w: int = 15  # wider than the ADI's: 5 columns span only ~3 cm across a beam at 10 m (ill-posed plane)
    max_3d_dist_m: float = 0.3
    max_3d_dist_rel: float = 0.05
    min_points: int = 4  # centre included
    min_planarity: float = 0.02  # lambda_mid / lambda_max below = collinear (one beam line)
    max_curvature: float = 0.3  # lambda_min / lambda_mid above = no dominant plane

    def to_dict(self) -> dict:
        """Plain dict for the cache's ``params`` JSON."""
        return asdict(self)


def depth_image(proj: Projection, dtype=np.float32) -> np.ndarray:
    """(H, W) camera depth (``dtype``, float32 by default) of a (merged) projection, 0 = unknown."""
    return proj.image(proj.depth, dtype=dtype)


def symmetric_eig3(a00, a01, a02, a11, a12, a22) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (ascending l0 <= l1 <= l2) and the unit eigenvector of l0 of stacked symmetric 3x3 matrices.

    Closed-form trigonometric solution (Smith 1961); the eigenvector is the largest cross product of two rows
    of A - l0·I.  Inputs are (K,) arrays of the six distinct entries (computed in float64).  Written out component
    by component (no stacked (K, 3, 3) temporaries, no np.cross): about three times faster than the stacked form.
    """
    a00, a01, a02, a11, a12, a22 = (np.asarray(x, dtype=np.float64) for x in (a00, a01, a02, a11, a12, a22))
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    inv = 1.0 / np.where(p > 0, p, 1.0)
    # det(B / p) / 2 with B = A - q·I
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)) * inv**3
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    p2x = 2.0 * p
    l2 = q + p2x * np.cos(phi)
    l0 = q + p2x * np.cos(phi + 2.0 * np.pi / 3.0)
    l1 = 3.0 * q - l0 - l2
    # rows of A - l0·I: r0 = (d0, a01, a02), r1 = (a01, d1, a12), r2 = (a02, a12, d2)
    d0, d1, d2 = a00 - l0, a11 - l0, a22 - l0
    c01 = (a01 * a12 - a02 * d1, a02 * a01 - d0 * a12, d0 * d1 - a01 * a01)  # r0 x r1
    c02 = (a01 * d2 - a02 * a12, a02 * a02 - d0 * d2, d0 * a12 - a01 * a02)  # r0 x r2
    c12 = (d1 * d2 - a12 * a12, a12 * a02 - a01 * d2, a01 * a12 - d1 * a02)  # r1 x r2
    n01 = c01[0] ** 2 + c01[1] ** 2 + c01[2] ** 2
    n02 = c02[0] ** 2 + c02[1] ** 2 + c02[2] ** 2
    n12 = c12[0] ** 2 + c12[1] ** 2 + c12[2] ** 2
    use01 = (n01 >= n02) & (n01 >= n12)  # first largest, as argmax
    use02 = ~use01 & (n02 >= n12)
    n = np.where(use01, n01, np.where(use02, n02, n12))
    inv_n = 1.0 / np.sqrt(np.where(n > 0, n, 1.0))
    vec = np.empty((a00.shape[0], 3), dtype=np.float64)
    for c in range(3):
        vec[:, c] = np.where(use01, c01[c], np.where(use02, c02[c], c12[c])) * inv_n
    return l0, l1, l2, vec


_MOMENTS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def neighbour_moment_sums(proj: Projection, params: NormalParams | None = None) -> np.ndarray:
    """(K, 10) float64 count and raw moments [1, x, y, z, xx, xy, xz, yy, yz, zz] of each point's neighbours and itself.

    Neighbours: the correlated pairs p < q of :func:`window_pairs_by_point` (window and float32 3-D test) in both
    directions.  One compiled pass (:func:`adi_prep.adi._kernels.window_moment_sums`) that adds in the order of
    the sparse products A·F + Aᵀ·F + F (A the 0/1 adjacency of the pairs, scipy's coo_matmat_dense over the
    (p, q)-sorted pairs), so the same bits as that formulation (the tests keep it as the oracle).
    """
    params = params or NormalParams()
    # half thresholds 0.5 (max_3d_dist_m + max_3d_dist_rel |X|), operation for operation as window_pairs_by_point
    xt = np.ascontiguousarray(proj.xyz.T)
    g = np.sqrt(xt[0] * xt[0] + xt[1] * xt[1] + xt[2] * xt[2])
    g *= np.float32(0.5 * params.max_3d_dist_rel)
    g += np.float32(0.5 * params.max_3d_dist_m)
    u, v = proj.u.astype(np.int64), proj.v.astype(np.int64)
    ry, rx = params.window_h // 2, params.window_w // 2
    return window_moment_sums(u, v, np.ascontiguousarray(proj.xyz), g, proj.width, ry, rx)


def point_normals(proj: Projection, params: NormalParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals (K, 3) float32 in the points' own frame (velodyne of frame t) and a (K,) validity mask.

    From each point's count and raw moments over its neighbours plus itself (:func:`neighbour_moment_sums`), the
    covariance is E[X Xᵀ] - μ μᵀ (float64: at 80 m the cancellation costs ~1e-12 m², far below any accepted λ).
    :func:`point_normals_reference` is the plain-loop oracle.
    """
    params = params or NormalParams()
    K = len(proj)
    if K == 0:
        return np.zeros((0, 3), dtype=np.float32), np.zeros(0, dtype=bool)
    return normals_from_moment_sums(neighbour_moment_sums(proj, params), params)


def normals_from_moment_sums(S: np.ndarray, params: NormalParams) -> tuple[np.ndarray, np.ndarray]:
    """The normals (K, 3) float32 and validity mask of :func:`point_normals` from the (K, 10) moment sums."""
    K = S.shape[0]
    cnt = S[:, 0]
    valid = cnt >= params.min_points
    sel = np.flatnonzero(valid)
    St = S.T.take(sel, axis=1)  # (10, k): contiguous rows for the element-wise steps
    inv_c = 1.0 / St[0]
    mu = St[1:4] * inv_c
    cov = [St[4 + k] * inv_c - mu[i] * mu[j] for k, (i, j) in enumerate(_MOMENTS)]
    l0, l1, l2, vec_s = symmetric_eig3(*cov)
    ok = (l2 > 0) & (l1 >= params.min_planarity * l2) & (l0 <= params.max_curvature * np.maximum(l1, 1e-30))
    valid[sel[~ok]] = False
    out = np.zeros((K, 3), dtype=np.float32)
    good = np.flatnonzero(ok)
    out[sel.take(good)] = vec_s.take(good, axis=0)
    return out, valid


def point_normals_reference(
    proj: Projection, params: NormalParams | None = None, points: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Slow, obviously-correct normals with plain loops over pixels and window offsets (the tests' oracle).

    For each point (or only the indices ``points``): gather the window's occupied pixels whose point passes the
    3-D test (float64), add the centre, covariance about the mean, ``np.linalg.eigh``; the same acceptance tests
    as :func:`point_normals`.  Returns (K, 3) float32 normals (0 where invalid or not computed) and the mask.
    """
    params = params or NormalParams()
    H, W = proj.height, proj.width
    K = len(proj)
    owner = -np.ones((H, W), dtype=np.int64)
    for k in range(K):
        owner[int(proj.v[k]), int(proj.u[k])] = k
    pts = proj.xyz.astype(np.float64)
    ry, rx = params.window_h // 2, params.window_w // 2
    out = np.zeros((K, 3), dtype=np.float32)
    valid = np.zeros(K, dtype=bool)
    for k in range(K) if points is None else points:
        y, x = int(proj.v[k]), int(proj.u[k])
        c = pts[k]
        r_c = float(np.sqrt(c @ c))
        members = [c]
        for ny in range(max(0, y - ry), min(H, y + ry + 1)):
            for nx in range(max(0, x - rx), min(W, x + rx + 1)):
                n = owner[ny, nx]
                if n < 0 or n == k:
                    continue
                qn = pts[n]
                if np.sqrt((qn - c) @ (qn - c)) <= params.max_3d_dist_m + params.max_3d_dist_rel * 0.5 * (
                    r_c + np.sqrt(qn @ qn)
                ):
                    members.append(qn)
        if len(members) < params.min_points:
            continue
        P = np.asarray(members)
        C = np.cov(P.T, bias=True)
        w, V = np.linalg.eigh(C)
        if w[2] > 0 and w[1] >= params.min_planarity * w[2] and w[0] <= params.max_curvature * max(w[1], 1e-30):
            valid[k] = True
            out[k] = V[:, 0]
    return out, valid


def normals_image(
    proj: Projection, T_cam_velo: np.ndarray, params: NormalParams | None = None, dtype=np.float32
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) unit normals (``dtype``) in the camera frame, facing the camera, 0 = invalid; and the mask.

    ``T_cam_velo`` = R_rect_00 (4x4) · T_velo->cam (4x4): the rectified camera frame (x right, y down, z fwd).
    ``dtype=np.float16`` (the cache's) scatters the K normals straight into a half-size image.
    """
    n_velo, valid = point_normals(proj, params)
    T = as_homogeneous(T_cam_velo)
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    sel = np.flatnonzero(valid)
    n_v = n_velo.take(sel, axis=0)
    x_v = proj.xyz.take(sel, axis=0)
    n_cam = np.empty_like(n_v)
    dot = np.zeros(sel.shape[0], dtype=np.float32)
    for r in range(3):  # explicit multiply-adds on the valid points only (no BLAS threads for a 3x3 product)
        n_cam[:, r] = n_v[:, 0] * R[r, 0] + n_v[:, 1] * R[r, 1] + n_v[:, 2] * R[r, 2]
        dot += n_cam[:, r] * (x_v[:, 0] * R[r, 0] + x_v[:, 1] * R[r, 1] + x_v[:, 2] * R[r, 2] + t[r])
    n_cam *= np.where(dot > 0, np.float32(-1.0), np.float32(1.0))[:, None]  # face the camera: n · p < 0
    H, W = proj.height, proj.width
    lin = proj.v.take(sel).astype(np.intp) * W + proj.u.take(sel)
    img = np.zeros((H * W, 3), dtype=dtype)
    img[lin] = n_cam.astype(dtype, copy=False)
    mask = np.zeros(H * W, dtype=bool)
    mask[lin] = True
    return img.reshape(H, W, 3), mask.reshape(H, W)


def label_from_ground_truth(road: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Road-benchmark label: 1 road, 0 non-road inside the valid area, 255 outside (uint8)."""
    road = np.asarray(road, dtype=bool)
    valid = np.asarray(valid, dtype=bool)
    if road.shape != valid.shape:
        raise ValueError(f"road {road.shape} and valid {valid.shape} masks differ in shape")
    return np.where(valid, road.astype(np.uint8), np.uint8(LABEL_IGNORE)).astype(np.uint8)


def label_from_road_mask(mask: np.ndarray) -> np.ndarray:
    """Synthetic groundtruth/road_mask (uint8 0/255, or bool): 1 road, 0 elsewhere, every pixel evaluated."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    return (mask > (127 if mask.dtype != bool else 0)).astype(np.uint8)


def unknown_label(height: int, width: int) -> np.ndarray:
    """All pixels not evaluated (255): frames without ground truth."""
    return np.full((height, width), LABEL_IGNORE, dtype=np.uint8)
