"""`adi-prep poses` as a user runs it: real sample drive, synthetic drive with ground truth, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from adi_prep._testing.simulate import SimConfig, simulate_drive
from adi_prep.navigation.frames import C_enu_flu_from_C_b_n, T_world_imu_from_geodetic
from adi_prep.readers.oxts import write_oxts_dir
from adi_prep.readers.poses import read_poses_txt, write_poses_txt
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main

T0_NS = 1_317_042_145_964_389_445  # 2011-09-26 13:02:25.96 UTC


@pytest.fixture(scope="module")
def synthetic_drive(tmp_path_factory):
    """A drive with a 100 Hz _extract sibling, 10 Hz synced OXTS and groundtruth/poses_imu.txt."""
    root = tmp_path_factory.mktemp("raw") / "2011_09_26"
    d = simulate_drive(
        SimConfig(
            duration_s=12,
            accel_bias=(0.02, 0.0, 0.0),
            accel_noise_sd=0.005,
            gyro_noise_sd=5e-5,
            pos_gm_sigma=0.05,
            pos_white_sigma=0.01,
        ),
        seed=21,
    )
    ns = T0_NS + np.round(d.t * 1e9).astype(np.int64)
    sync = np.arange(5, len(d.t) - 5, 10)
    drive = root / "2011_09_26_drive_0042_sync"
    write_oxts_dir(root / "2011_09_26_drive_0042_extract" / "oxts", d.records, ns)
    write_oxts_dir(drive / "oxts", d.records[sync], ns[sync])
    lat, lon, alt = np.degrees(d.pos[sync, 0]), np.degrees(d.pos[sync, 1]), d.pos[sync, 2]
    gt = T_world_imu_from_geodetic(lat, lon, alt, C_enu_flu_from_C_b_n(d.C_b_n[sync]), lat[0], lon[0], alt[0])
    (drive / "groundtruth").mkdir()
    write_poses_txt(drive / "groundtruth" / "poses_imu.txt", gt)
    return drive, gt


def test_real_sample_drive_smoother_poses(raw_sample_drive, tmp_path):
    out = tmp_path / "poses.txt"
    res = CliRunner().invoke(
        main, ["poses", "--drive", str(raw_sample_drive), "--out", str(out), "--cov", str(tmp_path / "cov.txt")]
    )
    assert res.exit_code == 0, res.output
    T = read_poses_txt(out)
    assert T.shape == (108, 4, 4)
    np.testing.assert_allclose(T[0, :3, 3], 0.0, atol=1e-6)
    assert 50.0 < np.linalg.norm(T[-1, :3, 3]) < 200.0  # ~13 m/s for 11 s
    cov = np.loadtxt(tmp_path / "cov.txt")
    assert cov.shape == (108, 36) and np.isfinite(cov).all()
    assert "108 poses (smoother)" in res.output


def test_synthetic_drive_report_against_ground_truth(synthetic_drive, tmp_path):
    drive, gt = synthetic_drive
    out, rep = tmp_path / "p.txt", tmp_path / "report"
    res = CliRunner().invoke(
        main,
        [
            "poses",
            "--drive",
            str(drive),
            "--out",
            str(out),
            "--source",
            "filter",
            "--loop",
            "open",
            "--report",
            str(rep),
        ],
    )
    assert res.exit_code == 0, res.output
    assert read_poses_txt(out).shape == gt.shape
    for name in ("report.md", "report.json", "trajectory.png", "differences.png", "innovations.png", "rpe.png"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 0
    data = json.loads((rep / "report.json").read_text())
    assert "100 Hz extract" in data["inputs"]
    rpe = {s: data["sources"][s]["rpe"]["t1_trans_rms_cm"] for s in ("oxts", "filter", "smoother")}
    assert rpe["smoother"] < rpe["oxts"] and rpe["filter"] < rpe["oxts"]
    assert data["sources"]["filter"]["loop"] == "open"
    assert "Relative pose errors against ground truth" in (rep / "report.md").read_text()


def test_rate_10_uses_the_synced_records(synthetic_drive, tmp_path):
    drive, gt = synthetic_drive
    out = tmp_path / "p.txt"
    res = CliRunner().invoke(
        main, ["poses", "--drive", str(drive), "--out", str(out), "--rate", "10", "--source", "oxts"]
    )
    assert res.exit_code == 0, res.output
    T = read_poses_txt(out)
    assert np.abs(T[:, :3, 3] - gt[:, :3, 3]).max() < 0.5


@pytest.mark.parametrize("case", ["missing", "no_oxts", "bad_record", "no_out_dir"])
def test_bad_input_gives_a_clear_error(case, tmp_path, synthetic_drive):
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_sync"
    out = tmp_path / "poses.txt"
    if case == "missing":
        drive = tmp_path / "nowhere"
    elif case == "no_oxts":
        drive.mkdir(parents=True)
    elif case == "bad_record":
        src, _ = synthetic_drive
        (drive / "oxts" / "data").mkdir(parents=True)
        for f in ("timestamps.txt",):
            (drive / "oxts" / f).write_text((src / "oxts" / f).read_text())
        for p in sorted((src / "oxts" / "data").iterdir()):
            (drive / "oxts" / "data" / p.name).write_text(p.read_text())
        (drive / "oxts" / "data" / "0000000003.txt").write_text("1 2 3\n")
    elif case == "no_out_dir":
        drive, _ = synthetic_drive
        out = tmp_path / "missing_dir" / "poses.txt"
    res = CliRunner().invoke(main, ["poses", "--drive", str(drive), "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and res.exception is None or isinstance(res.exception, SystemExit)
    assert "Error:" in res.output
    expected = {
        "missing": "no such folder",
        "no_oxts": "no oxts/ folder",
        "bad_record": "0000000003.txt",
        "no_out_dir": "output folder does not exist",
    }[case]
    assert expected in res.output
    assert not out.exists()


def test_help_lists_the_options():
    res = CliRunner().invoke(main, ["poses", "--help"])
    assert res.exit_code == 0
    for opt in ("--drive", "--out", "--source", "--loop", "--report", "--rate", "--cov"):
        assert opt in res.output
