"""Geometry: relative LiDAR transforms, registration, projection and the z-buffer."""

from __future__ import annotations

import numpy as np
import pytest
from adi_prep._testing.fakedrive import P_RECT_02, R_RECT_00, VELO_TO_CAM_R, VELO_TO_CAM_T, FakeDriveConfig
from adi_prep._testing.fakedrive import scan as fake_scan
from adi_prep.base import rigid
from adi_prep.geometry import (
    Projection,
    merge_projections,
    previous_scan_indices,
    project_to_image,
    register_scans,
    relative_velo_transform,
    velo_to_image_matrix,
)
from oracles.geometry import zbuffer_nearest

# velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd)
R_CAM_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def simple_P(f: float = 100.0, cx: float = 50.0, cy: float = 20.0) -> np.ndarray:
    """P_rect = [K | 0], R_rect = I, T_velo->cam = the axis swap: a projection computable by hand."""
    P_rect = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=float)
    T = np.eye(4)
    T[:3, :3] = R_CAM_VELO
    return velo_to_image_matrix(P_rect, np.eye(3), T)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_relative_transform_maps_a_world_point_between_scan_frames():
    # A fixed world point seen from two IMU poses: the relative transform must map its velodyne coordinates
    # in scan s to those in scan t (reference.md §1).
    T_vi = np.eye(4)
    T_vi[:3, 3] = [-0.81, 0.32, -0.80]
    T_vi[:3, :3] = rot_z(0.01)
    T_w_t = np.eye(4)
    T_w_t[:3, :3] = rot_z(0.2)
    T_w_t[:3, 3] = [10.0, 3.0, 0.1]
    T_w_s = np.eye(4)
    T_w_s[:3, :3] = rot_z(0.15)
    T_w_s[:3, 3] = [9.0, 2.8, 0.1]
    X_w = np.array([[20.0, 5.0, 1.0]])
    x_s = rigid.apply(T_vi @ rigid.invert(T_w_s), X_w)
    x_t = rigid.apply(T_vi @ rigid.invert(T_w_t), X_w)
    T_ts = relative_velo_transform(T_w_t, T_w_s, T_vi)
    np.testing.assert_allclose(rigid.apply(T_ts, x_s), x_t, atol=1e-9)
    reg = register_scans([x_s, x_t], [T_ts, np.eye(4)])
    np.testing.assert_allclose(reg[0], x_t, atol=1e-9)
    # pure forward motion of 1 m: a point 10 m ahead in scan s is 9 m ahead in scan t
    T_w_s2 = np.eye(4)
    T_w_t2 = np.eye(4)
    T_w_t2[0, 3] = 1.0
    out = rigid.apply(relative_velo_transform(T_w_t2, T_w_s2, np.eye(4)), np.array([[10.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[9.0, 0.0, 0.0]], atol=1e-12)


def test_start_of_drive_rule():
    assert previous_scan_indices(0) == [0, 0]
    assert previous_scan_indices(1) == [0, 0]
    assert previous_scan_indices(2) == [1, 0]
    assert previous_scan_indices(7) == [6, 5]
    assert previous_scan_indices(5, first=4) == [4, 4]
    # an unreadable scan t-1 is replaced by the next existing one (t itself here)
    avail = [True, True, True, False, True]
    assert previous_scan_indices(4, available=avail) == [4, 2]


def test_projection_by_hand():
    P = simple_P()
    pts = np.array(
        [
            [10.0, 1.0, -0.5, 0.3],  # cam (-1, 0.5, 10): u = 100*-0.1+50 = 40, v = 100*0.05+20 = 25
            [-5.0, 0.0, 0.0, 0.0],  # behind the camera
            [10.0, 10.0, 0.0, 0.0],  # u = -50: outside
            [0.05, 0.0, 0.0, 0.0],
        ],  # 5 cm in front: below min_depth
        dtype=np.float32,
    )
    proj = project_to_image(pts, P, 40, 100)
    assert len(proj) == 1
    assert (proj.u[0], proj.v[0]) == (40, 25)
    np.testing.assert_allclose(proj.depth, [10.0], rtol=1e-6)
    np.testing.assert_allclose(proj.xyz, [[10.0, 1.0, -0.5]], rtol=1e-6)
    assert proj.index.tolist() == [0]
    img = proj.image(proj.depth)
    assert img.shape == (40, 100) and img[25, 40] == pytest.approx(10.0) and np.count_nonzero(img) == 1


def test_projection_rounds_to_nearest_pixel_and_keeps_the_border_half_pixels():
    P = simple_P(f=100.0, cx=0.0, cy=0.0)
    # camera x / z = -0.0049 -> u = -0.49 -> pixel 0; -0.0051 -> u = -0.51 -> outside; 0.0349 -> u = 3.49 -> 3
    xs = np.array([-0.0049, -0.0051, 0.0349, 0.0351])
    pts = np.stack([np.ones(4), -xs, -0.001 * np.arange(4)], axis=1)  # v = 0.1 k: all round to row 0
    proj = project_to_image(pts, P, 10, 10)
    got = sorted(zip(proj.index.tolist(), proj.u.tolist(), strict=True))
    assert got == [(0, 0), (2, 3), (3, 4)]


def test_zbuffer_keeps_the_nearest_point_per_pixel():
    P = simple_P()
    # three points on the same ray (same pixel) at 5, 12 and 8 m, plus one elsewhere
    ray = np.array([1.0, 0.1, -0.05])
    pts = np.stack([ray * 12.0, ray * 5.0, ray * 8.0, np.array([20.0, -1.0, 0.0])]).astype(np.float32)
    proj = project_to_image(pts, P, 40, 100)
    assert len(proj) == 2
    same = proj.index[proj.index != 3]
    assert same.tolist() == [1]
    np.testing.assert_allclose(proj.depth[proj.index == 1], [5.0], rtol=1e-6)
    # PLARD's range z-buffer gives the same winner here; a slow loop agrees on random collisions
    rng = np.random.default_rng(1)
    lin = rng.integers(0, 50, 400)
    depth = rng.uniform(1.0, 60.0, 400).astype(np.float32)
    win = zbuffer_nearest(lin, depth)
    expect = {}
    for i, (pix, d) in enumerate(zip(lin, depth, strict=True)):
        if pix not in expect or d < depth[expect[pix]]:
            expect[pix] = i
    assert sorted(win.tolist()) == sorted(expect.values())
    assert np.all(np.diff(lin[win]) > 0)  # ordered by pixel


def test_registered_projection_equals_transform_then_project():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([2, -10, -2], [40, 10, 2], (3000, 3)), rng.random((3000, 1))], 1)
    pts = pts.astype(np.float32)
    T = np.eye(4)
    T[:3, :3] = rot_z(0.05)
    T[:3, 3] = [-1.0, 0.2, 0.01]
    P = simple_P()
    a = project_to_image(pts, P, 40, 100, T_t_s=T)
    b = project_to_image(rigid.apply(T, pts[:, :3]).astype(np.float32), P, 40, 100)
    assert np.array_equal(a.index, b.index)
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-4)
    merged = merge_projections([a, b])
    assert len(merged) == len(a)


