"""HDF5 cache: layout, round trip, resume after an interruption, parameter checks, bad scans, shards, workers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from adi_prep._testing.fakedrive import FakeDriveConfig, write_fake_drive
from adi_prep.adi.formula import AdiParams
from adi_prep.cache import compute
from adi_prep.cache.compute import compute_frame
from adi_prep.cache.inspect import describe_cache
from adi_prep.cache.jobs import PrepConfig, RunOptions
from adi_prep.cache.reader import read_frame
from adi_prep.cache.source_run import run_source, source_frame_jobs, source_frames
from adi_prep.cache.writer import CacheError, partial_path
from adi_prep.readers import KittiFormatError, RawDrive, read_poses_txt
from adi_prep.sources.kitti_raw import KittiRawSource
from adi_prep.sources.poses import frame_poses

N_FRAMES = 5


@pytest.fixture(scope="module")
def fake_drive(tmp_path_factory) -> Path:
    """A 5-frame half-resolution KITTI-format drive with exact poses and noisy OXTS."""
    root = tmp_path_factory.mktemp("raw")
    return write_fake_drive(root, FakeDriveConfig(n_frames=N_FRAMES, n_azimuth=1000, image_scale=0.5))


@pytest.fixture(scope="module")
def full_cache(fake_drive, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "drive.h5"
    run_kitti(fake_drive, out, PrepConfig(pose_source="groundtruth"))
    return out


GT = PrepConfig(pose_source="groundtruth")


def run_kitti(
    drive: Path, out: Path, config: PrepConfig, frames: str | None = None, options: RunOptions = RunOptions()
):
    """The kitti command's library call."""
    return run_source(KittiRawSource(drive), str(out), config, frames, options)


def drive_poses(drive: Path, source: str):
    """(source, frames, poses) of a raw drive for a pose source."""
    src = KittiRawSource(drive)
    refs = source_frames(src)
    return src, refs, frame_poses(src, refs, source)[0]


def drive_job(sp, k: int, cfg: PrepConfig):
    """The job of drive position k."""
    src, refs, poses = sp
    return source_frame_jobs(src, refs, [k], poses, cfg)[0]


def test_layout_follows_the_architecture(full_cache, fake_drive):
    with h5py.File(full_cache, "r") as f:
        expect = {
            "rgb": (np.uint8, (N_FRAMES, 188, 621, 3)),
            "adi": (np.float16, (N_FRAMES, 188, 621, 3)),
            "adi_valid": (np.bool_, (N_FRAMES, 188, 621, 3)),
            "depth": (np.float16, (N_FRAMES, 188, 621)),
            "normals": (np.float16, (N_FRAMES, 188, 621, 3)),
            "normals_valid": (np.bool_, (N_FRAMES, 188, 621)),
            "label": (np.uint8, (N_FRAMES, 188, 621)),
            "timestamps_ns": (np.int64, (N_FRAMES,)),
            "poses": (np.float64, (N_FRAMES, 4, 4)),
            "written": (np.bool_, (N_FRAMES,)),
        }
        for name, (dtype, shape) in expect.items():
            assert f[name].dtype == dtype and f[name].shape == shape, name
        for name in ("rgb", "adi", "depth", "label"):
            assert f[name].chunks[0] == 1
        for name in ("adi", "adi_valid", "depth", "normals", "normals_valid", "label"):
            assert f[name].compression == "lzf", name
        assert f["rgb"].compression is None  # camera pixels are stored raw under lzf (writer docstring)
        assert f["calib/P2"].shape == (N_FRAMES, 3, 4) and f["calib/R0_rect"].shape == (N_FRAMES, 4, 4)
        assert [x.decode() for x in f["frame_ids"][()]] == [f"{i:010d}" for i in range(N_FRAMES)]
        assert f.attrs["complete"] and f.attrs["lidar_modality"] == "adi" and f.attrs["tool_version"]
        params = json.loads(f.attrs["params"])
        assert params["adi_window_h"] == 15 and params["adi_max_3d_dist_m"] == 0.3
        assert params["adi_scale_m_per_px"] == 0.05 and params["pose_source"] == "groundtruth"
        assert params["adi_mode"] == "temporal"
        assert f["written"][()].all()
        np.testing.assert_allclose(f["poses"][()], read_poses_txt(fake_drive / "groundtruth" / "poses_imu.txt"))
        assert np.all(np.diff(f["timestamps_ns"][()]) == 100_000_000)
    assert not partial_path(full_cache).exists()


