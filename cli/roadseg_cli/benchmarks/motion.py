"""Benchmark of the synthetic world's motion model (make bench)."""

from __future__ import annotations

import numpy as np
from adi_prep.synth.motion import simulate_motion


def bench_motion(quick: bool) -> dict:
    """Median wall time of simulate_motion for a 10-minute drive (1 minute when quick), and its record rate."""
    import time

    from adi_prep.synth.layout import LayoutConfig, make_layout

    minutes = 1.0 if quick else 10.0
    n_scans = int(minutes * 600)
    layout = make_layout(LayoutConfig(length_m=minutes * 60.0 * 12.0 + 100.0), seed=0)
    times = []
    for rep in range(3 if quick else 5):
        t0 = time.perf_counter()
        res = simulate_motion(layout, n_scans, seed=rep)
        times.append(time.perf_counter() - t0)
    median = float(np.median(times))
    n_rec = int(res.times_100hz_ns.shape[0])
    return {
        "drive_minutes": minutes,
        "n_scans": n_scans,
        "n_100hz_records": n_rec,
        "median_s": median,
        "min_s": float(np.min(times)),
        "records_per_s": n_rec / median,
    }
