"""The command-line surface: every command answers --help, and the synthetic world ships the real calibration."""

from __future__ import annotations

import numpy as np
import pytest
from adi_prep.readers.calib import load_raw_calib
from adi_prep.synth.drive import default_calib_dir
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main as adi_prep_main
from roadseg_cli.roadseg_main import main as roadseg_main

ADI_PREP_COMMANDS = [
    "synth",
    "inspect",
    "poses",
    "poses-fleet",
    "align-check",
    "kitti",
    "road",
    "cityscapes",
    "match-road",
    "export-png",
    "calib",
]
ROADSEG_COMMANDS = ["summary", "train", "decode-cache", "eval", "predict", "export", "ablate", "paper"]


@pytest.mark.parametrize("name", ADI_PREP_COMMANDS)
def test_adi_prep_commands_have_help(name: str) -> None:
    res = CliRunner().invoke(adi_prep_main, [name, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage: " in res.output and "--help" in res.output
    assert "Not built yet" not in res.output


@pytest.mark.parametrize("name", ROADSEG_COMMANDS)
def test_roadseg_commands_have_help(name: str) -> None:
    res = CliRunner().invoke(roadseg_main, [name, "--help"])
    assert res.exit_code == 0, res.output
    assert "Usage: " in res.output and "Not built yet" not in res.output


def test_groups_list_every_command() -> None:
    out = CliRunner().invoke(adi_prep_main, ["--help"]).output
    assert all(c in out for c in ADI_PREP_COMMANDS)
    out = CliRunner().invoke(roadseg_main, ["--help"]).output
    assert all(c in out for c in ROADSEG_COMMANDS)


def test_shipped_calibration_is_the_real_2011_09_26_one(kitti_samples) -> None:
    """The package carries the real files, so `adi-prep synth` works without ../shared."""
    shipped = default_calib_dir()
    real_dir = kitti_samples / "raw" / "2011_09_26"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        assert (shipped / name).read_bytes() == (real_dir / name).read_bytes()
    calib = load_raw_calib(shipped)
    # P_rect_02 read off calib_cam_to_cam.txt by eye: fx 7.215377e+02, cx 6.095593e+02, tx 4.485728e+01
    assert calib.P_rect_20[0, 0] == pytest.approx(721.5377)
    assert calib.P_rect_20[0, 2] == pytest.approx(609.5593)
    assert calib.P_rect_20[0, 3] == pytest.approx(44.85728)
    np.testing.assert_allclose(calib.T_velo_imu[:3, 3], [-0.8086759, 0.3195559, -0.7997231])


def test_unknown_command_is_a_clear_error() -> None:
    res = CliRunner().invoke(roadseg_main, ["trian"])
    assert res.exit_code != 0 and "No such command" in res.output
