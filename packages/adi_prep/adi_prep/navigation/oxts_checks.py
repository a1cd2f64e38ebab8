"""Self-consistency of the OXTS solution: does its position (attitude) move as its own velocity (gyro) says?

A record whose position increment disagrees with the trapezoidal integral of the OXTS velocity, or whose attitude
change disagrees with the integrated gyro samples, is a jump of the OXTS solution itself. Only such a jump may be
taken as a step of the OXTS error by the filter (ins_gnss); when the filter departs from a self-consistent OXTS,
the filter drifted and re-converges instead.
"""

from __future__ import annotations

import numpy as np
import pymap3d

from adi_prep.navigation.so3 import exp_so3, log_so3


def position_velocity_residual(t: np.ndarray, rec: np.ndarray) -> np.ndarray:
    """(N-1, 3) m, north/east/up: OXTS position increment minus tau (v_k + v_k+1)/2 between consecutive records."""
    lat, lon, alt = (np.asarray(rec[k], dtype=float) for k in ("lat", "lon", "alt"))
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat[0], lon[0], alt[0])
    p = np.stack([n, e, u], -1)
    v = np.stack([rec["vn"], rec["ve"], rec["vu"]], -1).astype(float)
    tau = np.diff(np.asarray(t, dtype=float))
    return np.diff(p, axis=0) - 0.5 * (v[1:] + v[:-1]) * tau[:, None]


def attitude_gyro_residual(t: np.ndarray, C_b_n: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """(N-1, 3) rad, body axes: rotation from the trapezoid-integrated gyro samples (FRD) to the OXTS change."""
    tau = np.diff(np.asarray(t, dtype=float))
    R_rel = np.swapaxes(C_b_n[:-1], -1, -2) @ C_b_n[1:]
    R_gyro = exp_so3(0.5 * (w_b[:-1] + w_b[1:]) * tau[:, None])
    return log_so3(np.swapaxes(R_gyro, -1, -2) @ R_rel)


def unexplained_motion(residual: np.ndarray, t: np.ndarray, window_s: float) -> np.ndarray:
    """(N,) largest |sum of residuals| over the windows [t_j, t_k] of at most window_s ending at each record k.

    residual (N, 3) per record, the increment from the previous record (0 for the first), t (N,) s: how far the
    OXTS moved unlike its own rate sensor over any stretch up to window_s (a slow glide of the solution shows
    here, not in one record). A window from record j to k sums the increments j+1 .. k.
    """
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(residual, axis=0)])
    t = np.asarray(t, dtype=float)
    start = np.searchsorted(t, t - window_s, side="left")
    out = np.zeros(len(t))
    for lag in range(int(np.max(np.arange(len(t)) - start, initial=0)) + 1):
        j = np.arange(len(t)) - lag
        ok = j >= start
        d = np.linalg.norm(c[np.arange(len(t)) + 1] - c[np.maximum(j, 0) + 1], axis=-1)
        out = np.where(ok, np.maximum(out, d), out)
    return out
