"""Geometry: rigid transforms, relative LiDAR transforms, registration, projection and the z-buffer."""

from __future__ import annotations

import numpy as np
import pytest
from adi_prep.geometry import (
    as_homogeneous,
    invert_rigid,
    merge_projections,
    previous_scan_indices,
    project_to_image,
    register_scans,
    relative_velo_transform,
    transform_points,
    velo_to_image_matrix,
    zbuffer_nearest,
)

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


def test_transform_points_by_hand():
    T = np.eye(4)
    T[:3, :3] = rot_z(np.pi / 2)
    T[:3, 3] = [1.0, 2.0, 3.0]
    out = transform_points(T, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 5.0]]))
    # Rz(90) maps x -> y, y -> -x
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [0.0, 2.0, 8.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(T[:3], np.zeros((1, 3))), [[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError):
        transform_points(T, np.zeros(3))
    with pytest.raises(ValueError):
        as_homogeneous(np.eye(3))


def test_invert_rigid_is_the_matrix_inverse():
    T = np.eye(4)
    T[:3, :3] = rot_z(0.3)
    T[:3, 3] = [4.0, -1.0, 0.5]
    np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)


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
    x_s = transform_points(T_vi @ invert_rigid(T_w_s), X_w)
    x_t = transform_points(T_vi @ invert_rigid(T_w_t), X_w)
    T_ts = relative_velo_transform(T_w_t, T_w_s, T_vi)
    np.testing.assert_allclose(transform_points(T_ts, x_s), x_t, atol=1e-9)
    reg = register_scans([x_s, x_t], [T_ts, np.eye(4)])
    np.testing.assert_allclose(reg[0], x_t, atol=1e-9)
    # pure forward motion of 1 m: a point 10 m ahead in scan s is 9 m ahead in scan t
    T_w_s2 = np.eye(4)
    T_w_t2 = np.eye(4)
    T_w_t2[0, 3] = 1.0
    out = transform_points(relative_velo_transform(T_w_t2, T_w_s2, np.eye(4)), np.array([[10.0, 0.0, 0.0]]))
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
    b = project_to_image(transform_points(T, pts[:, :3]).astype(np.float32), P, 40, 100)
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
