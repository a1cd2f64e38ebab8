"""`adi-prep kitti` and `adi-prep export-png` through the click group, as a user runs them."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from adi_prep._testing.fakedrive import FakeDriveConfig, write_fake_drive
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return write_fake_drive(tmp_path_factory.mktemp("raw"), FakeDriveConfig(n_frames=3, n_azimuth=800, image_scale=0.5))


def run(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_kitti_writes_a_cache_and_reports(drive, tmp_path):
    out = tmp_path / "d.h5"
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth", "--window", "11x5")
    assert res.exit_code == 0, res.output
    assert "3 frames written" in res.output and "ms per frame" in res.output
    with h5py.File(out, "r") as f:
        assert f["adi"].shape == (3, 188, 621, 3) and f.attrs["complete"]
        assert '"adi_window_h": 11' in f.attrs["params"]
        assert '"scan_time_source": "velodyne"' in f.attrs["params"]
        from adi_prep.readers.timestamps import read_timestamps

        assert np.array_equal(f["timestamps_ns"][()], read_timestamps(drive / "velodyne_points" / "timestamps.txt"))
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth", "--window", "11x5")
    assert res.exit_code == 0 and "nothing to do" in res.output
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth")
    assert res.exit_code == 1 and "different parameters" in res.output and "--overwrite" in res.output
    assert "Traceback" not in res.output
    # inspect shows the cache
    res = run("inspect", out)
    assert res.exit_code == 0 and "adi_window_h: 11" in res.output


def test_kitti_oxts_pose_source_and_frames(drive, tmp_path):
    out = tmp_path / "o.h5"
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "oxts", "--frames", "1:3", "--adi", "standard")
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        assert [x.decode() for x in f["frame_ids"][()]] == ["0000000001", "0000000002"]
        adi = f["adi"][0]
        assert np.array_equal(adi[..., 0], adi[..., 2])  # standard: the same image in every channel


def test_kitti_bad_input_is_a_clear_error(drive, tmp_path):
    res = run("kitti", "--drive", tmp_path / "nope", "--out", tmp_path / "x.h5")
    assert res.exit_code != 0 and "nope" in res.output and "Traceback" not in res.output
    res = run("kitti", "--drive", drive, "--out", tmp_path / "x.h5", "--window", "4x5")
    assert res.exit_code != 0 and "odd" in res.output
    res = run("kitti", "--drive", drive, "--out", tmp_path / "x.h5", "--shard", "3/2")
    assert res.exit_code != 0 and "shard" in res.output
    # a frame range past the drive's end
    res = run("kitti", "--drive", drive, "--out", tmp_path / "x.h5", "--frames", "5:9", "--pose-source", "groundtruth")
    assert res.exit_code != 0 and "no frames selected" in res.output


def test_kitti_compression_choice(drive, tmp_path):
    sizes = {}
    for comp in ("none", "gzip"):
        out = tmp_path / f"{comp}.h5"
        res = run(
            "kitti",
            "--drive",
            drive,
            "--out",
            out,
            "--pose-source",
            "groundtruth",
            "--compression",
            comp,
            "--frames",
            "0:1",
        )
        assert res.exit_code == 0, res.output
        with h5py.File(out, "r") as f:
            assert f["adi"].compression == (None if comp == "none" else "gzip")
            assert f["rgb"].compression == (None if comp == "none" else "gzip")  # raw only under lzf
            assert f'"compression": "{comp}"' in f.attrs["params"]
        sizes[comp] = out.stat().st_size
    assert sizes["gzip"] < sizes["none"] / 3


def test_kitti_plard_mode(drive, tmp_path):
    out = tmp_path / "p.h5"
    res = run(
        "kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth", "--adi", "plard", "--frames", "0:1"
    )
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        adi = f["adi"][0].astype(np.float32)
        # 8-bit quantised values on [0, 1]
        np.testing.assert_allclose(adi * 255, np.round(adi * 255), atol=0.15)
        assert '"plard_window": 7' in f.attrs["params"]


def test_export_png(drive, tmp_path):
    out = tmp_path / "d.h5"
    assert run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth").exit_code == 0
    res = run("export-png", out, "--out", tmp_path / "png")
    assert res.exit_code == 0, res.output
    files = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert len(files) == 15 and "0000000002_adi.png" in files and "0000000002_adi_channels.png" in files
    img = cv2.imread(str(tmp_path / "png" / "0000000000_normals.png"))
    assert img.shape == (188, 621, 3)
    with h5py.File(out, "r") as f:
        invalid = ~f["normals_valid"][0]
    assert np.all(img[invalid] == 0) and img[~invalid].any()
    # the ADI picture: sparse points drawn dilated (more lit pixels than points), a legend strip under the image
    adi_img = cv2.imread(str(tmp_path / "png" / "0000000001_adi.png"))
    with h5py.File(out, "r") as f:
        n_points = int(f["adi_valid"][1].any(-1).sum())
    assert adi_img.shape[0] > 188 and adi_img.shape[1] == 621
    assert (adi_img[:188].max(-1) > 0).sum() > 1.5 * n_points
    assert adi_img[188:].max() == 255  # legend text
    panels = cv2.imread(str(tmp_path / "png" / "0000000001_adi_channels.png"))
    assert panels.shape[0] > 3 * 188 and panels.shape[1] == 621
    res = run("export-png", tmp_path / "missing.h5", "--out", tmp_path / "png2")
    assert res.exit_code != 0 and "missing.h5" in res.output and "Traceback" not in res.output


def test_kitti_on_the_real_partial_drive_names_the_missing_file(raw_sample_drive, tmp_path):
    # the shared real drive has OXTS and calibration but no images or scans
    res = run("kitti", "--drive", raw_sample_drive, "--out", tmp_path / "r.h5", "--pose-source", "oxts")
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert "image_02" in res.output and "not found" in res.output
    assert not (tmp_path / "r.h5").exists()


@pytest.fixture(scope="module")
def synth_small(tmp_path_factory) -> Path:
    """A small drive of the project's synthetic world (adi_prep.synth): 94 x 310 images, realistic OXTS."""
    from adi_prep.synth.drive import DriveConfig, synth_drive

    return synth_drive(tmp_path_factory.mktemp("synth"), DriveConfig(frames=4, size="small"))


