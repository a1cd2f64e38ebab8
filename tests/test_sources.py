"""The source layer (adi_prep.sources): a new kind of input is one module registered by name, run through
`adi-prep cache` without touching cache/, navigation/, geometry/ or adi/; the registry's errors; the poses
of each kind of navigation record."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
from adi_prep._testing.fakedrive import FakeDriveConfig, write_fake_drive
from adi_prep.adi.targets import label_from_road_mask
from adi_prep.cache_format import FRAME_ARRAYS
from adi_prep.readers import read_velodyne_bin
from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.images import png_size, read_image
from adi_prep.sources.kitti_raw import KittiRawSource
from adi_prep.sources.poses import given_scan_poses, scan_poses
from adi_prep.sources.record import CameraRecord, FrameRef, GivenPoses, NavigationRecords
from adi_prep.sources.registry import REGISTRY, SourceKind, SourceRegistry
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main

N = 4


# ---- a source defined here: a folder of .npy scans, PNG images, a camera.json and poses.npy -------------------
@dataclass(frozen=True)
class NpyReader:
    """Keys are file paths; scans are (N, 4) float32 .npy files."""

    def read_scan(self, key: str) -> np.ndarray:
        return np.load(key)

    def read_point_times(self, key: str) -> np.ndarray | None:
        return None

    def read_image(self, key: str) -> np.ndarray:
        return read_image(key)

    def image_size(self, key: str) -> tuple[int, int]:
        return png_size(key)

    def read_label(self, key: str, H: int, W: int) -> np.ndarray:
        return label_from_road_mask(read_image(key))


class NpyFolder:
    """The test's own kind of input."""

    kind = "npy-test"

    def __init__(self, path: Path) -> None:
        self.location = str(path)
        self.meta = json.loads((path / "camera.json").read_text())

    def frames(self) -> list[FrameRef]:
        root = Path(self.location)
        return [
            FrameRef(f"{i:04d}", t, str(root / f"{i:04d}.npy"), str(root / f"{i:04d}.png"), str(root / f"m{i:04d}.png"))
            for i, t in enumerate(self.meta["t_ns"])
        ]

    def camera(self) -> CameraRecord:
        m = {k: np.array(v) for k, v in self.meta.items() if k != "t_ns"}
        return CameraRecord(m["P_rect"], m["R_rect"], m["T_cam_lidar"], m["T_lidar_imu"])

    def navigation(self) -> NavigationRecords:
        poses = np.load(Path(self.location) / "poses.npy")
        return NavigationRecords(given={"given": GivenPoses(np.array(self.meta["t_ns"]), poses)})

    def reader(self) -> NpyReader:
        return NpyReader()

    def problems(self) -> list[str]:
        return []

    def cache_params(self) -> dict:
        return {"npy_folder": self.location}

    def cache_attrs(self) -> dict:
        return {"npy_folder": self.location}

    def describe(self) -> tuple[str, list[str]]:
        return f"npy folder {self.location}: {len(self.meta['t_ns'])} frames", []


NPY_KIND = SourceKind(
    name="npy-test",
    summary="the tests' folder of .npy scans",
    detect=lambda p: (p / "camera.json").is_file(),
    open=lambda p, opts: NpyFolder(p),
)


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """A small KITTI-format drive with exact poses."""
    return write_fake_drive(
        tmp_path_factory.mktemp("raw"), FakeDriveConfig(n_frames=N, n_azimuth=500, image_scale=0.25)
    )


def _as_npy_folder(drive: Path, out: Path) -> Path:
    """The drive's scans, images, camera and true poses rewritten in the test's own layout."""
    src = KittiRawSource(drive)
    out.mkdir()
    cam = src.camera()
    frames = src.frames()
    for i, f in enumerate(frames):
        np.save(out / f"{i:04d}.npy", read_velodyne_bin(f.scan))
        shutil.copy(f.image, out / f"{i:04d}.png")
        shutil.copy(f.label, out / f"m{i:04d}.png")
    meta = {
        "t_ns": [f.t_ns for f in frames],
        "P_rect": cam.P_rect.tolist(),
        "R_rect": cam.R_rect.tolist(),
        "T_cam_lidar": cam.T_cam_lidar.tolist(),
        "T_lidar_imu": cam.T_lidar_imu.tolist(),
    }
    (out / "camera.json").write_text(json.dumps(meta))  # json keeps float64 exactly (repr round trip)
    np.save(out / "poses.npy", src.drive.groundtruth.poses_imu)
    return out