def _project_loop(pts: np.ndarray, P: np.ndarray, H: int, W: int, min_depth: float = 0.1) -> dict:
    """Plain per-point projection (float64, divide then round): pixel -> (input index, depth) of the nearest."""
    best: dict = {}
    for i, x in enumerate(np.asarray(pts, dtype=np.float64)[:, :3]):
        y = P @ np.append(x, 1.0)
        if y[2] <= min_depth:
            continue
        u, v = int(np.floor(y[0] / y[2] + 0.5)), int(np.floor(y[1] / y[2] + 0.5))
        if 0 <= u < W and 0 <= v < H and ((v, u) not in best or y[2] < best[(v, u)][1]):
            best[(v, u)] = (i, y[2])
    return best


@pytest.mark.parametrize("layout", ["n4_float32", "n3_float64"])
def test_projection_equals_a_plain_per_point_loop(layout):
    # a full 360-degree cloud (points behind, beside, above the camera, and many pixel collisions)
    rng = np.random.default_rng(3)
    n = 4000
    az = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.5, 30.0, n)
    pts = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2.0, 1.0, n), rng.random(n)], 1)
    pts = pts.astype(np.float32) if layout == "n4_float32" else pts[:, :3].astype(np.float32).astype(np.float64)
    P = simple_P(f=40.0, cx=50.0, cy=20.0)
    proj = project_to_image(pts, P, 40, 100)
    ref = _project_loop(pts, P, 40, 100)
    got = {
        (int(v), int(u)): (int(i), float(d)) for u, v, i, d in zip(proj.u, proj.v, proj.index, proj.depth, strict=True)
    }
    assert len(ref) > 300 and set(got) == set(ref)
    for pix, (i, d) in ref.items():
        # float32 vs float64: the winner may differ only between points at (nearly) the same depth
        assert got[pix][0] == i or abs(got[pix][1] - d) < 1e-4 * d, pix
        assert got[pix][1] == pytest.approx(d, rel=1e-5)
    np.testing.assert_allclose(proj.xyz, np.asarray(pts, dtype=np.float32)[proj.index, :3])
    assert proj.xyz.shape == (len(proj), 3) and proj.xyz.flags.c_contiguous


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        project_to_image(np.zeros((5, 2)), simple_P(), 10, 10)
    with pytest.raises(ValueError):
        project_to_image(np.zeros((5, 3)), simple_P(), 10, 10, nearest_by="height")


