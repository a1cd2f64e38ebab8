"""Benchmark of the Cityscapes preprocessing (make bench)."""

from __future__ import annotations

import time
from pathlib import Path

from adi_prep.cache.cityscapes import CityPrepConfig, compute_city_frame
from adi_prep.readers.cityscapes import CityscapesDataset


def bench_cityscapes(quick: bool) -> dict:
    """Seconds per frame of the Cityscapes pipeline at half and full resolution, with per-stage medians.

    The frame is a synthetic Cityscapes-format frame (adi_prep.synth.cityscapes) at the real 1024 x 2048 size
    (quick: 512 x 1024, processed at its full size, i.e. the pixel count of the real set at half resolution).
    """
    import shutil
    import statistics
    import tempfile

    from adi_prep.synth.cityscapes import CitySynthConfig, synth_cityscapes  # benchmark input only

    tmp = Path(tempfile.mkdtemp(prefix="bench_city_"))
    try:
        scale = 0.5 if quick else 1.0
        t0 = time.perf_counter()
        root = synth_cityscapes(tmp, CitySynthConfig(frames=1, scale=scale, cities={"val": ("benchcity",)}))
        synth_s = time.perf_counter() - t0
        frame = CityscapesDataset(root, "val")[0]
        out: dict = {"frame_size": list(frame.image().shape[:2]), "synth_frame_s": synth_s}
        for res in ("full",) if quick else ("half", "full"):
            runs = []
            for _ in range(1 if quick else 3):
                t = time.perf_counter()
                c = time.process_time()
                rec = compute_city_frame(frame, CityPrepConfig(resolution=res))
                runs.append((time.perf_counter() - t, time.process_time() - c, rec.timings))
            key = f"{res}_{rec.rgb.shape[0]}x{rec.rgb.shape[1]}"
            out[f"{key}_median_s"] = statistics.median(r[0] for r in runs)
            out[f"{key}_median_cpu_s"] = statistics.median(r[1] for r in runs)
            for stage in runs[0][2]:
                out[f"{key}_{stage}_median_s"] = statistics.median(r[2][stage] for r in runs)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