@pytest.fixture()
def npy_kind():
    REGISTRY.register(NPY_KIND)
    yield NPY_KIND
    REGISTRY.unregister(NPY_KIND.name)


def test_a_source_defined_outside_the_library_runs_through_adi_prep(drive, tmp_path, npy_kind):
    """The test's kind, registered here, gives the same frames as the KITTI source of the same data (the
    datasets bit for bit; only the params and attributes that say where the input came from differ)."""
    folder = _as_npy_folder(drive, tmp_path / "npy")
    r = CliRunner()
    kitti = r.invoke(
        main, ["kitti", "--drive", str(drive), "--out", str(tmp_path / "k.h5"), "--pose-source", "groundtruth"]
    )
    assert kitti.exit_code == 0, kitti.output
    own = r.invoke(
        main,
        ["cache", "--input", str(folder), "--out", str(tmp_path / "n.h5"), "--pose-source", "given", "--workers", "2"],
    )
    assert own.exit_code == 0, own.output
    assert f"{N} frames written" in own.output
    with h5py.File(tmp_path / "k.h5") as a, h5py.File(tmp_path / "n.h5") as b:
        for arr in FRAME_ARRAYS:
            assert np.array_equal(a[arr.name][()], b[arr.name][()]), arr.name
        for name in ("poses", "timestamps_ns", "calib/P2", "calib/R0_rect", "calib/Tr_velo_to_cam"):
            assert np.array_equal(a[name][()], b[name][()]), name
        params = json.loads(b.attrs["params"])
        assert params["pose_source"] == "given" and params["npy_folder"] == str(folder)
    # detection: the folder is recognised without --kind, and inspect describes it through the kind
    shown = r.invoke(main, ["inspect", str(folder)])
    assert shown.exit_code == 0 and f"npy folder {folder}: {N} frames" in shown.output, shown.output


def test_a_plugin_module_registers_its_kind(drive, tmp_path, monkeypatch):
    """`--plugin MODULE` imports a user's module that registers a kind; `adi-prep sources` then lists it."""
    (tmp_path / "my_source_plugin.py").write_text(
        "from adi_prep.sources.registry import SourceKind, register_source\n"
        "register_source(SourceKind('my-kind', 'a user kind', lambda p: False, lambda p, o: None), replace=True)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        res = CliRunner().invoke(main, ["sources", "--plugin", "my_source_plugin"])
        assert res.exit_code == 0, res.output
        assert "my-kind: a user kind" in res.output and "kitti:" in res.output
        bad = CliRunner().invoke(main, ["sources", "--plugin", "no_such_plugin_module"])
        assert bad.exit_code != 0 and "--plugin no_such_plugin_module: cannot import it" in bad.output
    finally:
        REGISTRY.unregister("my-kind")
        sys.modules.pop("my_source_plugin", None)


def test_registry_errors_name_the_problem(tmp_path, drive):
    reg = SourceRegistry()
    reg.register(SourceKind("a", "a", lambda p: True, lambda p, o: None))
    reg.register(SourceKind("b", "b", lambda p: p.suffix == ".b", lambda p, o: None, options=("x",)))
    with pytest.raises(ValueError, match="already"):
        reg.register(SourceKind("a", "again", lambda p: True, lambda p, o: None))
    with pytest.raises(InputFormatError, match="ambiguous input: .*a.*b"):
        reg.detect(tmp_path / "f.b")
    with pytest.raises(ValueError, match="unknown source kind 'zz'; registered: a, b"):
        reg.get("zz")
    with pytest.raises(ValueError, match="takes no option y"):
        reg.open(tmp_path / "f.b", "b", {"y": 1})
    # the default registry: a folder of no kind is refused by the CLI with the kinds it knows
    res = CliRunner().invoke(main, ["cache", "--input", str(tmp_path), "--out", str(tmp_path / "x.h5")])
    assert res.exit_code != 0 and "not an input of any registered kind" in res.output
    assert "Traceback" not in res.output


def test_given_poses_are_taken_exactly_at_their_own_stamps_and_interpolated_between():
    """Given poses at the scan stamps are returned unchanged; between two stamps the translation is linear and
    the rotation the geodesic midpoint (a yaw of 10 and 20 degrees -> 15 degrees, by hand)."""
    t = np.array([0, 100_000_000, 200_000_000], dtype=np.int64)
    T = np.tile(np.eye(4), (3, 1, 1))
    for i, yaw in enumerate(np.radians([0.0, 10.0, 20.0])):
        c, s = np.cos(yaw), np.sin(yaw)
        T[i, :2, :2] = [[c, -s], [s, c]]
        T[i, :3, 3] = [i * 1.0, 0.0, 0.5 * i]
    same = given_scan_poses(GivenPoses(t, T), t)
    assert np.array_equal(same, T)
    mid = given_scan_poses(GivenPoses(t, T), np.array([150_000_000]))[0]
    np.testing.assert_allclose(mid[:3, 3], [1.5, 0.0, 0.75], atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arctan2(mid[1, 0], mid[0, 0])), 15.0, atol=1e-9)


