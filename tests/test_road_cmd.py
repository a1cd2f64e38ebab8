"""`adi-prep road`: the real road samples (no scans), split rules, mapped 3-channel and standard ADIs."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from adi_prep._testing.fakedrive import (
    IMU_TO_VELO_R,
    IMU_TO_VELO_T,
    R_RECT_00,
    VELO_TO_CAM_R,
    VELO_TO_CAM_T,
    FakeDriveConfig,
    write_fake_drive,
)
from adi_prep.base.png import write_png
from adi_prep.cache.reader import read_frame
from adi_prep.geometry import velo_to_image_matrix
from adi_prep.readers import (
    RawDrive,
    RoadDataset,
    encode_road_gt,
    read_velodyne_bin,
    write_road_calib,
    write_road_mapping,
    write_velodyne_bin,
)
from adi_prep.sources.kitti_road import split_road_frames
from click.testing import CliRunner
from oracles.adi import standard_adi
from roadseg_cli.adi_prep_main import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_real_samples_need_allow_missing_scans(road_sample_root, tmp_path):
    res = run("road", "--road-root", road_sample_root, "--out", tmp_path / "t.h5", "--split", "train")
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert "um_000000.bin" in res.output and "--allow-missing-scans" in res.output
    assert not (tmp_path / "t.h5").exists()


def test_real_samples_labels_and_calibration(road_sample_root, tmp_path):
    out = tmp_path / "t.h5"
    res = run("road", "--road-root", road_sample_root, "--out", out, "--split", "train", "--allow-missing-scans")
    assert res.exit_code == 0, res.output
    assert "no velodyne scan" in res.output
    with h5py.File(out, "r") as f:
        assert [x.decode() for x in f["frame_ids"][()]] == ["um_000000"]
        assert [x.decode() for x in f["categories"][()]] == ["um"]
        assert not f["adi_valid"][()].any() and not f["normals_valid"][()].any()
        assert f["calib/P2"][0, 0, 0] == pytest.approx(721.5377)
        assert f["calib/P2"][0, 0, 3] == pytest.approx(44.85728)
        assert f["calib/Tr_cam_to_road"][0, 1, 3] == pytest.approx(-1.597134401910)
        assert f.attrs["complete"] and f["written"][()].all()
    fr = read_frame(out, 0)
    bgr = cv2.imread(str(road_sample_root / "training" / "gt_image_2" / "um_road_000000.png"))
    # devkit colours: blue > 0 road, red > 0 evaluated (BGR order here)
    expect = np.where(bgr[..., 2] > 0, (bgr[..., 0] > 0).astype(np.uint8), 255)
    assert fr["label"].shape == bgr.shape[:2]
    assert np.array_equal(fr["label"], expect)
    assert {0, 1, 255} <= set(np.unique(fr["label"]).tolist())
    rgb = cv2.cvtColor(cv2.imread(str(road_sample_root / "training" / "image_2" / "um_000000.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(fr["rgb"], rgb)


def test_real_sample_without_calibration(road_sample_root, tmp_path):
    # um_000001 (the val split of the samples) has an image and ground truth but no calibration file
    out = tmp_path / "v.h5"
    res = run("road", "--road-root", road_sample_root, "--out", out, "--split", "val", "--allow-missing-scans")
    assert res.exit_code != 0 and "calib/um_000001.txt" in res.output and "Traceback" not in res.output
    res = run(
        "road", "--road-root", road_sample_root, "--out", out, "--split", "val", "--allow-missing-scans", "--skip-bad"
    )
    assert res.exit_code != 0 and "no frame could be written" in res.output
    assert not out.exists() and not (tmp_path / "v.h5.partial").exists()


def test_real_samples_test_split(road_sample_root, tmp_path):
    out = tmp_path / "test.h5"
    res = run("road", "--road-root", road_sample_root, "--out", out, "--split", "test", "--allow-missing-scans")
    assert res.exit_code == 0, res.output
    fr = read_frame(out, 0)
    assert fr["frame_id"] == "um_000000" and np.all(fr["label"] == 255)


def test_split_rule(road_sample_root):
    class F:
        def __init__(self, category, index):
            self.category, self.index = category, index

    # the real benchmark sizes: indices 0-67 train, the rest val, per category
    frames = [F(c, i) for c, n in (("um", 95), ("umm", 96), ("uu", 98)) for i in range(n)]
    train, val = split_road_frames(frames, "train"), split_road_frames(frames, "val")
    assert len(train) == 204 and len(val) == 85
    assert max(f.index for f in train) == 67 and min(f.index for f in val) == 68
    # a small synthetic set (10 per category): the first 7 of each category train, the last 3 validate
    small = [F(c, i) for c in ("um", "uu") for i in range(10)]
    assert [(f.category, f.index) for f in split_road_frames(small, "val")] == [
        ("um", 7),
        ("um", 8),
        ("um", 9),
        ("uu", 7),
        ("uu", 8),
        ("uu", 9),
    ]
    assert len(split_road_frames(small, "train")) == 14
    # the real samples: um_000000, um_000001 -> 70 % of 2 rounds to 1 train frame, 1 val frame
    samples = RoadDataset(road_sample_root, "training")
    assert [f.name for f in split_road_frames(samples, "train")] == ["um_000000"]
    assert [f.name for f in split_road_frames(samples, "val")] == ["um_000001"]


@pytest.fixture(scope="module")
def mapped_road(tmp_path_factory) -> dict:
    """A fake raw drive and a data_road folder built from it: um_000070 (val) mapped to drive frame 3,
    um_000001 (train) unmapped with its own scan (drive frame 1's)."""
    root = tmp_path_factory.mktemp("world")
    drive = write_fake_drive(root / "raw", FakeDriveConfig(n_frames=4, n_azimuth=800, image_scale=0.5))
    raw = RawDrive(drive)
    P2 = raw.calib.P_rect_20
    Tr = np.hstack([VELO_TO_CAM_R, VELO_TO_CAM_T[:, None]])
    calib = {
        "P0": P2,
        "P1": P2,
        "P2": P2,
        "P3": P2,
        "R0_rect": R_RECT_00,
        "Tr_velo_to_cam": Tr,
        "Tr_imu_to_velo": np.hstack([IMU_TO_VELO_R, IMU_TO_VELO_T[:, None]]),
        "Tr_cam_to_road": np.hstack([np.eye(3), np.zeros((3, 1))]),
    }
    road = root / "data_road" / "training"
    for sub in ("image_2", "calib", "gt_image_2", "velodyne"):
        (road / sub).mkdir(parents=True)
    for name, k in (("um_000070", 3), ("um_000001", 1)):
        write_png(road / "image_2" / f"{name}.png", raw.image(k))
        write_road_calib(road / "calib" / f"{name}.txt", calib)
        mask = raw.groundtruth.road_mask(k)
        valid = np.ones_like(mask)
        valid[:20] = False
        write_png(road / "gt_image_2" / f"um_road_{name[3:]}.png", encode_road_gt(mask, valid))
    write_velodyne_bin(road / "velodyne" / "um_000001.bin", raw.velodyne(1))
    mapping = root / "data_road" / "road_mapping.txt"
    write_road_mapping(mapping, [("training", "um_000070", str(drive.relative_to(root / "raw")), 3)])
    return {"root": root, "drive": drive, "road_root": root / "data_road", "mapping": mapping, "P2": P2}


def test_mapped_frames_get_the_drive_temporal_adi(mapped_road, tmp_path):
    m = mapped_road
    kitti = tmp_path / "k.h5"
    assert run("kitti", "--drive", m["drive"], "--out", kitti, "--pose-source", "groundtruth").exit_code == 0
    out = tmp_path / "val.h5"
    res = run(
        "road",
        "--road-root",
        m["road_root"],
        "--out",
        out,
        "--split",
        "val",
        "--raw-root",
        m["root"] / "raw",
        "--mapping",
        m["mapping"],
        "--pose-source",
        "groundtruth",
    )
    assert res.exit_code == 0, res.output
    assert "1 of 1 frames with 3-channel ADIs" in res.output
    fr = read_frame(out, 0)
    ref = read_frame(kitti, 3)
    assert fr["frame_id"] == "um_000070" and fr["category"] == "um"
    for name in ("adi", "adi_valid", "depth", "normals"):
        assert np.array_equal(fr[name], ref[name]), name
    assert not np.array_equal(fr["adi"][..., 0], fr["adi"][..., 1])  # really temporal
    assert np.all(fr["label"][:20] == 255) and np.array_equal(fr["label"][20:], ref["label"][20:])
    np.testing.assert_allclose(fr["pose"], ref["pose"])


def test_unmapped_frames_get_standard_adis(mapped_road, tmp_path):
    m = mapped_road
    out = tmp_path / "train.h5"
    res = run(
        "road",
        "--road-root",
        m["road_root"],
        "--out",
        out,
        "--split",
        "train",
        "--raw-root",
        m["root"] / "raw",
        "--mapping",
        m["mapping"],
        "--pose-source",
        "groundtruth",
    )
    assert res.exit_code == 0, res.output
    fr = read_frame(out, 0)
    assert fr["frame_id"] == "um_000001"
    T = np.eye(4)
    T[:3, :3] = VELO_TO_CAM_R
    T[:3, 3] = VELO_TO_CAM_T
    P = velo_to_image_matrix(m["P2"], R_RECT_00, T)
    scan = read_velodyne_bin(Path(m["road_root"]) / "training" / "velodyne" / "um_000001.bin")
    img, valid = standard_adi(scan, P, 188, 621)
    assert np.array_equal(fr["adi"], img.astype(np.float16)) and np.array_equal(fr["adi_valid"], valid)
    # --raw-root without --mapping is a usage error
    res = run("road", "--road-root", m["road_root"], "--out", out, "--split", "train", "--raw-root", m["root"])
    assert res.exit_code != 0 and "--mapping" in res.output
