"""`roadseg predict --drive`, sequential against streamed, side by side in one run (make bench)."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _predict(ck: Path, drive: str, out: Path, workers: int) -> tuple[float, float, float]:
    """(wall seconds of the frame loop per frame, median preprocessing s, median model s) of one predict run."""
    env = dict(os.environ, OMP_NUM_THREADS="1")  # one core for the model, the other for a preprocessing worker
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "roadseg_cli.roadseg_main",
            "predict",
            "--ckpt",
            str(ck),
            "--drive",
            drive,
            "--out",
            str(out),
            "--prep-workers",
            str(workers),
            "--device",
            "cpu",
        ],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    m = re.search(r"streamed: ([\d.]+) frames/s", res.stdout)
    med = re.search(r"preprocessing \(read, project, ADI\) ([\d.]+) ms, model ([\d.]+) ms", res.stdout)
    if m is None or med is None:
        raise RuntimeError(f"unexpected predict output: {res.stdout[-400:]}")
    return 1.0 / float(m.group(1)), float(med.group(1)) / 1e3, float(med.group(2)) / 1e3


def untrained_checkpoint(path: Path, backbone: str, h: int, w: int) -> Path:
    """A paper-fusion-sd-n checkpoint with random weights (seed 0) whose preprocessing record asks for the
    temporal ADI with ground-truth poses: what the timing benchmarks predict with on synthetic drives."""
    import torch
    from roadseg_model.data import AdiNorm
    from roadseg_model.model import build_model, get_config
    from roadseg_model.training.checkpoint import model_checkpoint, save_atomic

    cfg = get_config("paper-fusion-sd-n", backbone=backbone)
    torch.manual_seed(0)
    conf = {
        "model": cfg.to_dict(),
        "train": {"height": h, "width": w},
        "adi_norm": AdiNorm((0.1,) * 3, (0.2,) * 3).to_dict(),
        "preprocessing": {"adi_mode": "temporal", "pose_source": "groundtruth", "lidar_modality": "adi"},
    }
    return save_atomic(model_checkpoint(build_model(cfg), conf), path)


#: network sizes (multiples of 32) the streamed benchmark may choose, largest first
NETWORK_SIZES = ((128, 384), (96, 320), (96, 256), (64, 256), (64, 192), (64, 128), (32, 128))
MAX_STAGE_RATIO = 3.0


def _balanced_size(size: tuple[int, int], t_prep: float, t_model: float) -> tuple[int, int]:
    """``size`` when the stages are within MAX_STAGE_RATIO, else the listed size whose pixel count is nearest
    (in log scale) to the one that makes t_model equal to t_prep."""
    ratio = max(t_prep, t_model) / max(min(t_prep, t_model), 1e-9)
    if ratio <= MAX_STAGE_RATIO:
        return size
    want = size[0] * size[1] * t_prep / max(t_model, 1e-9)
    return min(NETWORK_SIZES, key=lambda hw: abs(math.log(hw[0] * hw[1] / want)))


def bench_streamed(quick: bool) -> dict[str, Any]:
    """Per-frame time of the sequential and the streamed (1 worker) paths on a synthetic KITTI-size drive.

    hidden_fraction = (t_seq - t_stream) / min(t_prep, t_model): the share of the shorter stage the overlap
    hides. The model (paper-fusion-sd-n, HRNet-W18-Small-v2) is sized so that both stages take a similar time
    (within ``MAX_STAGE_RATIO`` of each other): it starts at 64x256 (quick) / 96x320 (full) and, where the
    sequential run measures the stages further apart, steps through ``NETWORK_SIZES`` to the size whose pixel
    count the measured ratio asks for (the model's time grows with its pixels, the preprocessing's does not).
    """

    frames = 8 if quick else 30
    h, w = (64, 256) if quick else (96, 320)
    with tempfile.TemporaryDirectory(prefix="bench_stream_") as tmp:
        t = Path(tmp)
        synth = subprocess.run(
            [
                sys.executable,
                "-m",
                "roadseg_cli.adi_prep_main",
                "synth",
                "--out",
                str(t / "s"),
                "--frames",
                str(frames),
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        drive = synth.stdout.strip().splitlines()[-1]
        t0 = time.perf_counter()
        for attempt in range(3):
            ck = untrained_checkpoint(t / f"m{attempt}.pt", "hrnet_w18_small_v2", h, w)
            t_seq, t_prep, t_model = _predict(ck, drive, t / f"seq{attempt}", 0)
            size = _balanced_size((h, w), t_prep, t_model)
            if size == (h, w):
                break
            h, w = size
        t_stream, _, _ = _predict(ck, drive, t / "stream", 1)
        wall = time.perf_counter() - t0
    shorter = min(t_prep, t_model)
    return {
        "frames": frames,
        "network_size": [h, w],
        "t_prep_s": t_prep,
        "t_model_s": t_model,
        "t_seq_s": t_seq,
        "t_stream_s": t_stream,
        "streamed_frames_per_s": 1.0 / t_stream,
        "sequential_frames_per_s": 1.0 / t_seq,
        "speedup": t_seq / t_stream,
        "hidden_fraction": (t_seq - t_stream) / shorter if shorter > 0 else float("nan"),
        "stage_ratio": max(t_prep, t_model) / shorter if shorter > 0 else float("nan"),
        "wall_s": wall,
    }
