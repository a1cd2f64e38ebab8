"""`roadseg summary` and roadseg_model.summary: parameter totals, MACs against an independent conv count."""

from __future__ import annotations

import re

import pytest
import torch
from click.testing import CliRunner
from roadseg_cli.roadseg_main import main
from roadseg_model.model import build_model, get_config
from roadseg_model.summary import count_macs, summarize
from torch import nn

SMALL = "hrnet_w18_small_v2"


def conv_linear_macs(module: nn.Module, run) -> int:
    """MACs of every Conv2d / Linear call in ``run()``, counted with forward hooks: out elements x fan-in."""
    total = 0

    def hook(m, inputs, output):
        nonlocal total
        if isinstance(m, nn.Conv2d):
            total += output.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]
        else:
            total += output.numel() * m.in_features

    handles = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in handles:
            h.remove()
    return total


@pytest.mark.parametrize("config", ["paper-fusion-sd-n", "paper-lidar-s", "paper-fusion-s"])
def test_cli_last_line_is_the_total_parameter_count(config):
    result = CliRunner().invoke(
        main, ["summary", "--config", config, "--backbone", SMALL, "--height", "64", "--width", "128"]
    )
    assert result.exit_code == 0, result.output
    last = result.output.rstrip("\n").splitlines()[-1]
    assert re.fullmatch(r"total parameters: \d+", last)
    model = build_model(get_config(config, backbone=SMALL))
    assert int(last.split(": ")[1]) == sum(p.numel() for p in model.parameters())
    assert "backbone" in result.output and "head S" in result.output and "multiply-accumulates" in result.output


def test_parts_add_up_and_shared_backbone_counts_once():
    cfg = get_config("paper-fusion-sd", backbone=SMALL, shared_backbone=True)
    s = summarize(cfg, 64, 128)
    model = build_model(cfg)
    assert s.total_parameters == sum(p.numel() for p in model.parameters())
    assert sum(p.parameters for p in s.parts) == s.total_parameters
    assert [p.name for p in s.parts][0] == "backbone (shared rgb+lidar)"


def test_macs_match_an_independent_count_of_the_real_forward():
    torch.manual_seed(0)
    cfg = get_config("paper-fusion-sd-n", backbone=SMALL)
    s = summarize(cfg, 32, 64)  # counted on the meta device
    model = build_model(cfg).eval()
    x = torch.randn(1, 3, 32, 64)
    assert s.total_macs == conv_linear_macs(model, lambda: model(x, x))
    by_path = {p.module_path: p.macs for p in s.parts}
    bb = model.backbones["rgb"]
    assert by_path["encoder.backbones.rgb"] == conv_linear_macs(bb, lambda: bb(x))
    assert by_path["encoder.backbones.lidar"] == by_path["encoder.backbones.rgb"]
    assert sum(p.macs for p in s.parts) == s.total_macs
    per_module = count_macs(model, 32, 64)
    assert per_module["encoder.backbones.rgb.conv1"] == 64 * 3 * 9 * 16 * 32  # by hand: 3->64, 3x3, at 16x32
    assert per_module["encoder.backbones.rgb.conv2"] == 64 * 64 * 9 * 8 * 16


def test_summary_on_meta_equals_summary_on_cpu():
    cfg = get_config("paper-rgb-sd", backbone=SMALL)
    a, b = summarize(cfg, 32, 64), summarize(cfg, 32, 64, on_meta=False)
    assert [(p.name, p.parameters, p.macs) for p in a.parts] == [(p.name, p.parameters, p.macs) for p in b.parts]


def test_w32_paper_size_summary_is_cheap_and_counts_the_stated_backbone():
    s = summarize(get_config("paper-rgb-s"), 384, 1280)
    assert s.parts[0].parameters == 29305536
    assert s.lines()[-1] == f"total parameters: {s.total_parameters}"


def test_cli_refuses_bad_sizes_and_names():
    runner = CliRunner()
    r = runner.invoke(main, ["summary", "--config", "paper-rgb-s", "--height", "100"])
    assert r.exit_code == 2 and "not a positive multiple of 32" in r.output
    r = runner.invoke(main, ["summary", "--config", "paper-nope"])
    assert r.exit_code == 2 and "paper-fusion-sd-n" in r.output
    r = runner.invoke(main, ["summary", "--help"])
    assert r.exit_code == 0 and "--backbone" in r.output and "total parameters" in r.output