def test_round_trip_equals_the_computed_frame(full_cache, fake_drive):
    drive = RawDrive(fake_drive)
    job = drive_job(drive_poses(fake_drive, "groundtruth"), 3, GT)
    rec = compute_frame(job, GT)
    fr = read_frame(full_cache, 3)
    assert fr["frame_id"] == "0000000003"
    assert np.array_equal(fr["rgb"], drive.image(3))
    for name in ("adi", "adi_valid", "depth", "normals", "normals_valid", "label"):
        assert np.array_equal(fr[name], np.asarray(getattr(rec, name)).astype(fr[name].dtype)), name
    # label from groundtruth/road_mask (255 -> 1), every pixel evaluated
    mask = drive.groundtruth.road_mask(3)
    assert np.array_equal(fr["label"], mask.astype(np.uint8))
    # the ADI is 0 where invalid, in [0, 1] where valid; depth > 0 exactly where some channel has a point
    assert np.all(fr["adi"][~fr["adi_valid"]] == 0) and fr["adi"].max() <= 1.0
    assert fr["adi_valid"].any(axis=2).sum() >= (fr["depth"] > 0).sum() * 0.99
    text = describe_cache(full_cache)
    assert "complete: True" in text and "adi_window_h: 15" in text


def test_start_of_drive_channels_reuse_scan_zero(full_cache):
    fr0 = read_frame(full_cache, 0)
    fr1 = read_frame(full_cache, 1)
    assert np.array_equal(fr0["adi"][..., 0], fr0["adi"][..., 1])
    assert np.array_equal(fr0["adi"][..., 0], fr0["adi"][..., 2])
    assert np.array_equal(fr1["adi"][..., 1], fr1["adi"][..., 2])  # t = 1: channel 2 also uses scan 0
    assert not np.array_equal(fr1["adi"][..., 0], fr1["adi"][..., 1])


