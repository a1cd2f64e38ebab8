"""Loosely-coupled INS/GNSS from a raw IMU and GNSS fixes (navigation.gnss_ins) on the synthetic vehicle's 100 Hz
IMU and 5 Hz antenna fixes with a lever arm and a 10 s outage, judged against the truth; the same through a bag
(`adi-prep poses --bag`); the real Husky bag."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from adi_prep._testing.raw_gnss import position_errors, raw_gnss_drive, relative_rms
from adi_prep.navigation.epochs import NavigationError
from adi_prep.navigation.filter_records import position_scale_scalar
from adi_prep.navigation.gnss_ins import (
    GnssFixes,
    GnssInsConfig,
    ImuSamples,
    level,
    run_gnss_ins,
)
from adi_prep.navigation.ins_gnss import filter_solution, smoother_solution
from adi_prep.synth.motion_config import IMU_GRADES, MotionConfig
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main as adi_prep

SIGMA = (0.3, 0.3, 0.6)
OUTAGE = (30.0, 40.0)


@pytest.fixture(scope="module")
def drive():
    """60 s of the synthetic vehicle (tactical IMU), fixes at 5 Hz, lever arm (0.4, 0, -1.2) m FRD."""
    return raw_gnss_drive(60.0, seed=1, gnss_sigma_neu=SIGMA, outage=OUTAGE)


def _config(drive, lever=None) -> GnssInsConfig:
    """The filter told the synthetic IMU's own error budget (its grade) and the lever arm."""
    g = IMU_GRADES[MotionConfig().imu_grade]
    return GnssInsConfig(
        lever_arm_b=tuple(drive.lever_arm_b if lever is None else lever),
        accel_noise_psd=g.accel_noise_psd,
        gyro_noise_psd=g.gyro_noise_psd,
        accel_bias_psd=max(g.accel_bias_walk_psd, 1e-10),
        gyro_bias_psd=max(g.gyro_bias_walk_psd, 1e-14),
        init_accel_bias_sigma=g.accel_bias_sd,
        init_gyro_bias_sigma=g.gyro_bias_sd,
    )


def test_levelling_and_euler_follow_groves() -> None:
    """A body at rest rolled 10 deg and pitched -5 deg measures f^b = -C_n^b g^n (levelling, Groves §5.6)."""
    from adi_prep.base.so3 import from_euler

    C = from_euler(math.radians(10), math.radians(-5), math.radians(30))
    f_b = C.T @ np.array([0.0, 0.0, -9.81])
    roll, pitch = level(f_b)
    assert math.degrees(roll) == pytest.approx(10.0, abs=1e-9) and math.degrees(pitch) == pytest.approx(-5.0, abs=1e-9)
    # yaw 30 deg turns the body's x axis from north towards east
    np.testing.assert_allclose(C[:2, 0] / np.hypot(*C[:2, 0]), [math.cos(math.radians(30)), math.sin(math.radians(30))])


def test_smoother_beats_fixes_and_filter_and_bridges_the_outage(drive) -> None:
    run = run_gnss_ins(drive.imu, drive.fixes, _config(drive))
    fs, ss = filter_solution(run), smoother_solution(run)
    e_f, e_s = position_errors(drive, fs.t, fs.pos), position_errors(drive, ss.t, ss.pos)
    fx = drive.fixes
    # the fixes hold the antenna, the solutions the IMU: compare the fixes' own errors at the antenna
    ant = np.stack([fx.pos[i] for i in range(len(fx.t))])
    e_fix = position_errors(drive, fx.t, ant)
    rel_fix, rel_filter, rel_smooth = relative_rms(fx.t, e_fix), relative_rms(fs.t, e_f), relative_rms(ss.t, e_s)
    # two independent fixes 1 s apart: sqrt(2) x the per-axis sigma, about 0.6 m RMS over the axes
    assert rel_fix == pytest.approx(math.sqrt(2 * np.mean(np.square(SIGMA))), rel=0.25)
    assert rel_smooth < rel_fix / 10 and rel_smooth < rel_filter / 3
    out = (ss.t > OUTAGE[0]) & (ss.t < OUTAGE[1])
    assert out.sum() > 900  # 10 s of 100 Hz epochs without a fix
    assert np.abs(e_s[out]).max() < min(SIGMA)  # bridged: inside the outage the smoother stays below a fix's sigma
    accepted = [i.d2 for i in run.innovations if i.accepted]
    assert 0.5 < np.mean(accepted) / 3 < 2.0  # consistent: mean NIS per dimension near 1
    assert sum(not i.accepted for i in run.innovations) <= 0.01 * len(run.innovations)


def test_the_lever_arm_moves_the_height_by_its_own_size(drive) -> None:
    """Without the 1.2 m lever arm (antenna above the IMU) the solution's height is the antenna's: 1.2 m up."""
    wrong = smoother_solution(run_gnss_ins(drive.imu, drive.fixes, _config(drive, lever=(0.0, 0.0, 0.0))))
    right = smoother_solution(run_gnss_ins(drive.imu, drive.fixes, _config(drive)))
    up_wrong = np.median(position_errors(drive, wrong.t, wrong.pos)[:, 2])
    up_right = np.median(position_errors(drive, right.t, right.pos)[:, 2])
    assert up_wrong == pytest.approx(1.2, abs=0.15) and abs(up_right) < 0.1


