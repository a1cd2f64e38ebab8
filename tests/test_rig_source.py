"""The rig folder source (sources.rig, docs/own_data_rig.md): the synthetic drive through the KITTI and the rig
source gives the same cache; every bad input is a clear error naming the file; the rig's IMU + GNSS poses beat
the GNSS fixes; undistortion, TUM poses and exact stamps against values computed here."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.rig_calib import CameraRig, write_rig_yaml
from adi_prep.readers.rig_files import parse_stamp_ns, read_scan_file, write_scan_file
from adi_prep.sources.registry import open_source
from adi_prep.sources.rig import RigFiles
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main

FRAMES = 4
#: datasets that carry where the frames came from, not their numbers (the input's path)
PATH_DATASETS = {"sources"}


def _run(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(main, list(args))
    return res.exit_code, res.output + (str(res.exception) if res.exit_code not in (0, 1) else "")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A small synthetic drive, its rig folder and the two caches (kitti with groundtruth, rig with given)."""
    root = tmp_path_factory.mktemp("rigworld")
    code, out = _run("synth", "--out", str(root / "data"), "--frames", str(FRAMES), "--size", "small",
                     "--rig", str(root / "rig"))  # fmt: skip
    assert code == 0, out
    drive = root / "data" / "2011_09_26" / "2011_09_26_drive_9001_sync"
    code, out = _run("kitti", "--drive", str(drive), "--out", str(root / "kitti.h5"), "--pose-source", "groundtruth")
    assert code == 0, out
    code, out = _run("rig", "--root", str(root / "rig"), "--out", str(root / "rig.h5"))
    assert code == 0, out
    return {"root": root, "drive": drive, "rig": root / "rig", "kitti_h5": root / "kitti.h5", "rig_h5": root / "rig.h5"}


def _datasets(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path) as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def test_rig_cache_is_the_kitti_cache(world):
    """Every dataset bit-identical (the rig folder carries KITTI's numbers: the same scans, images, masks, stamps,
    rectification and full-precision poses); only the frames' source paths differ."""
    a, b = _datasets(world["kitti_h5"]), _datasets(world["rig_h5"])
    assert set(a) == set(b) and len(a) > 5
    differ = {k for k in a if k not in PATH_DATASETS and not _same(a[k], b[k])}
    assert differ == set()
    assert {s.decode() if isinstance(s, bytes) else str(s) for s in b["sources"]} == {str(world["rig"].resolve())}


def _same(x: np.ndarray, y: np.ndarray) -> bool:
    """Equal bits (NaN where the other has NaN: the calibration's 'no road plane')."""
    return x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")


def test_pcd_and_ply_scans_carry_the_bin_numbers(world, tmp_path):
    """A scan written as .pcd and .ply reads back to the .bin's float32 numbers exactly."""
    scan = sorted((world["rig"] / "scans").iterdir())[1]
    pts = read_scan_file(scan)
    for suffix in (".pcd", ".ply"):
        write_scan_file(tmp_path / f"s{suffix}", pts)
        assert np.array_equal(read_scan_file(tmp_path / f"s{suffix}"), pts)


def test_point_times_come_from_a_time_field(world, tmp_path):
    """A .pcd with a float 'time' field gives those times; a .bin scan has none."""
    from pypcd4 import PointCloud

    bin_scan = str(sorted((world["rig"] / "scans").iterdir())[0])
    reader = open_source(world["rig"], "rig").reader()
    assert reader.read_point_times(bin_scan) is None
    pts = np.random.default_rng(0).random((50, 4)).astype(np.float32)
    times = np.linspace(-0.05, 0.05, 50, dtype=np.float32)
    cols = np.column_stack([pts, times])
    PointCloud.from_points(cols, ("x", "y", "z", "intensity", "time"), (np.float32,) * 5).save(tmp_path / "1.pcd")
    assert np.array_equal(reader.read_point_times(str(tmp_path / "1.pcd")), times.astype(np.float64))
    assert np.array_equal(reader.read_scan(str(tmp_path / "1.pcd")), pts)


