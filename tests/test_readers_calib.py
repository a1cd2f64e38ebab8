"""Calibration files: raw (three per date, pykitti's composed matrices) and road (per frame, every key)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from adi_prep.readers.calib import (
    ROAD_CALIB_KEYS,
    load_raw_calib,
    read_calib_file,
    read_road_calib,
    write_calib_file,
    write_road_calib,
)
from adi_prep.readers.errors import KittiFormatError, KittiMissingError

# Values read off the real 2011_09_26 calibration files.
R_RECT_00 = np.array(
    [
        [9.999239e-01, 9.837760e-03, -7.445048e-03],
        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
        [7.402527e-03, 4.351614e-03, 9.999631e-01],
    ]
)
VELO_R = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04],
        [1.480249e-02, 7.280733e-04, -9.998902e-01],
        [9.998621e-01, 7.523790e-03, 1.480755e-02],
    ]
)
VELO_T = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])
IMU_T = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])
P_RECT_02 = np.array(
    [
        [7.215377e02, 0.0, 6.095593e02, 4.485728e01],
        [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
        [0.0, 0.0, 1.0, 2.745884e-03],
    ]
)
P_RECT_03_03 = -3.395242e02
P_RECT_01_03 = -3.875744e02


@pytest.fixture(scope="module")
def date_dir(raw_sample_drive: Path) -> Path:
    return raw_sample_drive.parent


def test_read_calib_file_skips_non_numbers(date_dir: Path) -> None:
    values = read_calib_file(date_dir / "calib_cam_to_cam.txt")
    assert "calib_time" not in values
    assert values["corner_dist"].tolist() == [9.95e-02]
    assert values["S_rect_02"].tolist() == [1242.0, 375.0]
    assert values["P_rect_02"].shape == (12,)
    velo = read_calib_file(date_dir / "calib_velo_to_cam.txt", required=("R", "T", "delta_f"))
    assert velo["delta_f"].tolist() == [0.0, 0.0]


def test_missing_required_key_names_file_and_key(tmp_path: Path, date_dir: Path) -> None:
    path = tmp_path / "calib_velo_to_cam.txt"
    path.write_text(
        "".join(
            line for line in (date_dir / path.name).read_text().splitlines(keepends=True) if not line.startswith("T:")
        )
    )
    with pytest.raises(KittiFormatError) as err:
        read_calib_file(path, required=("R", "T"))
    assert str(err.value).startswith(str(path)) and "'T'" in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(KittiMissingError):
        read_calib_file(tmp_path / "nope.txt")
    with pytest.raises(KittiMissingError, match="calib_cam_to_cam.txt"):
        load_raw_calib(tmp_path)


def test_raw_calib_matrices(date_dir: Path) -> None:
    c = load_raw_calib(date_dir)
    np.testing.assert_array_equal(c.P_rect_20, P_RECT_02)
    np.testing.assert_array_equal(c.P_rect_02, P_RECT_02)
    assert c.P_rect_00.shape == c.P_rect_10.shape == c.P_rect_30.shape == (3, 4)
    assert c.P_rect_10[0, 3] == P_RECT_01_03 and c.P_rect_30[0, 3] == P_RECT_03_03
    assert c.R_rect_00.shape == (4, 4)
    np.testing.assert_array_equal(c.R_rect_00[:3, :3], R_RECT_00)
    np.testing.assert_array_equal(c.R_rect_00[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(c.R_rect_00[:3, 3], [0, 0, 0])
    np.testing.assert_array_equal(c.T_cam0_velo_unrect[:3, :3], VELO_R)
    np.testing.assert_array_equal(c.T_cam0_velo_unrect[:3, 3], VELO_T)
    np.testing.assert_array_equal(c.T_velo_imu[:3, 3], IMU_T)
    np.testing.assert_array_equal(c.K_cam2, P_RECT_02[:, :3])
    assert c.image_size(2) == (375, 1242)


def test_composed_matrices_by_hand(date_dir: Path) -> None:
    c = load_raw_calib(date_dir)
    unrect = np.eye(4)
    unrect[:3, :3], unrect[:3, 3] = VELO_R, VELO_T
    rect = np.eye(4)
    rect[:3, :3] = R_RECT_00
    t_cam0 = rect @ unrect
    np.testing.assert_allclose(c.T_cam0_velo, t_cam0, rtol=0, atol=1e-15)
    for cam, p03 in ((1, P_RECT_01_03), (2, 4.485728e01), (3, P_RECT_03_03)):
        shift = np.eye(4)
        shift[0, 3] = p03 / 7.215377e02  # pykitti: x translation from P_rect column 3 / fx
        expected = shift @ t_cam0
        np.testing.assert_allclose(getattr(c, f"T_cam{cam}_velo"), expected, rtol=0, atol=1e-15)
        np.testing.assert_allclose(c.T_cam_velo(cam), expected, rtol=0, atol=1e-15)
    imu = np.eye(4)
    imu[:3, :3] = read_calib_file(date_dir / "calib_imu_to_velo.txt")["R"].reshape(3, 3)
    imu[:3, 3] = IMU_T
    np.testing.assert_allclose(c.T_cam2_imu, c.T_cam2_velo @ imu, rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.T_imu_velo @ c.T_velo_imu, np.eye(4), atol=1e-12)
    # stereo baseline: the camera 2 and 3 centres differ by (P03[0,3] - P02[0,3]) / fx along x
    assert c.b_rgb == pytest.approx((4.485728e01 - P_RECT_03_03) / 7.215377e02, abs=1e-6)
    assert c.b_gray == pytest.approx(-P_RECT_01_03 / 7.215377e02, abs=1e-6)


def test_velo_to_image_projects_like_reference(date_dir: Path) -> None:
    c = load_raw_calib(date_dir)
    rect = np.eye(4)
    rect[:3, :3] = R_RECT_00
    unrect = np.eye(4)
    unrect[:3, :3], unrect[:3, 3] = VELO_R, VELO_T
    proj = c.velo_to_image(2)
    np.testing.assert_allclose(proj, P_RECT_02 @ rect @ unrect, rtol=0, atol=1e-12)
    # a point 10 m ahead of the velodyne lands near the principal point's column, below the horizon
    u, v, w = proj @ np.array([10.0, 0.0, 0.0, 1.0])
    assert w == pytest.approx(10.0, abs=0.3)
    assert 600 < u / w < 625 and 173 < v / w < 240
    assert c.velo_to_image(0).shape == (3, 4)
    with pytest.raises(ValueError):
        c.velo_to_image(4)


def test_wrong_count_raises(tmp_path: Path, date_dir: Path) -> None:
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(date_dir / name, tmp_path / name)
    path = tmp_path / "calib_imu_to_velo.txt"
    path.write_text(path.read_text().replace("T: -8.086759e-01 ", "T: "))
    with pytest.raises(KittiFormatError) as err:
        load_raw_calib(tmp_path)
    assert str(err.value).startswith(str(path)) and "'T' has 2 numbers, expected 3" in str(err.value)


def test_road_calib_all_keys(road_sample_root: Path) -> None:
    c = read_road_calib(road_sample_root / "training" / "calib" / "um_000000.txt")
    assert c.P0.shape == c.P1.shape == c.P2.shape == c.P3.shape == (3, 4)
    assert c.R0_rect.shape == (3, 3) and c.R0_rect_4x4.shape == (4, 4)
    assert c.Tr_velo_to_cam.shape == c.Tr_imu_to_velo.shape == c.Tr_cam_to_road.shape == (3, 4)
    # Tr_cam_to_road read off the file
    assert c.Tr_cam_to_road[0, 0] == 9.999570839814e-01
    assert c.Tr_cam_to_road[1, 3] == -1.597134401910e00
    assert c.Tr_cam_to_road[2, 3] == 2.788606298060e-01
    np.testing.assert_array_equal(c.Tr_cam_to_road_4x4[:3], c.Tr_cam_to_road)
    np.testing.assert_array_equal(c.Tr_cam_to_road_4x4[3], [0, 0, 0, 1])
    assert c.P2[0, 3] == 4.485728e01 and c.P3[0, 3] == -3.395242e02
    assert c.Tr_imu_to_velo[0, 3] == -8.086759e-01


def test_road_and_raw_calibration_agree(road_sample_root: Path, date_dir: Path) -> None:
    road = read_road_calib(road_sample_root / "training" / "calib" / "um_000000.txt")
    raw = load_raw_calib(date_dir)  # um_000000 was recorded on 2011_09_26
    np.testing.assert_array_equal(road.P2, raw.P_rect_20)
    np.testing.assert_array_equal(road.R0_rect_4x4, raw.R_rect_00)
    np.testing.assert_array_equal(road.Tr_velo_to_cam_4x4, raw.T_cam0_velo_unrect)
    np.testing.assert_array_equal(road.Tr_imu_to_velo_4x4, raw.T_velo_imu)
    np.testing.assert_allclose(road.velo_to_image(2), raw.velo_to_image(2), rtol=0, atol=1e-12)


@pytest.mark.parametrize("key", ROAD_CALIB_KEYS)
def test_road_calib_missing_key(tmp_path: Path, road_sample_root: Path, key: str) -> None:
    src = road_sample_root / "training" / "calib" / "um_000000.txt"
    path = tmp_path / "um_000000.txt"
    path.write_text(
        "".join(line for line in src.read_text().splitlines(keepends=True) if not line.startswith(key + ":"))
    )
    with pytest.raises(KittiFormatError) as err:
        read_road_calib(path)
    assert str(err.value).startswith(str(path)) and f"'{key}'" in str(err.value)


def test_write_round_trips(tmp_path: Path, road_sample_root: Path, date_dir: Path) -> None:
    src = read_road_calib(road_sample_root / "training" / "calib" / "um_000000.txt")
    write_road_calib(tmp_path / "road.txt", src)
    back = read_road_calib(tmp_path / "road.txt")
    for key in ROAD_CALIB_KEYS:
        assert getattr(back, key).tobytes() == getattr(src, key).tobytes()
    rng = np.random.default_rng(5)
    values = {"calib_time": "09-Jan-2012 13:57:47", "A": rng.normal(size=12) * 1e-9, "B": rng.normal(size=3) * 1e5}
    write_calib_file(tmp_path / "c.txt", values)
    read = read_calib_file(tmp_path / "c.txt", required=("A", "B"))
    assert set(read) == {"A", "B"}
    assert read["A"].tobytes() == values["A"].tobytes() and read["B"].tobytes() == values["B"].tobytes()
    assert (tmp_path / "c.txt").read_text().startswith("calib_time: 09-Jan-2012 13:57:47\n")
    # a whole date folder written back reads to the same matrices
    raw = load_raw_calib(date_dir)
    out = tmp_path / "date"
    out.mkdir()
    write_calib_file(out / "calib_cam_to_cam.txt", raw.cam_to_cam)
    write_calib_file(out / "calib_velo_to_cam.txt", raw.velo_to_cam)
    write_calib_file(out / "calib_imu_to_velo.txt", raw.imu_to_velo)
    again = load_raw_calib(out)
    assert again.T_cam2_velo.tobytes() == raw.T_cam2_velo.tobytes()
    assert again.velo_to_image(2).tobytes() == raw.velo_to_image(2).tobytes()


def test_duplicate_and_non_finite_keys(tmp_path: Path) -> None:
    path = tmp_path / "c.txt"
    path.write_text("R: 1 2 3\nR: 1 2 3\n")
    with pytest.raises(KittiFormatError, match="twice"):
        read_calib_file(path)
    path.write_text("R: 1 nan 3\n")
    with pytest.raises(KittiFormatError, match="non-finite"):
        read_calib_file(path)
