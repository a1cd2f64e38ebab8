"""`adi-prep inspect` on the real samples, on broken copies, on caches and on paths it does not handle."""

from __future__ import annotations

import shutil
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest
from adi_prep.readers.oxts import load_oxts
from adi_prep.readers.summary import step_stats, travelled_distance_m
from click.testing import CliRunner
from roadseg_cli.adi_prep_cmds import inspect_cmd


def _run(*args: str):
    return CliRunner().invoke(inspect_cmd.inspect, [str(a) for a in args])


def test_registered_in_adi_prep(raw_sample_drive: Path) -> None:
    from roadseg_cli.adi_prep_main import main

    res = CliRunner().invoke(main, ["inspect", str(raw_sample_drive)])
    assert res.exit_code == 0 and "frames: 108" in res.output
    assert "distance travelled" in CliRunner().invoke(main, ["inspect", "--help"]).output


def _ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Geodetic -> ECEF on WGS-84 (Groves eq. 2.112; reference.md §3 constants), written out by hand."""
    a, e2 = 6378137.0, 0.0818191908425**2
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    re = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    return np.stack(
        [(re + h) * np.cos(lat) * np.cos(lon), (re + h) * np.cos(lat) * np.sin(lon), ((1 - e2) * re + h) * np.sin(lat)],
        axis=-1,
    )


def test_distance_matches_ecef_chords_and_speed(raw_sample_drive: Path) -> None:
    s = load_oxts(raw_sample_drive / "oxts")
    r = s.records
    dist = travelled_distance_m(r["lat"], r["lon"], r["alt"])
    # ENU is a rotation of ECEF differences: the chord lengths are the same
    chords = np.linalg.norm(np.diff(_ecef(r["lat"], r["lon"], r["alt"]), axis=0), axis=1).sum()
    assert dist == pytest.approx(chords, abs=1e-6)
    # and the OXTS speeds integrated over the stamps agree to a few per cent
    speed = np.sqrt(r["vn"] ** 2 + r["ve"] ** 2 + r["vu"] ** 2)
    integrated = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(s.t_seconds())))
    assert dist == pytest.approx(integrated, rel=0.03)
    assert 100 < dist < 115
    assert travelled_distance_m(r["lat"][:1], r["lon"][:1], r["alt"][:1]) == 0.0


def test_step_stats() -> None:
    s = step_stats(np.array([0, 100_000_000, 300_000_000, 300_000_000], dtype=np.int64))
    assert (s.count, s.span_s, s.min_dt, s.max_dt) == (4, 0.3, 0.0, 0.2)
    assert s.mean_dt == pytest.approx(0.1) and s.rate_hz == pytest.approx(10.0)


def test_inspect_real_raw_drive(raw_sample_drive: Path) -> None:
    res = _run(raw_sample_drive)
    assert res.exit_code == 0, res.output
    out = res.output
    assert "frames: 108 (numbered by oxts)" in out
    assert "oxts             108 files; 108 stamps" in out
    assert "velodyne_points  no data folder; 108 stamps" in out
    assert "time span: 2011-09-26 13:02:25.951199337 .. " in out  # the first velodyne stamp
    assert "distance travelled (OXTS, local ENU): 10" in out and "over 108 packets" in out
    assert "calibration: " in out and "P_rect_02 fx 721.538" in out
    assert "extract drive: none" in out and "ground truth: none" in out and "problems: none" in out


def test_inspect_broken_drive_lists_problems(tmp_path: Path, raw_sample_drive: Path) -> None:
    date = tmp_path / "2011_09_26"
    shutil.copytree(raw_sample_drive.parent, date)
    drive = date / raw_sample_drive.name
    (drive / "oxts" / "data" / "0000000030.txt").unlink()
    (date / "calib_imu_to_velo.txt").unlink()
    res = _run(drive)
    assert res.exit_code == 0, res.output
    assert "index 30" in res.output and "calib_imu_to_velo.txt" in res.output and "problems (" in res.output
    assert "Traceback" not in res.output
    assert _run("--strict", drive).exit_code == 1
    assert _run("--strict", raw_sample_drive).exit_code == 0


def test_inspect_extract_and_groundtruth(tmp_path: Path, raw_sample_drive: Path) -> None:
    date = tmp_path / "2011_09_26"
    shutil.copytree(raw_sample_drive.parent, date)
    drive = date / raw_sample_drive.name
    shutil.copytree(drive / "oxts", date / "2011_09_26_drive_0001_extract" / "oxts")
    gt = drive / "groundtruth"
    gt.mkdir()
    (gt / "poses_imu.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 108)
    out = _run(drive).output
    assert f"extract drive: {date / '2011_09_26_drive_0001_extract'} (OXTS: 108 stamps" in out
    assert "ground truth: " in out and "(108 scan poses)" in out and "problems: none" in out


def test_inspect_date_folder_and_root(raw_sample_drive: Path) -> None:
    res = _run(raw_sample_drive.parent)
    assert res.exit_code == 0
    assert "drives: 1" in res.output and "2011_09_26_drive_0001_sync: 108 frames (oxts)" in res.output
    assert "calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt" in res.output
    res = _run(raw_sample_drive.parents[1])
    assert res.exit_code == 0 and "2011_09_26: 1 drive(s)" in res.output


def test_inspect_road_folder(road_sample_root: Path) -> None:
    res = _run(road_sample_root)
    assert res.exit_code == 0, res.output
    assert "training: 2 frames (um 2, umm 0, uu 0); ground truth 2, calib 1, velodyne 0" in res.output
    assert "testing: 1 frames (um 1, umm 0, uu 0); ground truth 0, calib 1, velodyne 0" in res.output
    assert "um_000001.txt: missing" in res.output
    res = _run(road_sample_root / "testing")
    assert "testing: 1 frames" in res.output and "training" not in res.output.split("\n", 1)[1]
    assert "problems: none" in res.output


def test_inspect_hdf5_cache_calls_the_cache_describer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("rgb", data=np.zeros((1, 2, 2, 3), np.uint8))
    seen = []
    fake = types.ModuleType("adi_prep.cache.inspect")
    fake.describe_cache = lambda p: seen.append(Path(p)) or f"cache {Path(p).name}: 1 frame"
    monkeypatch.setitem(sys.modules, "adi_prep.cache.inspect", fake)
    res = _run(path)
    assert res.exit_code == 0 and res.output.strip() == "cache c.h5: 1 frame" and seen == [path]


def test_inspect_bad_paths(tmp_path: Path, shared_dir: Path) -> None:
    res = _run(tmp_path / "nope")
    assert res.exit_code == 1 and "no such file or folder" in res.output and "Traceback" not in res.output
    res = _run(shared_dir / "docs")
    assert res.exit_code == 1 and "not a raw drive" in res.output
    (tmp_path / "x.txt").write_text("hello")
    assert "not an HDF5 cache" in _run(tmp_path / "x.txt").output
    (tmp_path / "y.h5").write_text("hello")
    res = _run(tmp_path / "y.h5")
    assert res.exit_code == 1 and "not a readable HDF5 file" in res.output


def test_inspect_shows_progress_for_long_oxts_reads(raw_sample_drive: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(inspect_cmd, "PROGRESS_MIN_FILES", 100)
    res = _run(raw_sample_drive)
    assert res.exit_code == 0 and "reading OXTS" in res.output and "frames: 108" in res.output


def test_inspect_cache_errors_are_clean(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", data=np.zeros(3))

    def broken(p):
        raise KeyError("written")

    fake = types.ModuleType("adi_prep.cache.inspect")
    fake.describe_cache = broken
    monkeypatch.setitem(sys.modules, "adi_prep.cache.inspect", fake)
    res = _run(path)
    assert res.exit_code == 1 and res.output.startswith(f"Error: {path}: ") and "written" in res.output