def test_a_pose_source_the_input_lacks_is_an_error_naming_what_it_has():
    nav = NavigationRecords(given={"given": GivenPoses(np.array([0, 1]), np.tile(np.eye(4), (2, 1, 1)))})
    with pytest.raises(InputFormatError, match=r"/in: no 'smoother' poses: the input has given"):
        scan_poses(nav, np.array([0, 1]), "smoother", [], "/in")
    # given poses are interpolated to any scan times, but each needs its own stamp
    nav.given["given"] = GivenPoses(np.array([0, 1, 2]), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(InputFormatError, match="2 poses from source 'given' for 3 scans"):
        scan_poses(nav, np.array([0, 1, 2]), "given", [], "/in")


def imu_gnss_record(d, t0: int):
    """The ImuGnss record of a _testing.raw_gnss drive: REP 103 axes (FRD -> FLU), ENU covariances, stamps from t0."""
    from adi_prep.sources.record import ImuGnss

    flu = np.array([1.0, -1.0, -1.0])
    enu = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]])
    return ImuGnss(
        t0 + np.round(d.imu.t * 1e9).astype(np.int64),
        d.imu.w_b * flu,
        d.imu.f_b * flu,
        t0 + np.round(d.fixes.t * 1e9).astype(np.int64),
        np.degrees(d.fixes.pos[:, 0]),
        np.degrees(d.fixes.pos[:, 1]),
        d.fixes.pos[:, 2],
        enu @ d.fixes.cov_neu @ enu.T,
        np.zeros(len(d.fixes.t), dtype=int),
        tuple(float(v) for v in d.lever_arm_b * flu),
    )


def test_a_raw_imu_and_gnss_give_smoother_poses_at_the_scan_times():
    """ImuGnss records (a 100 Hz IMU in REP 103 axes, 5 Hz fixes with covariances) -> smoother poses at 10 Hz
    scan times whose 1 s relative translations match the truth to a few cm (the fixes' own errors are 0.3 m)."""
    import math

    from adi_prep._testing.raw_gnss import raw_gnss_drive
    from adi_prep.navigation.filter_records import position_scale_scalar

    d = raw_gnss_drive(30.0, seed=3)
    t0 = 1_700_000_000_000_000_000
    rec = imu_gnss_record(d, t0)
    t_scan = np.arange(8.0, 28.0, 0.1)
    T, _ = scan_poses(
        NavigationRecords(imu_gnss=rec), t0 + np.round(t_scan * 1e9).astype(np.int64), "smoother", [], "/bag"
    )
    assert T.shape == (len(t_scan), 4, 4)
    truth = np.stack([np.interp(t_scan, d.truth_t, d.truth_pos[:, k]) for k in range(3)], -1)
    s = position_scale_scalar(float(truth[0, 0]), float(truth[0, 2]))
    true_enu = np.stack(
        [(truth[:, 1] - truth[0, 1]) * s[1], (truth[:, 0] - truth[0, 0]) * s[0], truth[:, 2] - truth[0, 2]], -1
    )
    d_est, d_true = T[10:, :3, 3] - T[:-10, :3, 3], true_enu[10:] - true_enu[:-10]
    assert math.sqrt(np.mean((d_est - d_true) ** 2)) < 0.05
    with pytest.raises(ValueError, match="'oxts' needs an INS solution"):
        scan_poses(NavigationRecords(imu_gnss=rec), np.array([t0 + 8 * 10**9]), "oxts", [], "/bag")


