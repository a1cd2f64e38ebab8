"""Two CPU processes on gloo under torchrun: the same `roadseg train` command trains with DDP, rank 0 writes."""

from __future__ import annotations

import os
import subprocess
import sys

from roadseg_model._testing.toy_cache import toy_frames, write_cache
from roadseg_model.training.checkpoint import load_checkpoint


def test_torchrun_two_processes_gloo(tmp_path):
    tr = write_cache(tmp_path / "train.h5", toy_frames(8, 32, 64, seed=0))
    va = write_cache(tmp_path / "val.h5", toy_frames(2, 32, 64, seed=1))
    run = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "roadseg_cli.roadseg_main",
        "train",
        "--train",
        str(tr),
        "--val",
        str(va),
        "--config",
        "paper-rgb-s",
        "--backbone",
        "hrnet_w18_small_v2",
        "--epochs",
        "1",
        "--batch-size",
        "2",
        "--height",
        "32",
        "--width",
        "64",
        "--workers",
        "0",
        "--device",
        "cpu",
        "--quiet",
        "--out",
        str(run),
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "2 process(es) on cpu" in p.stdout + p.stderr
    ck = load_checkpoint(run / "last.pt")
    # 8 frames over 2 ranks, batch 2 per rank: 2 steps per epoch (not 4 as in one process)
    assert ck["global_step"] == 2 and ck["config"]["world_size"] == 2
    assert not any(k.startswith("module.") for k in ck["model"])
    assert (run / "metrics.csv").read_text().count("\n") == 2