def test_kitti_on_a_synthetic_drive_with_the_default_smoother_poses(synth_small, tmp_path):
    out = tmp_path / "s.h5"
    res = run("kitti", "--drive", synth_small, "--out", out)
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        assert '"pose_source": "smoother"' in f.attrs["params"]
        label = f["label"][()]
        assert set(np.unique(label).tolist()) <= {0, 1} and label.mean() > 0.05  # road masks: every pixel
        adi, valid = f["adi"][3].astype(np.float32), f["adi_valid"][3]
        gt = np.loadtxt(synth_small / "groundtruth" / "poses_imu.txt").reshape(-1, 3, 4)
        # smoother poses: the world is the smoother's own ENU frame, relative motion matches the truth
        T = f["poses"][()]
        rel = np.linalg.inv(T[2]) @ T[3]
        rel_gt = np.linalg.inv(np.vstack([gt[2], [0, 0, 0, 1]])) @ np.vstack([gt[3], [0, 0, 0, 1]])
        assert np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]) < 0.05
    sel = valid[..., 0] & valid[..., 1] & (adi[..., 0] > 0.2)
    assert sel.sum() > 50
    assert np.mean(np.abs(adi[..., 0] - adi[..., 1])[sel] < 0.1) > 0.8


def test_kitti_interrupted_keeps_the_partial_cache_and_resumes(drive, tmp_path, monkeypatch):
    from adi_prep.cache import compute

    real = compute.compute_frame  # the frame computation the write loop calls (JobCompute)
    calls = {"n": 0}

    def interrupted(job, config, *args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(job, config, *args)

    out = tmp_path / "i.h5"
    monkeypatch.setattr(compute, "compute_frame", interrupted)
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth")
    assert res.exit_code == 1 and "interrupted" in res.output and "i.h5.partial" in res.output
    assert not out.exists() and (tmp_path / "i.h5.partial").exists()
    monkeypatch.setattr(compute, "compute_frame", real)
    res = run("kitti", "--drive", drive, "--out", out, "--pose-source", "groundtruth")
    assert res.exit_code == 0 and "2 frames written this run, 1 resumed" in res.output
    assert out.exists() and not (tmp_path / "i.h5.partial").exists()


# ---- scan times: missing, repeated, swapped or garbled velodyne stamps ------------------------------------------


def _copy_drive(src: Path, dst_root: Path) -> Path:
    """A copy of a drive folder (with its date folder's calibration) that a test may damage; its OXTS stamps
    are moved 3 ms later than the scans', so that a fallback to them shows in the cache."""
    import shutil

    from adi_prep.readers.timestamps import read_timestamps, write_timestamps

    date = dst_root / src.parent.name
    date.mkdir(parents=True)
    for f in src.parent.glob("calib_*.txt"):
        shutil.copy(f, date / f.name)
    d = Path(shutil.copytree(src, date / src.name))
    ox = d / "oxts" / "timestamps.txt"
    write_timestamps(ox, read_timestamps(ox) + 3_000_000)
    return d


def _oxts_stamps(drive: Path) -> np.ndarray:
    from adi_prep.readers.timestamps import read_timestamps

    return read_timestamps(drive / "oxts" / "timestamps.txt")


def _oxts_grid(drive: Path) -> np.ndarray:
    """The least-squares regular grid through the synced OXTS stamps (readers.scan_times), by lstsq."""
    ns = _oxts_stamps(drive)
    k = np.arange(len(ns), dtype=float)
    A = np.stack([np.ones_like(k), k], 1)
    coef = np.linalg.lstsq(A, (ns - ns[0]).astype(float), rcond=None)[0]
    return ns[0] + np.round(A @ coef).astype(np.int64)


def test_drive_without_velodyne_stamps_gets_the_oxts_stamps_recorded(drive, tmp_path):
    d = _copy_drive(drive, tmp_path / "raw")
    (d / "velodyne_points" / "timestamps.txt").unlink()
    out = tmp_path / "c.h5"
    res = run("kitti", "--drive", d, "--out", out, "--pose-source", "oxts")
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        ts = f["timestamps_ns"][()]
        assert np.abs(ts - _oxts_grid(d)).max() <= 1 and np.all(ts > 0)
        assert not np.array_equal(ts, _oxts_stamps(drive))  # not the scans' own stamps
        assert '"scan_time_source": "oxts-grid"' in f.attrs["params"]
        assert "synced OXTS stamps" in f.attrs["problems"] and "timestamps.txt does not exist" in f.attrs["problems"]


@pytest.mark.parametrize("damage", ["repeat", "swap", "garble", "missing_line"])
def test_bad_velodyne_stamps_stop_with_file_and_line_unless_oxts_fallback(drive, tmp_path, damage):
    d = _copy_drive(drive, tmp_path / "raw")
    path = d / "velodyne_points" / "timestamps.txt"
    lines = path.read_text().splitlines()
    if damage == "repeat":
        lines[2] = lines[1]
    elif damage == "swap":
        lines[1], lines[2] = lines[2], lines[1]
    elif damage == "garble":
        lines[1] = "2011-09-26 13:02:25.96X"
    else:
        del lines[1]
    path.write_text("\n".join(lines) + "\n")
    res = run("kitti", "--drive", d, "--out", tmp_path / "x.h5", "--pose-source", "oxts")
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert str(path) in res.output
    if damage != "missing_line":
        assert "line 2" in res.output or "line 3" in res.output, res.output
    out = tmp_path / "fb.h5"
    res = run("kitti", "--drive", d, "--out", out, "--pose-source", "oxts", "--timestamp-fallback", "oxts")
    assert res.exit_code == 0, res.output
    with h5py.File(out, "r") as f:
        assert np.abs(f["timestamps_ns"][()] - _oxts_grid(d)).max() <= 1
        assert not np.array_equal(f["timestamps_ns"][()], _oxts_stamps(drive))
        assert '"scan_time_source": "oxts-grid"' in f.attrs["params"]
        assert '"timestamp_fallback": "oxts"' in f.attrs["params"]
        assert "synced OXTS stamps" in f.attrs["problems"]
