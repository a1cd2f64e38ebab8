"""A raw IMU and GNSS receiver on the synthetic vehicle: the IMU at its own rate (noise and biases of an
``ImuGrade``) and antenna fixes with a known covariance, an optional outage, and the truth to judge
navigation.gnss_ins against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adi_prep.navigation.frames import D_FLU_FRD
from adi_prep.navigation.gnss_ins import GnssFixes, ImuSamples
from adi_prep.synth.layout import LayoutConfig, make_layout
from adi_prep.synth.motion import MotionResult, simulate_motion
from adi_prep.synth.motion_config import MotionConfig
from adi_prep.synth.rig_writer import antenna_fixes

NS = 1_000_000_000


@dataclass(frozen=True)
class RawGnssDrive:
    """The sensors' outputs and the truth at every IMU epoch (t from the first IMU sample, s)."""

    imu: ImuSamples
    fixes: GnssFixes
    truth_t: np.ndarray
    truth_pos: np.ndarray  # (N, 3) L, lambda (rad), h (m) of the IMU
    truth_C_b_n: np.ndarray  # (N, 3, 3)
    lever_arm_b: np.ndarray  # (3,) FRD, IMU -> antenna
    outage: tuple[float, float] | None
    motion: MotionResult


def raw_gnss_drive(
    seconds: float,
    seed: int = 0,
    gnss_rate_hz: float = 5.0,
    gnss_sigma_neu: tuple[float, float, float] = (0.3, 0.3, 0.6),
    lever_arm_b: tuple[float, float, float] = (0.4, 0.0, -1.2),
    outage: tuple[float, float] | None = None,
    motion: MotionConfig | None = None,
) -> RawGnssDrive:
    """Drive the synthetic road for ``seconds``: a 100 Hz IMU (the motion's grade), fixes every 1/gnss_rate_hz s at
    the antenna with independent N(0, sigma^2) errors per north/east/up axis, none within ``outage`` (s)."""
    cfg = motion or MotionConfig()
    layout = make_layout(LayoutConfig(length_m=max(200.0, 40.0 + 25.0 * seconds)), seed=seed)
    m = simulate_motion(layout, max(int(round(seconds * cfg.scan_rate_hz)), 2), seed, cfg)
    t_ns, first = np.unique(m.times_100hz_ns, return_index=True)  # one row per IMU epoch
    rec = m.oxts_100hz[first]
    t = (t_ns - t_ns[0]) / NS
    f_b = np.stack([rec["ax"], rec["ay"], rec["az"]], -1) @ D_FLU_FRD
    w_b = np.stack([rec["wx"], rec["wy"], rec["wz"]], -1) @ D_FLU_FRD
    lla = m.true_lla_100hz[first]
    pos = np.stack([np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]], -1)
    C = m.true_C_b_n_100hz[first]
    step = max(int(round(cfg.imu_rate_hz / gnss_rate_hz)), 1)
    idx = np.arange(step, len(t), step)
    if outage is not None:
        idx = idx[(t[idx] < outage[0]) | (t[idx] > outage[1])]
    lever = np.asarray(lever_arm_b, dtype=float)
    ant = antenna_fixes(pos[idx], C[idx], lever, gnss_sigma_neu, np.random.default_rng([seed, 17]))
    cov = np.broadcast_to(np.diag(np.square(gnss_sigma_neu)), (len(idx), 3, 3)).copy()
    return RawGnssDrive(ImuSamples(t, f_b, w_b), GnssFixes(t[idx], ant, cov), t, pos, C, lever, outage, m)


def position_errors(drive: RawGnssDrive, t: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(N, 3) north, east, up errors (m) of positions (L, lambda rad, h m) at times t against the drive's truth."""
    from adi_prep.navigation.filter_records import position_scale_scalar

    truth = np.stack([np.interp(t, drive.truth_t, drive.truth_pos[:, k]) for k in range(3)], -1)
    return (pos - truth) * position_scale_scalar(float(truth[0, 0]), float(truth[0, 2]))


def relative_rms(t: np.ndarray, e: np.ndarray, dt: float = 1.0) -> float:
    """RMS over all axes of the change of the error over dt: the relative-pose translation error."""
    j = np.searchsorted(t, t + dt - 1e-6)
    ok = j < len(t)
    return float(np.sqrt(np.mean((e[j[ok]] - e[ok]) ** 2)))
