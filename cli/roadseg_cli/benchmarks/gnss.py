"""`make bench` section: INS/GNSS from a raw IMU and GNSS fixes (navigation.gnss_ins) against the synthetic truth.

The synthetic vehicle's 100 Hz IMU (its motion's grade) and 5 Hz antenna fixes with 0.3 / 0.3 / 0.6 m errors and a
lever arm, no fix over a 10 s outage (adi_prep._testing.raw_gnss). Per source: the RMS over axes of the change of
the position error over 1 s (the relative-pose translation error), the largest error inside the outage, and the
filter's mean NIS per dimension.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

SIGMA = (0.3, 0.3, 0.6)


def bench_gnss(quick: bool = False) -> dict[str, Any]:
    """The table of the README's raw IMU + GNSS section."""
    from adi_prep._testing.raw_gnss import position_errors, raw_gnss_drive, relative_rms
    from adi_prep.navigation.gnss_ins import GnssInsConfig, run_gnss_ins
    from adi_prep.navigation.ins_gnss import filter_solution, smoother_solution
    from adi_prep.synth.motion_config import IMU_GRADES, MotionConfig

    seconds, outage = (30.0, (15.0, 25.0)) if quick else (60.0, (30.0, 40.0))
    drive = raw_gnss_drive(seconds, seed=1, gnss_sigma_neu=SIGMA, outage=outage)
    g = IMU_GRADES[MotionConfig().imu_grade]
    cfg = GnssInsConfig(
        lever_arm_b=tuple(drive.lever_arm_b),
        accel_noise_psd=g.accel_noise_psd,
        gyro_noise_psd=g.gyro_noise_psd,
        accel_bias_psd=max(g.accel_bias_walk_psd, 1e-10),
        gyro_bias_psd=max(g.gyro_bias_walk_psd, 1e-14),
        init_accel_bias_sigma=g.accel_bias_sd,
        init_gyro_bias_sigma=g.gyro_bias_sd,
    )
    t0 = time.perf_counter()
    run = run_gnss_ins(drive.imu, drive.fixes, cfg)
    filter_s = time.perf_counter() - t0
    out: dict[str, Any] = {"seconds": seconds, "outage_s": list(outage), "fix_sigma_neu_m": list(SIGMA)}
    fx = drive.fixes
    out["fixes"] = {"relative_1s_rms_m": relative_rms(fx.t, position_errors(drive, fx.t, fx.pos))}
    for name, sol in (("filter", filter_solution(run)), ("smoother", smoother_solution(run))):
        e = position_errors(drive, sol.t, sol.pos)
        inside = (sol.t > outage[0]) & (sol.t < outage[1])
        out[name] = {"relative_1s_rms_m": relative_rms(sol.t, e), "outage_max_m": float(np.abs(e[inside]).max())}
    d2 = [i.d2 for i in run.innovations if i.accepted]
    out["filter"]["mean_nis_per_dim"] = float(np.mean(d2) / 3.0)
    out["filter"]["seconds_per_imu_second"] = filter_s / seconds
    for k in ("fixes", "filter", "smoother"):
        row = out[k]
        print(
            f"   {k:9s} relative 1 s RMS {row['relative_1s_rms_m']:.3f} m"
            + (f", outage max {row['outage_max_m']:.3f} m" if "outage_max_m" in row else "")
        )
    return out