def test_inspect_describes_the_rig_folder(world):
    code, out = _run("inspect", str(world["rig"]))
    assert code == 0, out
    assert f"scans: {FRAMES} over" in out
    assert "largest |dt| 0.000 ms" in out  # the synthetic camera is triggered at the scan times
    assert "pose sources: given, filter, smoother" in out
    assert f"labels: {FRAMES} of {FRAMES}" in out


# ---- bad inputs: an error naming the file, never a traceback -------------------------------------------------


def _image(rig: Path, k: int) -> Path:
    return sorted((rig / "images").iterdir())[k]


def _scan(rig: Path, k: int) -> Path:
    return sorted((rig / "scans").iterdir())[k]


def _no_rig_yaml(rig: Path) -> tuple[Path, str]:
    (rig / "rig.yaml").unlink()
    return rig / "rig.yaml", "no rig.yaml"


def _scan_without_z(rig: Path) -> tuple[Path, str]:
    from pypcd4 import PointCloud

    scan = _scan(rig, 2)
    pts = read_scan_file(scan)
    scan.unlink()
    bad = scan.with_suffix(".pcd")
    PointCloud.from_points(pts[:, [0, 1, 3]], ("x", "y", "intensity"), (np.float32,) * 3).save(bad)
    return bad, "no z field"


def _image_of_another_size(rig: Path) -> tuple[Path, str]:
    img = _image(rig, 2)
    cv2.imwrite(str(img), np.zeros((20, 30, 3), np.uint8))
    return img, "the image is 30x20"


def _duplicate_stamp(rig: Path) -> tuple[Path, str]:
    scan = _scan(rig, 1)
    dup = scan.with_name("0" + scan.name)
    shutil.copyfile(scan, dup)
    return scan, f"duplicate scan stamp {int(scan.stem)}: {dup.name} has it too"


def _unsorted_imu(rig: Path) -> tuple[Path, str]:
    path = rig / "imu.csv"
    lines = path.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    path.write_text("\n".join(lines) + "\n")
    return path, "unsorted t_ns"


def _frame_without_image(rig: Path) -> tuple[Path, str]:
    _image(rig, 2).unlink()
    return _scan(rig, 2), "no image within 20 ms"


def _bad_poses_line(rig: Path) -> tuple[Path, str]:
    path = rig / "poses.txt"
    lines = path.read_text().splitlines()
    lines[2] = lines[2].rsplit(" ", 1)[0]
    path.write_text("\n".join(lines) + "\n")
    return path, "line 3: expected 12 numbers"


BREAKS = {
    "no rig.yaml": (_no_rig_yaml, "given"),
    "scan without z": (_scan_without_z, "given"),
    "image of another size": (_image_of_another_size, "given"),
    "duplicate stamps": (_duplicate_stamp, "given"),
    "unsorted stamps": (_unsorted_imu, "smoother"),
    "frame without an image": (_frame_without_image, "given"),
    "bad poses.txt line": (_bad_poses_line, "given"),
}


@pytest.mark.parametrize("case", list(BREAKS))
def test_bad_rig_folder_is_a_clear_error(world, tmp_path, case):
    rig = tmp_path / "rig"
    shutil.copytree(world["rig"], rig)
    breaker, pose_source = BREAKS[case]
    path, problem = breaker(rig)
    code, out = _run("rig", "--root", str(rig), "--out", str(tmp_path / "c.h5"), "--pose-source", pose_source)
    assert code == 1, out
    assert "Traceback" not in out
    assert f"Error: {path}: " in out and problem in out, out


# ---- navigation ------------------------------------------------------------------------------------------------