def test_poses_of_any_registered_input_match_the_drive_command(drive, tmp_path, npy_kind):
    """`poses --input` on a KITTI drive gives `poses --drive`'s file; on the test's own kind, its given poses."""

    r = CliRunner()
    a = r.invoke(main, ["poses", "--drive", str(drive), "--out", str(tmp_path / "a.txt"), "--source", "oxts"])
    b = r.invoke(main, ["poses", "--input", str(drive), "--out", str(tmp_path / "b.txt"), "--source", "oxts"])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert (tmp_path / "a.txt").read_bytes() == (tmp_path / "b.txt").read_bytes()
    stamps = np.loadtxt(tmp_path / "b_times.txt", dtype=np.int64)
    assert np.array_equal(stamps, [f.t_ns for f in KittiRawSource(drive).frames()])
    folder = _as_npy_folder(drive, tmp_path / "npy")
    c = r.invoke(main, ["poses", "--input", str(folder), "--out", str(tmp_path / "c.txt"), "--source", "smoother"])
    assert c.exit_code != 0 and "no 'smoother' poses: the input has given" in c.output
    assert "Traceback" not in c.output


def test_poses_frames_keeps_a_range_of_the_poses(drive, tmp_path):
    """`poses --frames 1:3` writes lines 1 and 2 of the whole file (the estimator runs over the whole input)."""
    r = CliRunner()
    whole, part = tmp_path / "w.txt", tmp_path / "p.txt"
    for out, extra in ((whole, []), (part, ["--frames", "1:3"])):
        res = r.invoke(main, ["poses", "--input", str(drive), "--out", str(out), "--source", "oxts", *extra])
        assert res.exit_code == 0, res.output
    assert part.read_text().splitlines() == whole.read_text().splitlines()[1:3]
    bad = r.invoke(main, ["poses", "--input", str(drive), "--out", str(part), "--frames", "9:"])
    assert bad.exit_code != 0 and "selects none of the 4 poses" in bad.output


def test_a_rotated_imu_gives_the_same_poses_once_its_mounting_is_known():
    """The same drive's IMU mounted upside down and turned 90 degrees (samples in its own axes, the lever arm too):
    with R_vehicle_imu the poses are the vehicle-axes run's times T_vehicle<-imu (to rounding); the mounting
    rotation is exact, so nothing else may change."""
    import dataclasses

    from adi_prep._testing.raw_gnss import raw_gnss_drive

    d = raw_gnss_drive(20.0, seed=4)
    flu = np.array([1.0, -1.0, -1.0])
    t0 = 1_700_000_000_000_000_000
    lever = d.lever_arm_b * flu
    base = imu_gnss_record(d, t0)
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # vehicle <- IMU: upside down, turned 90 deg
    mounted = dataclasses.replace(
        base, gyro=base.gyro @ R, accel=base.accel @ R, lever_arm_m=tuple(R.T @ lever), R_vehicle_imu=R
    )
    t_ns = t0 + np.round(np.arange(6.0, 18.0, 0.1) * 1e9).astype(np.int64)
    T_v, _ = scan_poses(NavigationRecords(imu_gnss=base), t_ns, "smoother", [], "/bag")
    T_i, _ = scan_poses(NavigationRecords(imu_gnss=mounted), t_ns, "smoother", [], "/bag")
    T_vehicle_imu = np.eye(4)
    T_vehicle_imu[:3, :3] = R
    np.testing.assert_allclose(T_i, T_v @ T_vehicle_imu, atol=1e-6)