def _all_datasets(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        out["attrs"] = {k: f.attrs[k] for k in f.attrs if k != "source_paths"}
        return out


def test_resume_after_an_interruption_equals_an_uninterrupted_run(full_cache, fake_drive, tmp_path, monkeypatch):
    out = tmp_path / "resumed.h5"
    real = compute.compute_frame  # the frame computation the write loop calls (JobCompute)
    calls = {"n": 0}

    def failing(job, config, *args):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("simulated crash")
        return real(job, config, *args)

    monkeypatch.setattr(compute, "compute_frame", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_kitti(fake_drive, out, GT)
    assert not out.exists()
    with h5py.File(partial_path(out), "r") as f:
        assert f["written"][()].tolist() == [True, True, True, False, False]
        assert not f.attrs["complete"]
    monkeypatch.setattr(compute, "compute_frame", real)
    summary = run_kitti(fake_drive, out, GT)
    assert summary.resumed == 3 and summary.written == 2
    assert out.exists() and not partial_path(out).exists()
    a, b = _all_datasets(out), _all_datasets(full_cache)
    assert a.keys() == b.keys()
    for key in a:
        if key == "attrs":
            assert a[key]["params"] == b[key]["params"]
            continue
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key
    # a rerun of a complete cache does nothing
    again = run_kitti(fake_drive, out, GT)
    assert again.up_to_date and again.written == 0


def test_different_parameters_are_refused(full_cache, fake_drive, tmp_path):
    out = tmp_path / "c.h5"
    shutil.copy(full_cache, out)
    other = PrepConfig(pose_source="groundtruth", adi=AdiParams(window_h=11))
    with pytest.raises(CacheError, match="different parameters.*adi_window_h"):
        run_kitti(fake_drive, out, other)
    with pytest.raises(CacheError, match=r"different parameters \(frames\)"):
        run_kitti(fake_drive, out, GT, frames="0:3")
    summary = run_kitti(fake_drive, out, other, options=RunOptions(overwrite=True))
    assert summary.written == N_FRAMES
    with h5py.File(out, "r") as f:
        assert json.loads(f.attrs["params"])["adi_window_h"] == 11
    # a partial file with other parameters is refused too
    part = partial_path(tmp_path / "p.h5")
    shutil.copy(full_cache, part)
    with pytest.raises(CacheError, match="interrupted run"):
        run_kitti(fake_drive, tmp_path / "p.h5", other)


def test_bad_scan_stops_or_is_left_out(fake_drive, tmp_path):
    root = tmp_path / "raw"
    shutil.copytree(fake_drive.parent, root / fake_drive.parent.name)
    drive = root / fake_drive.parent.name / fake_drive.name
    bad = drive / "velodyne_points" / "data" / "0000000002.bin"
    bad.write_bytes(bad.read_bytes()[:-7])
    with pytest.raises(KittiFormatError, match="0000000002.bin"):
        run_kitti(drive, tmp_path / "a.h5", GT)
    assert not (tmp_path / "a.h5").exists()
    summary = run_kitti(drive, tmp_path / "b.h5", GT, options=RunOptions(skip_bad=True))
    assert summary.skipped == ["0000000002"]
    assert any("0000000002.bin" in p for p in summary.problems)
    with h5py.File(tmp_path / "b.h5", "r") as f:
        assert [x.decode() for x in f["frame_ids"][()]] == ["0000000000", "0000000001", "0000000003", "0000000004"]
        assert f["written"][()].all() and f.attrs["complete"]
        assert any("0000000002.bin" in p for p in json.loads(f.attrs["problems"]))
    # frame 3's channel 1 (scan 2 unreadable) fell back to scan 3 itself
    fr = read_frame(tmp_path / "b.h5", 2)
    assert np.array_equal(fr["adi"][..., 0], fr["adi"][..., 1])


def test_shards_and_workers(full_cache, fake_drive, tmp_path):
    s0 = run_kitti(fake_drive, tmp_path / "s0.h5", GT, options=RunOptions(shard="0/2", workers=2))
    s1 = run_kitti(fake_drive, tmp_path / "s1.h5", GT, options=RunOptions(shard="1/2"))
    assert s0.written == 3 and s1.written == 2
    with h5py.File(tmp_path / "s0.h5", "r") as f, h5py.File(full_cache, "r") as g:
        assert [x.decode() for x in f["frame_ids"][()]] == ["0000000000", "0000000002", "0000000004"]
        assert np.array_equal(f["adi"][1], g["adi"][2]) and np.array_equal(f["normals"][2], g["normals"][4])
    with pytest.raises(ValueError, match="shard"):
        run_kitti(fake_drive, tmp_path / "x.h5", GT, options=RunOptions(shard="2/2"))


def test_static_structure_coincides_with_true_poses_more_than_with_oxts(fake_drive):
    """Channels t-1, t-2 registered with the true poses line up with channel t on the static street; with the
    fake drive's OXTS solution (0.15 m / 0.23 deg random errors) they line up less."""
    agreement = {}
    for source in ("groundtruth", "oxts"):
        sp = drive_poses(fake_drive, source)
        cfg = PrepConfig(pose_source=source)
        fractions = []
        for t in (2, 3, 4):
            rec = compute_frame(drive_job(sp, t, cfg), cfg)
            adi, valid = rec.adi.astype(np.float32), rec.adi_valid
            for c in (1, 2):
                # static structure: pixels where channel 0 shows a wall/box edge (ADI > 0.2)
                sel = valid[..., 0] & valid[..., c] & (adi[..., 0] > 0.2)
                fractions.append(np.mean(np.abs(adi[..., 0] - adi[..., c])[sel] < 0.1))
        agreement[source] = float(np.mean(fractions))
    assert agreement["groundtruth"] > 0.85
    assert agreement["groundtruth"] > agreement["oxts"] + 0.05, agreement


@pytest.mark.slow
def test_bench_preprocessing_reports_every_stage():
    from roadseg_cli.benchmarks.preprocessing import bench_preprocessing

    r = bench_preprocessing(quick=True)
    assert set(r["stages"]) == {"reading", "registration", "projection", "adi", "targets", "hdf5_write"}
    assert r["image_size"] == [375, 1242] and r["points_per_scan"] > 100_000
    b = r["baselines"]
    assert b["adi_fast_minus_reference_max_abs"] < 1e-5  # the figures come from a correct fast version
    assert b["adi_fast_vs_reference_speedup"] > 10 and b["kitti_command_frames_per_second_one_core"] > 0


def test_registered_scans_land_on_the_known_surfaces(fake_drive):
    """Scan t-2 registered into frame t with the job's transform, then mapped to the world with the true pose of t,
    lies on the fake street's analytic surfaces (ground z = 0, walls y = ±8) to the LiDAR's 1 cm noise."""
    from adi_prep._testing.fakedrive import T_velo_imu
    from adi_prep.base import rigid
    from adi_prep.readers import read_velodyne_bin

    sp = drive_poses(fake_drive, "groundtruth")
    poses = sp[2]
    job = drive_job(sp, 4, GT)
    path, T = job.channels[2][0]
    assert Path(path).name == "0000000002.bin"
    pts = read_velodyne_bin(path)[:, :3].astype(np.float64)
    world = rigid.apply(poses[4] @ rigid.invert(T_velo_imu()) @ T, pts)
    ground = world[:, 2] < 0.2
    wall = np.abs(np.abs(world[:, 1]) - 8.0) < 0.3
    assert ground.sum() > 10_000 and wall.sum() > 1_000
    # (the selections also hold the feet of walls and boxes, hence fractions rather than maxima)
    assert np.median(np.abs(world[ground, 2])) < 0.01 and np.mean(np.abs(world[ground, 2]) < 0.03) > 0.9
    assert np.median(np.abs(np.abs(world[wall, 1]) - 8.0)) < 0.01
    # the street is uniform along x: the parked car's rear face (x = 12) checks the forward registration
    face = (world[:, 1] > 3.6) & (world[:, 1] < 5.2) & (world[:, 2] > 0.2) & (world[:, 2] < 1.3)
    face &= (world[:, 0] > 10.0) & (world[:, 0] < 14.0)
    assert face.sum() > 50 and np.median(np.abs(world[face, 0] - 12.0)) < 0.01
    # with the noisy OXTS poses the same points miss the ground by more
    _, T_o = drive_job(drive_poses(fake_drive, "oxts"), 4, PrepConfig(pose_source="oxts")).channels[2][0]
    world_o = rigid.apply(poses[4] @ rigid.invert(T_velo_imu()) @ T_o, pts)
    assert np.median(np.abs(world_o[ground, 2])) > 3 * np.median(np.abs(world[ground, 2]))


def test_allocator_policy_is_set_once_where_glibc_has_mallopt():
    import platform

    from adi_prep.cache.allocator import retain_freed_memory

    first = retain_freed_memory()
    assert retain_freed_memory() is first  # once per process, the same answer after
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert first is True


def test_writer_low_level_rows_equal_high_level_assignment(tmp_path):
    from adi_prep.cache.writer import CacheSpec, CacheWriter, FrameRecord

    H, W = 4, 6
    rng = np.random.default_rng(1)
    rec = FrameRecord(
        rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        adi=rng.random((H, W, 3)).astype(np.float16),
        adi_valid=rng.random((H, W, 3)) > 0.5,
        depth=rng.random((H, W)).astype(np.float16),
        normals=rng.random((H, W, 3)).astype(np.float16),
        normals_valid=rng.random((H, W)) > 0.5,
        label=rng.integers(0, 2, (H, W), dtype=np.uint8),
        timestamp_ns=123456789,
        pose=np.arange(16.0).reshape(4, 4),
        P2=np.arange(12.0).reshape(3, 4),
        R0_rect=np.eye(3) * 2.0,  # 3x3 -> stored in a 4x4 identity
        Tr_velo_to_cam=np.arange(12.0).reshape(3, 4),  # 3x4 -> stored with a [0 0 0 1] row
    )
    with CacheWriter(tmp_path / "c.h5", CacheSpec(["a", "b"], ["s", "s"], ["", ""], H, W, {}, {})) as w:
        w.write(1, rec)
        w.write(0, rec)
        w.finalize()
    with h5py.File(tmp_path / "c.h5", "r") as f:
        for name in ("rgb", "adi", "adi_valid", "depth", "normals", "normals_valid", "label"):
            for i in (0, 1):
                assert f[name][i].tobytes() == np.asarray(getattr(rec, name)).tobytes(), name
        assert f["timestamps_ns"][()].tolist() == [123456789, 123456789]
        assert f["image_size"][()].tolist() == [[H, W], [H, W]]
        assert f["written"][()].tolist() == [True, True]
        np.testing.assert_array_equal(f["poses"][1], np.arange(16.0).reshape(4, 4))
        np.testing.assert_array_equal(f["calib/P2"][0], np.arange(12.0).reshape(3, 4))
        np.testing.assert_array_equal(f["calib/R0_rect"][0], np.diag([2.0, 2.0, 2.0, 1.0]))
        tr = np.vstack([np.arange(12.0).reshape(3, 4), [0, 0, 0, 1]])
        np.testing.assert_array_equal(f["calib/Tr_velo_to_cam"][1], tr)
        assert np.isnan(f["calib/Tr_cam_to_road"][0]).all()  # never given: the fill value
