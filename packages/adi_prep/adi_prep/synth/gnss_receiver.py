"""A GNSS receiver on the synthetic vehicle: antenna fixes at its own rate from the true IMU trajectory, with
independent N(0, sigma^2) errors per north / east / up axis and an optional outage (no fixes inside it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adi_prep.navigation.gnss_ins import ned_offset


@dataclass(frozen=True)
class ReceiverConfig:
    """Fix rate, error per axis (north, east, up, m), lever arm IMU -> antenna (body FRD, m), outage (s)."""

    rate_hz: float = 5.0
    sigma_neu: tuple[float, float, float] = (0.3, 0.3, 0.6)
    lever_arm_b: tuple[float, float, float] = (0.4, 0.0, -1.2)
    outage: tuple[float, float] | None = None


@dataclass(frozen=True)
class AntennaFixes:
    """The receiver's fixes: the IMU epochs they fall on, antenna L, lambda (rad), h (m), NEU covariances (m^2)."""

    index: np.ndarray  # (F,) into the IMU epochs
    pos: np.ndarray  # (F, 3)
    cov_neu: np.ndarray  # (F, 3, 3)


def antenna_fixes(
    t: np.ndarray, pos: np.ndarray, C_b_n: np.ndarray, imu_rate_hz: float, cfg: ReceiverConfig, seed: int
) -> AntennaFixes:
    """Fixes every imu_rate_hz / rate_hz IMU epochs (from the second step on) at the antenna, none within the outage:
    the true IMU position ``pos`` (L, lambda rad, h m at times ``t`` s) moved by C_b^n · lever arm, plus noise."""
    step = max(int(round(imu_rate_hz / cfg.rate_hz)), 1)
    idx = np.arange(step, len(t), step)
    if cfg.outage is not None:
        idx = idx[(t[idx] < cfg.outage[0]) | (t[idx] > cfg.outage[1])]
    lever = np.asarray(cfg.lever_arm_b, dtype=float)
    rng = np.random.default_rng([seed, 17])
    noise = rng.standard_normal((len(idx), 3)) * np.asarray(cfg.sigma_neu)
    ant = np.stack(
        [ned_offset(pos[i], C_b_n[i] @ lever + np.array([n[0], n[1], -n[2]])) for i, n in zip(idx, noise, strict=True)]
    )
    cov = np.broadcast_to(np.diag(np.square(cfg.sigma_neu)), (len(idx), 3, 3)).copy()
    return AntennaFixes(idx, ant, cov)