def test_pose_source_none_builds_each_frame_from_its_own_scan(drive, tmp_path, npy_kind, monkeypatch):
    """An input without navigation records (the test's kind, its poses.npy removed) caches with --pose-source
    none and the standard ADI: the ADI is the one of the same frames with poses (the standard ADI reads scan t
    only), the depth target holds scan t alone (no more valid pixels than with t-1, t-2 aggregated), poses are
    the identity; the temporal ADI is refused."""
    folder = _as_npy_folder(drive, tmp_path / "npy")
    r = CliRunner()
    with_poses = tmp_path / "g.h5"
    res = r.invoke(
        main, ["cache", "--input", str(folder), "--out", str(with_poses), "--pose-source", "given", "--adi", "standard"]
    )
    assert res.exit_code == 0, res.output
    (folder / "poses.npy").unlink()
    monkeypatch.setattr(NpyFolder, "navigation", lambda self: NavigationRecords())  # no navigation now
    alone = tmp_path / "n.h5"
    res = r.invoke(
        main, ["cache", "--input", str(folder), "--out", str(alone), "--pose-source", "none", "--adi", "standard"]
    )
    assert res.exit_code == 0, res.output
    bad = r.invoke(main, ["cache", "--input", str(folder), "--out", str(tmp_path / "t.h5"), "--pose-source", "none"])
    assert bad.exit_code != 0 and "the temporal ADI needs poses" in bad.output
    with h5py.File(with_poses) as a, h5py.File(alone) as b:
        assert np.array_equal(a["adi"][()], b["adi"][()])
        va, vb = a["depth"][()] > 0, b["depth"][()] > 0
        assert vb.sum() < va.sum() and not (vb & ~va).any()
        assert np.array_equal(b["poses"][()], np.tile(np.eye(4), (N, 1, 1)))


def test_the_alignment_check_runs_on_any_source_with_the_drive_checks_residuals(drive, tmp_path, npy_kind):
    """On a KITTI drive, the check through the source gives the drive check's residuals exactly (the OXTS
    reference and the true poses, the same scans); on the test's own kind (given poses, no INS), the given poses
    are the default reference and `align-check --input` writes its report."""
    from adi_prep.geometry.alignment import AlignmentConfig
    from adi_prep.geometry.drive_alignment import DriveCheck, check_drive
    from adi_prep.readers.raw import RawDrive
    from adi_prep.sources.alignment import check_source

    gt = RawDrive(drive).groundtruth.poses_imu
    cfg = AlignmentConfig(lags=(1,))
    old, _ = check_drive(RawDrive(drive), DriveCheck(sources=(), given=(("groundtruth", gt),), config=cfg))
    new, _ = check_source(KittiRawSource(drive), ["groundtruth"], "oxts", config=cfg)
    for name in ("oxts", "groundtruth"):
        np.testing.assert_array_equal(new.lags[1].residuals[name], old.lags[1].residuals[name])
    folder = _as_npy_folder(drive, tmp_path / "npy")
    res = CliRunner().invoke(
        main, ["align-check", "--input", str(folder), "--out", str(tmp_path / "al"), "--source", "given"]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "al" / "alignment.md").is_file()
    assert json.loads((tmp_path / "al" / "alignment.json").read_text())["reference"] == "given"
    bad = CliRunner().invoke(
        main, ["align-check", "--input", str(folder), "--out", str(tmp_path / "b"), "--source", "smoother"]
    )
    assert bad.exit_code != 0 and "no 'smoother' poses" in bad.output and "Traceback" not in bad.output


def test_a_track_too_short_to_align_is_an_error_naming_the_input():
    """A raw IMU and GNSS standing still: the filter cannot align its heading, and the error names the input's
    records (no traceback from the navigation stage)."""
    from adi_prep.sources.record import ImuGnss

    t, tf = np.arange(0.0, 10.0, 0.01), np.arange(0.0, 10.0, 0.2)
    rec = ImuGnss(
        (t * 1e9).astype(np.int64),
        np.zeros((len(t), 3)),
        np.tile([0.0, 0.0, 9.81], (len(t), 1)),
        (tf * 1e9).astype(np.int64),
        np.full(len(tf), 48.0),
        np.full(len(tf), 8.0),
        np.full(len(tf), 100.0),
        np.tile(np.eye(3) * 0.1, (len(tf), 1, 1)),
        np.zeros(len(tf), dtype=int),
        name="/data/rig: imu.csv + gnss.csv",
    )
    with pytest.raises(InputFormatError, match=r"^/data/rig: imu.csv \+ gnss.csv: GNSS: the track never moves 20"):
        scan_poses(NavigationRecords(imu_gnss=rec), np.array([2_000_000_000]), "smoother", [], "/data/rig")