def _navigation_rig(root: Path, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """A rig folder of the synthetic drive's navigation only (empty scan and image files at the scan stamps, the
    rig writer's imu.csv and gnss.csv); returns the scan stamps and the true T_world<-imu at them."""
    from adi_prep.synth.drive import DriveConfig, drive_motion
    from adi_prep.synth.rig_writer import GNSS_LEVER_ARM_M, RigWriteConfig, _gnss_csv, _imu_csv

    motion = drive_motion(DriveConfig(frames=frames, seed=3))
    for sub in ("scans", "images"):
        (root / sub).mkdir(parents=True)
    for t in motion.scan_times_ns:
        (root / "scans" / f"{t}.bin").touch()
        (root / "images" / f"{t}.png").touch()
    write_rig_yaml(CameraRig(8, 6, np.diag([5.0, 5.0, 1.0]), T_cam_lidar=np.eye(4), T_lidar_imu=np.eye(4)),
                   root / "rig.yaml", gnss_lever_arm=GNSS_LEVER_ARM_M)  # fmt: skip
    imu, first = _imu_csv(motion)
    (root / "imu.csv").write_text(imu)
    (root / "gnss.csv").write_text(_gnss_csv(motion, first, RigWriteConfig(seed=3)))
    return motion.scan_times_ns, motion.T_world_imu_scan


def _relative_rms(T: np.ndarray, T_true: np.ndarray, lag: int) -> float:
    """RMS over axes of the translation error of the relative poses T_k^-1 T_(k+lag) (body frame)."""
    inv = np.linalg.inv
    e = [(inv(T[k]) @ T[k + lag])[:3, 3] - (inv(T_true[k]) @ T_true[k + lag])[:3, 3] for k in range(len(T) - lag)]
    return float(np.sqrt(np.mean(np.square(e))))


def test_rig_imu_gnss_smoother_beats_the_fixes(tmp_path):
    """From imu.csv (100 Hz) and gnss.csv (5 Hz, 0.3 / 0.3 / 0.6 m), the smoother's relative poses over 1 s at the
    scans are better than the forward filter's and the fixes' own displacements over 1 s (against the truth;
    measured 0.09, 0.39 and 0.58 m: docs/own_data_rig.md)."""
    import pymap3d
    from adi_prep.sources.poses import scan_poses

    t_scan, T_true = _navigation_rig(tmp_path, 150)
    src = open_source(tmp_path, "rig")
    nav = src.navigation()
    T, _ = scan_poses(nav, t_scan, "smoother", [], str(tmp_path))
    rec = nav.imu_gnss
    assert rec is not None
    lat0, lon0, h0 = rec.lat_deg[0], rec.lon_deg[0], rec.alt_m[0]
    fix = np.stack(pymap3d.geodetic2enu(rec.lat_deg, rec.lon_deg, rec.alt_m, lat0, lon0, h0), -1)
    from adi_prep.synth.drive import DriveConfig, drive_motion
    from adi_prep.synth.rig_writer import antenna_fixes

    m = drive_motion(DriveConfig(frames=150, seed=3))
    idx = np.searchsorted(m.times_100hz_ns, rec.t_fix_ns)
    lla = m.true_lla_100hz[idx]
    pos = np.stack([np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]], -1)
    x, y, z = rec.lever_arm_m
    ant = antenna_fixes(pos, m.true_C_b_n_100hz[idx], np.array([x, -y, -z]), (0.0, 0.0, 0.0), np.random.default_rng())
    truth = np.stack(pymap3d.geodetic2enu(np.degrees(ant[:, 0]), np.degrees(ant[:, 1]), ant[:, 2], lat0, lon0, h0), -1)
    e = fix - truth
    fixes_rms = float(np.sqrt(np.mean((e[5:] - e[:-5]) ** 2)))  # 5 fixes = 1 s
    # after the alignment (heading from ~20 m of GNSS track, at 3.4 s here; earlier scans are extrapolated)
    smoother_rms = _relative_rms(T[40:], T_true[40:], 10)
    assert fixes_rms > 0.3  # sqrt(2) x the fixes' 0.3-0.6 m errors
    filter_rms = _relative_rms(scan_poses(nav, t_scan, "filter", [], str(tmp_path))[0][40:], T_true[40:], 10)
    assert smoother_rms < fixes_rms / 3 and smoother_rms < filter_rms / 3, (smoother_rms, filter_rms, fixes_rms)