# ---- the compiled projection against the numpy formulation (bit for bit) ------------------------------------------
def _affine_row_np(cols, m: np.ndarray) -> np.ndarray:
    out = cols[0] * np.float32(m[0])
    tmp = cols[1] * np.float32(m[1])
    out += tmp
    np.multiply(cols[2], np.float32(m[2]), out=tmp)
    out += tmp
    out += np.float32(m[3])
    return out


def _rigid_small_np(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    out = np.empty((xyz.shape[0], 3), dtype=np.float32)
    for r in range(3):
        out[:, r] = xyz[:, 0] * R[r, 0] + xyz[:, 1] * R[r, 1] + xyz[:, 2] * R[r, 2] + t[r]
    return out


def _project_numpy(pts, P_velo_to_img, height, width, T_t_s=None, min_depth=0.1, nearest_by="depth") -> Projection:
    """project_to_image in numpy (float32 rows, takes, the sorted-key z-buffer): the kernels' bit oracle."""
    pts = np.asarray(pts)
    xyz = pts[:, :3].astype(np.float32, copy=False)
    P = np.asarray(P_velo_to_img, dtype=np.float64).reshape(3, 4)
    T = np.eye(4) if T_t_s is None else rigid.as_homogeneous(T_t_s)
    M = (P @ T).astype(np.float32)
    w_all = _affine_row_np((xyz[:, 0], xyz[:, 1], xyz[:, 2]), M[2])
    front = np.flatnonzero(w_all > np.float32(min_depth))
    src = pts if pts.dtype == np.float32 and pts.flags.c_contiguous else np.ascontiguousarray(xyz)
    rows = src.take(front, axis=0)
    w = w_all.take(front)
    x = _affine_row_np((rows[:, 0], rows[:, 1], rows[:, 2]), M[0])
    hw = np.float32(0.5) * w
    in_u = np.flatnonzero((x >= -hw) & (x < np.float32(width) * w - hw))
    rows = rows.take(in_u, axis=0)
    w, hw, x = w.take(in_u), hw.take(in_u), x.take(in_u)
    y = _affine_row_np((rows[:, 0], rows[:, 1], rows[:, 2]), M[1])
    keep_f = np.flatnonzero((y >= -hw) & (y < np.float32(height) * w - hw))
    keep = front.take(in_u.take(keep_f))
    depth = w.take(keep_f)
    inv_w = np.float32(1.0) / depth
    u = np.floor(x.take(keep_f) * inv_w + np.float32(0.5)).astype(np.int32)
    v = np.floor(y.take(keep_f) * inv_w + np.float32(0.5)).astype(np.int32)
    np.clip(u, 0, width - 1, out=u)
    np.clip(v, 0, height - 1, out=v)
    if nearest_by == "depth":
        win = zbuffer_nearest(v.astype(np.int64) * width + u, depth)
        sel = keep.take(win)
        xyz_t = _rigid_small_np(T, src.take(sel, axis=0))
    else:
        xyz_all = _rigid_small_np(T, src.take(keep, axis=0))
        win = zbuffer_nearest(v.astype(np.int64) * width + u, np.sqrt((xyz_all * xyz_all).sum(axis=1)))
        sel = keep.take(win)
        xyz_t = xyz_all.take(win, axis=0)
    xyz_t = np.ascontiguousarray(xyz_t, dtype=np.float32)
    return Projection(u.take(win), v.take(win), xyz_t, depth.take(win), sel.astype(np.int64), int(height), int(width))


def _merge_numpy(projections: list[Projection]) -> Projection:
    """merge_projections as the sorted-key z-buffer over the concatenated projections: the kernel's bit oracle."""
    H, W = projections[0].height, projections[0].width
    u, v, xyz, depth, index = (np.concatenate([getattr(p, f) for p in projections]) for f in FIELDS)
    win = zbuffer_nearest(v.astype(np.int64) * W + u, depth)
    return Projection(u.take(win), v.take(win), xyz.take(win, axis=0), depth.take(win), index.take(win), H, W)


FIELDS = ("u", "v", "xyz", "depth", "index")


def assert_same_bits(got: Projection, ref: Projection) -> None:
    """Every array of the two projections: the same dtype, shape and bytes."""
    assert (got.height, got.width) == (ref.height, ref.width)
    for f in FIELDS:
        a, b = getattr(got, f), getattr(ref, f)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f
    assert got.xyz.flags.c_contiguous


def _kitti_P() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = VELO_TO_CAM_R
    T[:3, 3] = VELO_TO_CAM_T
    return velo_to_image_matrix(P_RECT_02, R_RECT_00, T)


def _registration(dx: float, yaw: float) -> np.ndarray:
    """A scan dx ahead (with a little pitch and roll, so that no row of R is trivial) and yawed."""
    T = np.eye(4)
    c, s = np.cos(0.3 * yaw), np.sin(0.3 * yaw)
    T[:3, :3] = rot_z(yaw) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T[:3, 3] = [dx, 0.03 * dx, -0.01 * dx]
    return T


def _edge_points(M: np.ndarray, H: int, W: int, rng: np.random.Generator, n: int = 300_000) -> np.ndarray:
    """Points whose float32 x (y) is exactly on an image border (x = -0.5 w, x = W w - 0.5 w; y likewise) or whose
    rounded sub-pixel position x·(1/w) + 0.5 is exactly an integer (on a pixel edge), and as many beside them.

    Random positions on each border (on random pixel edges) at 3-40 m, inside along the other axis, are
    back-projected (float64), rounded to float32 and moved by -3..3 ulps per coordinate.  The float32 rows have
    large intermediates, so only about 1 in 10^4 lands exactly on the left (top) border: the exact ones are
    kept, up to 300 a border, with 300 that miss by float32 rounding.
    """
    M64 = M.astype(np.float64)
    half, out = np.float32(0.5), []
    for row, edge in ((0, -0.5), (0, W - 0.5), (1, -0.5), (1, H - 0.5), (0, None), (1, None)):
        size = (W, H)[row]
        w = rng.uniform(3, 40, n)
        img = np.empty((n, 2))
        img[:, row] = rng.integers(1, size, n) - 0.5 if edge is None else edge
        img[:, 1 - row] = rng.uniform(0, (W, H)[1 - row] - 1, n)
        rhs = np.stack([img[:, 0] * w, img[:, 1] * w, w], 1) - M64[:, 3]
        p = np.linalg.solve(M64[:, :3], rhs.T).T.astype(np.float32)
        p.view(np.int32)[:] += rng.integers(-3, 4, p.shape).astype(np.int32)
        wf, xr = _affine_row_np(p.T, M[2]), _affine_row_np(p.T, M[row])
        if edge is None:
            sub = xr * (np.float32(1.0) / wf) + half
            on = sub == np.floor(sub)
        else:
            on = (xr == -half * wf) if edge < 0 else (xr == np.float32(size) * wf - half * wf)
        out += [p[on][:300], p[~on][:300]]
    return np.concatenate(out)


@pytest.fixture(scope="module")
def kitti_scans():
    """Three KITTI-size street scans (~127k points each: t, t-1, t-2 from 0.8 m apart) with test points appended.

    Appended to scan t: points on the borders and pixel edges (:func:`_edge_points`), then exact copies of 2000
    of its points (same pixel, same depth: the earlier index must win) and copies 1 ulp nearer in x (depths equal
    after the dropped bits).  Returns the scans, the copied indices and where the copies start.
    """
    cfg = FakeDriveConfig(n_beams=64, n_azimuth=2000)
    rng = np.random.default_rng(5)
    scans = []
    for k in range(3):
        T = np.eye(4)
        T[:3, :3] = rot_z(0.01 * k)
        T[:3, 3] = [-0.8 * k, 0.0, 1.73]
        scans.append(fake_scan(T, cfg, rng))
    border = _edge_points(_kitti_P().astype(np.float32), 375, 1242, rng)
    border = np.concatenate([border, rng.random((len(border), 1), dtype=np.float32)], 1)
    pick = rng.choice(len(scans[0]), 2000, replace=False)
    same = scans[0][pick]
    nearer = same.copy()
    nearer[:, 0] = np.nextafter(nearer[:, 0], np.float32(-np.inf))
    first_copy = len(scans[0]) + len(border)
    scans[0] = np.concatenate([scans[0], border, same, nearer])
    return scans, pick, first_copy


def _layouts(pts: np.ndarray) -> dict:
    """The input layouts project_to_image takes: (N, 4) float32, (N, 3) float64, strided float32."""
    doubled = np.repeat(pts, 2, axis=0)
    return {"n4_float32": pts, "n3_float64": pts[:, :3].astype(np.float64), "strided": doubled[::2]}


def _kitti_projections(scans: list, nearest_by: str = "depth", fn=project_to_image) -> list[Projection]:
    """Scan t as is, t-1 and t-2 registered into t (the cache's three projections of a frame)."""
    P = _kitti_P()
    return [
        fn(pts, P, 375, 1242, T_t_s=None if k == 0 else _registration(-0.8 * k, 0.01 * k), nearest_by=nearest_by)
        for k, pts in enumerate(scans)
    ]


@pytest.mark.parametrize("nearest_by", ["depth", "range"])
def test_compiled_projection_has_the_bits_of_the_numpy_code(kitti_scans, nearest_by):
    scans = kitti_scans[0]
    for name in ("n4_float32", "n3_float64", "strided"):
        layouts = [_layouts(pts)[name] for pts in scans]
        got = _kitti_projections(layouts, nearest_by)
        ref = _kitti_projections(layouts, nearest_by, fn=_project_numpy)
        for g, r in zip(got, ref, strict=True):
            assert len(r) > 10000, name
            assert_same_bits(g, r)


def test_the_test_scan_has_borders_points_behind_and_ties(kitti_scans):
    # what the bit test relies on: points behind the camera, float32 x (y) exactly on each border and on pixel
    # edges, exact copies (equal keys), and 1-ulp nearer copies whose depth bits agree after the dropped bits
    # (drop >= 1 at this size)
    scans, pick, first = kitti_scans
    pts = scans[0]
    M = _kitti_P().astype(np.float32)
    cols = (pts[:, 0], pts[:, 1], pts[:, 2])
    w, x, y = (_affine_row_np(cols, M[r]) for r in (2, 0, 1))
    hw = np.float32(0.5) * w
    front = w > np.float32(0.1)
    assert np.count_nonzero(~front) > 50000
    for edge in (x == -hw, x == np.float32(1242) * w - hw, y == -hw, y == np.float32(375) * w - hw):
        assert np.count_nonzero(edge & front) >= 5
    inside = front & (x >= -hw) & (x < np.float32(1242) * w - hw) & (y >= -hw) & (y < np.float32(375) * w - hw)
    with np.errstate(divide="ignore", invalid="ignore"):
        for sub in (x * (np.float32(1.0) / w) + np.float32(0.5), y * (np.float32(1.0) / w) + np.float32(0.5)):
            assert np.count_nonzero(inside & (sub == np.floor(sub)) & (sub > 1)) >= 100  # on interior pixel edges
    inv_w = np.float32(1.0) / w[inside]
    u = np.clip(np.floor(x[inside] * inv_w + np.float32(0.5)), 0, 1241).astype(np.int64)
    v = np.clip(np.floor(y[inside] * inv_w + np.float32(0.5)), 0, 374).astype(np.int64)
    drop = int((v * 1242 + u).max()).bit_length() + (int(np.count_nonzero(inside)) - 1).bit_length() + 31 - 63
    assert drop >= 1
    orig, near = pick, np.arange(first + 2000, first + 4000)
    bits = w.view(np.int32)
    tie = inside[orig] & inside[near] & (w[near] < w[orig]) & (bits[near] >> drop == bits[orig] >> drop)
    assert np.count_nonzero(tie) > 20
    won = project_to_image(pts, _kitti_P(), 375, 1242).index
    assert not np.isin(won, np.arange(first, first + 2000)).any()  # exact copies never win
    assert not np.isin(won, near[tie]).any()  # nor the nearer copies that tie on the key
    assert np.isin(won, orig[tie]).any()


def test_compiled_projection_empty_and_degenerate_inputs():
    P = _kitti_P()
    behind = np.array([[-5.0, 0.0, 0.0, 0.1], [-20.0, 3.0, 1.0, 0.2]], dtype=np.float32)
    for pts in (behind, np.zeros((0, 4), np.float32), np.zeros((0, 3))):
        for by in ("depth", "range"):
            empty = project_to_image(pts, P, 375, 1242, nearest_by=by)
            assert len(empty) == 0
            assert_same_bits(empty, _project_numpy(pts, P, 375, 1242, nearest_by=by))
            assert_same_bits(merge_projections([empty, empty]), _merge_numpy([empty, empty]))
    # a negative min_depth (the inside test still keeps w > 0 only), huge, inf and NaN coordinates
    rng = np.random.default_rng(2)
    pts = rng.uniform(-20, 20, (4000, 4)).astype(np.float32)
    pts[:300, :3] = rng.choice(np.array([np.nan, np.inf, -np.inf, 3e38, -3e38, 0.0], np.float32), (300, 3))
    for min_depth in (-50.0, 0.0, np.nan):
        for by in ("depth", "range"):
            got = project_to_image(pts, simple_P(), 40, 100, min_depth=min_depth, nearest_by=by)
            with np.errstate(over="ignore", invalid="ignore"):
                ref = _project_numpy(pts, simple_P(), 40, 100, min_depth=min_depth, nearest_by=by)
            assert_same_bits(got, ref)


def test_compiled_merge_has_the_bits_of_the_sorted_keys(kitti_scans):
    projs = _kitti_projections(kitti_scans[0])
    merged = merge_projections(projs)
    assert len(merged) > 30000
    assert_same_bits(merged, _merge_numpy(projs))
    # the same projection twice (every pixel ties: the first wins), with an empty one, in another order, alone
    empty = project_to_image(np.zeros((0, 4), np.float32), _kitti_P(), 375, 1242)
    for group in ([projs[0], projs[0]], [projs[1], empty, projs[0]], projs[::-1], [projs[2]]):
        assert_same_bits(merge_projections(group), _merge_numpy(group))
    # a copy 0-15 ulps nearer: which one wins depends on the depth bits dropped from the keys (3 here)
    rng = np.random.default_rng(4)
    nearer = projs[0].depth.copy()
    nearer.view(np.int32)[:] -= rng.integers(0, 16, len(nearer)).astype(np.int32)
    p0 = projs[0]
    copy = Projection(p0.u, p0.v, p0.xyz + np.float32(1), nearer, p0.index + 10**6, p0.height, p0.width)
    assert 0 < np.count_nonzero(merge_projections([p0, copy]).index >= 10**6) < len(p0)  # some of each win
    for group in ([p0, copy], [copy, p0], [projs[1], p0, copy]):
        assert_same_bits(merge_projections(group), _merge_numpy(group))
    # hand-made projections: float64 depth is taken as float32; pixels outside the image are refused
    n = 5000
    odd = Projection(
        u=rng.integers(0, 1300, n).astype(np.int32),
        v=rng.integers(0, 380, n).astype(np.int32),
        xyz=rng.random((n, 3)).astype(np.float32),
        depth=np.round(rng.uniform(1, 5, n), 1),
        index=np.arange(n),
        height=375,
        width=1242,
    )
    inside = Projection(odd.u % 1242, odd.v % 375, odd.xyz, odd.depth.astype(np.float32), odd.index, 375, 1242)
    for group in ([odd], [projs[2], odd]):
        with pytest.raises(ValueError, match="outside their 375 x 1242 image"):
            merge_projections(group)
    for group in ([inside], [inside, projs[1]]):
        assert_same_bits(merge_projections(group), _merge_numpy(group))
    # a negative depth is refused; -0.0 is a depth of 0 (the smaller input index wins the tie with +0.0)
    zero = Projection(
        inside.u[:2] * 0, inside.v[:2] * 0, inside.xyz[:2], np.float32([0.0, -0.0]), np.arange(2), 375, 1242
    )
    assert merge_projections([zero, zero]).index.tolist() == [0]
    neg = Projection(zero.u, zero.v, zero.xyz, np.float32([1.0, -1.0]), zero.index, 375, 1242)
    with pytest.raises(ValueError, match=">= 0"):
        merge_projections([neg])
    with pytest.raises(ValueError, match="int32 u, v"):
        merge_projections([Projection(zero.u.astype(np.int64), zero.v, zero.xyz, zero.depth, zero.index, 375, 1242)])


def test_deskew_takes_the_drivers_point_times_where_the_scan_has_them():
    """With point times given (a PointCloud2 time field), each point moves by R(w dt) x + v dt of its own time,
    whatever its azimuth (by hand: 10 m/s forward, 1 rad/s about z)."""
    from adi_prep.geometry.deskew import ScanTwist, deskew_scan

    scan = np.array([[5.0, 0.0, 0.0, 0.3], [1.0, 0.0, 0.0, 0.7]], dtype=np.float32)
    out = deskew_scan(scan, ScanTwist(np.array([10.0, 0.0, 0.0]), np.zeros(3)), dt=np.array([-0.05, 0.02]))
    np.testing.assert_allclose(out[:, 0], [4.5, 1.2], atol=1e-6)
    assert np.array_equal(out[:, 3], scan[:, 3])
    turned = deskew_scan(scan[1:], ScanTwist(np.zeros(3), np.array([0.0, 0.0, 1.0])), dt=np.array([0.1]))
    np.testing.assert_allclose(turned[0, :3], [np.cos(0.1), np.sin(0.1), 0.0], atol=1e-6)
    # both points straight ahead: from the azimuth they would get the same time and move alike
    same = deskew_scan(scan, ScanTwist(np.array([10.0, 0.0, 0.0]), np.zeros(3)))
    assert np.allclose(same[:, 0] - scan[:, 0], same[0, 0] - scan[0, 0])
    with pytest.raises(ValueError, match="1 point times for 2 points"):
        deskew_scan(scan, ScanTwist(np.zeros(3), np.zeros(3)), dt=np.array([0.0]))
