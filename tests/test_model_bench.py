"""roadseg_cli.benchmarks.models: the structure `make bench` reads (figures themselves are measured, not asserted)."""

from __future__ import annotations

import torch
from roadseg_cli.benchmarks.models import bench_models


def test_bench_models_reports_a_median_per_configuration():
    threads = torch.get_num_threads()
    result = bench_models(
        ["paper-rgb-s", "paper-fusion-sd-n"],
        height=32,
        width=64,
        quick=True,
        backbone="hrnet_w18_small_v2",
        threads=[1],
    )
    assert set(result["models"]) == {"paper-rgb-s", "paper-fusion-sd-n"}
    assert all(v > 0 for v in result["models"].values())
    detail = result["details"]["paper-fusion-sd-n"]
    assert detail["fp32"]["1"]["runs"] == 3 and detail["fp32"]["1"]["min_s"] <= detail["fp32"]["1"]["median_s"]
    assert detail["macs"] > result["details"]["paper-rgb-s"]["macs"] > 0
    assert result["device"] == "cpu" and (result["height"], result["width"], result["batch"]) == (32, 64, 1)
    assert torch.get_num_threads() == threads  # restored