def test_tum_poses_are_interpolated_to_the_scans(tmp_path):
    """TUM poses (t x y z qx qy qz qw) half a frame off the scans: a constant-rate turn and a straight-line motion,
    for which linear translation and geodesic rotation are exact."""
    t_scan = 1_000_000_000_000 + np.arange(5) * 100_000_000
    for sub in ("scans", "images"):
        (tmp_path / sub).mkdir()
    for t in t_scan:
        (tmp_path / "scans" / f"{t}.bin").touch()
        (tmp_path / "images" / f"{t}.png").touch()
    write_rig_yaml(CameraRig(8, 6, np.diag([5.0, 5.0, 1.0]), T_cam_lidar=np.eye(4), T_lidar_imu=np.eye(4)),
                   tmp_path / "rig.yaml")  # fmt: skip
    rate, v = 0.2, np.array([3.0, -1.0, 0.5])  # rad/s about z, m/s
    t_pose = t_scan[0] - 50_000_000 + np.arange(7) * 100_000_000
    lines = []
    for t in t_pose:
        s = (t - t_scan[0]) / 1e9
        a = rate * s
        numbers = " ".join(repr(float(q)) for q in (*(v * s), 0.0, 0.0, np.sin(a / 2), np.cos(a / 2)))
        lines.append(f"{t // 10**9}.{t % 10**9:09d} {numbers}")
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    from adi_prep.sources.poses import scan_poses

    T, _ = scan_poses(open_source(tmp_path, "rig").navigation(), t_scan, "given", [], str(tmp_path))
    for k, t in enumerate(t_scan):
        s = (t - t_scan[0]) / 1e9
        c, sn = np.cos(rate * s), np.sin(rate * s)
        np.testing.assert_allclose(T[k][:3, :3], [[c, -sn, 0], [sn, c, 0], [0, 0, 1]], atol=1e-12)
        np.testing.assert_allclose(T[k][:3, 3], v * s, atol=1e-12)


def test_stamps_are_parsed_exactly():
    assert parse_stamp_ns("1317042145.508981403", "f") == 1317042145508981403
    assert parse_stamp_ns("1317042145.5", "f") == 1317042145500000000
    assert parse_stamp_ns("1317042145508981403", "f") == 1317042145508981403
    with pytest.raises(InputFormatError, match="f: stamp '1.2e9'"):
        parse_stamp_ns("1.2e9", "f")


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_images_are_undistorted_into_the_pinhole_camera(model):
    """A dot drawn where the distorted camera sees a point lands where the pinhole K sees it after reading."""
    H, W = 120, 160
    K = np.array([[100.0, 0, 80.0], [0, 100.0, 60.0], [0, 0, 1]])
    D = np.array([-0.3, 0.08, 0.001, -0.002, 0.0]) if model == "plumb_bob" else np.array([0.1, -0.05, 0.01, 0.0])
    X = np.array([[[0.65, -0.45, 1.0]]])
    if model == "plumb_bob":
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, D)
    else:
        uv, _ = cv2.fisheye.projectPoints(X, np.zeros(3), np.zeros(3), K, D)
    u, v = uv.reshape(2)
    raw = np.zeros((H, W, 3), np.uint8)
    cv2.circle(raw, (int(round(u)), int(round(v))), 2, (255, 255, 255), -1)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "1.png"
        cv2.imwrite(str(path), raw)
        img = RigFiles(H, W, tuple(K.reshape(-1)), model, tuple(D)).read_image(str(path))
    ys, xs = np.nonzero(img[..., 0] > 128)
    pin = K @ X.reshape(3)
    assert abs(xs.mean() - pin[0] / pin[2]) < 1.5 and abs(ys.mean() - pin[1] / pin[2]) < 1.5
    assert abs(u - pin[0]) > 5 or abs(v - pin[1]) > 5  # the distortion moved the dot: the test can fail