def test_alignment_needs_motion_or_a_given_heading() -> None:
    t = np.arange(0, 5, 0.01)
    f = np.tile([0.0, 0.0, -9.81], (len(t), 1))
    imu = ImuSamples(t, f, np.zeros_like(f))
    tf = np.arange(0.2, 5, 0.2)
    pos = np.tile([math.radians(48.0), math.radians(11.0), 500.0], (len(tf), 1))
    fixes = GnssFixes(tf, pos, np.tile(np.eye(3) * 0.09, (len(tf), 1, 1)))
    with pytest.raises(NavigationError, match="never moves 20.0 m from its start: the heading cannot be aligned"):
        run_gnss_ins(imu, fixes, GnssInsConfig())
    run = run_gnss_ins(imu, fixes, GnssInsConfig(initial_yaw_rad=0.3))
    sol = smoother_solution(run)
    assert np.abs(_plain_metres(sol.pos, pos[0])).max() < 0.05  # standing still stays put


def _plain_metres(pos: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Geodetic offsets from ref in metres (spherical approximation, enough for centimetres over metres)."""
    R = 6_378_137.0
    return np.stack([(pos[:, 0] - ref[0]) * R, (pos[:, 1] - ref[1]) * R * math.cos(ref[0]), pos[:, 2] - ref[2]], -1)


def test_poses_from_an_mcap_bag_of_the_synthetic_rig(drive, tmp_path: Path) -> None:
    """The drive's IMU (REP 103 body axes: x forward, y left, z up) and fixes (ENU covariance) as an MCAP bag:
    `adi-prep poses --bag` gives 10 Hz poses whose relative motion matches the truth."""
    from adi_prep.synth import ros_bag as W

    ts = W.typestore_for("mcap")
    t0 = 1_600_000_000_000_000_000
    flu = np.array([1.0, -1.0, -1.0])
    msgs = [
        W.BagMessage(
            "/imu",
            "sensor_msgs/msg/Imu",
            t0 + int(round(t * 1e9)),
            W.imu(ts, t0 + int(round(t * 1e9)), "imu", w * flu, f * flu),
        )
        for t, f, w in zip(drive.imu.t, drive.imu.f_b, drive.imu.w_b, strict=True)
    ]
    enu = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]])
    for t, p, c in zip(drive.fixes.t, drive.fixes.pos, drive.fixes.cov_neu, strict=True):
        ns = t0 + int(round(t * 1e9))
        fix = W.nav_sat_fix(ts, ns, "gps", math.degrees(p[0]), math.degrees(p[1]), p[2], enu @ c @ enu.T)
        msgs.append(W.BagMessage("/fix", "sensor_msgs/msg/NavSatFix", ns, fix))
    msgs.sort(key=lambda m: m.t_ns)
    bag = W.write_bag(tmp_path / "rig", "mcap", msgs)
    lever = drive.lever_arm_b * flu  # FRD -> the command's forward, left, up
    out = tmp_path / "poses.txt"
    args = ["poses", "--bag", str(bag), "--out", str(out), "--lever-arm", ",".join(f"{v:g}" for v in lever)]
    res = CliRunner().invoke(adi_prep, args)
    assert res.exit_code == 0, res.output
    assert "mean NIS per dimension" in res.output
    T = np.loadtxt(out).reshape(-1, 3, 4)
    stamps = (np.loadtxt(tmp_path / "poses_times.txt", dtype=np.int64) - t0) / 1e9
    assert np.allclose(np.diff(stamps), 0.1, atol=1e-6)
    # relative translation over 1 s (10 poses) against the truth's, in the truth's own ENU metres
    truth = np.stack([np.interp(stamps, drive.truth_t, drive.truth_pos[:, k]) for k in range(3)], -1)
    s = position_scale_scalar(float(truth[0, 0]), float(truth[0, 2]))
    true_enu = np.stack(
        [(truth[:, 1] - truth[0, 1]) * s[1], (truth[:, 0] - truth[0, 0]) * s[0], truth[:, 2] - truth[0, 2]], -1
    )
    d_est, d_true = T[10:, :, 3] - T[:-10, :, 3], true_enu[10:] - true_enu[:-10]
    assert np.sqrt(np.mean((d_est - d_true) ** 2)) < 0.05


def test_poses_from_the_real_husky_bag(shared_dir: Path, tmp_path: Path) -> None:
    """The real robot's 30 Hz IMU and 2.5 Hz fixes (0.9 m sigma): aligned, consistent, and a robot's speed."""
    bag = shared_dir / "ros_bags" / "husky_imu_gnss_odom.bag"
    out = tmp_path / "husky.txt"
    res = CliRunner().invoke(adi_prep, ["poses", "--bag", str(bag), "--out", str(out)])
    assert res.exit_code == 0, res.output
    nis = float(res.output.split("mean NIS per dimension ")[1].split()[0])
    assert 0.3 < nis < 3.0
    T = np.loadtxt(out).reshape(-1, 3, 4)
    speed = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1) / 0.1
    assert np.percentile(speed, 95) < 2.5  # a Husky's top speed is 1 m/s: nothing runs away
