"""Inference fast paths give the fp32 eager model's outputs (roadseg_model.fast_inference)."""

from __future__ import annotations

import pytest
import torch
from roadseg_model.fast_inference import ENGINES, bf16_supported, compare_outputs, fold_batchnorm, make_engine
from roadseg_model.model import build_model, get_config
from torch import nn


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    m = build_model(get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2"))
    # non-trivial BN statistics, as after training (fresh BNs are the identity and would hide a wrong fold)
    m.train()
    with torch.no_grad():
        for _ in range(3):
            m(torch.randn(2, 3, 64, 128), torch.randn(2, 3, 64, 128))
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            with torch.no_grad():
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.2, 0.2)
    return m.eval()


def test_bn_folding_by_hand_on_one_conv():
    torch.manual_seed(1)
    seq = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4)).eval()
    seq[1].running_mean.uniform_(-1, 1)
    seq[1].running_var.uniform_(0.5, 2.0)
    seq[1].weight.data.uniform_(0.5, 1.5)
    seq[1].bias.data.uniform_(-1, 1)
    folded, n = fold_batchnorm(seq)
    assert n == 1 and isinstance(folded[1], nn.Identity)
    # by hand: w' = w * g / sqrt(v + eps), b' = beta - mean * g / sqrt(v + eps)
    bn = seq[1]
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    assert torch.allclose(folded[0].weight, seq[0].weight * s[:, None, None, None])
    assert torch.allclose(folded[0].bias, bn.bias - bn.running_mean * s)
    x = torch.randn(2, 3, 8, 8)
    assert torch.allclose(folded(x), seq(x), atol=1e-5)


def test_every_bn_of_the_model_is_folded_and_the_outputs_agree(model):
    folded, n = fold_batchnorm(model)
    assert n > 100
    assert not [m for m in folded.modules() if isinstance(m, nn.BatchNorm2d)]
    x, y = torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128)
    ref = make_engine(model, "eager").run(x, y)
    for name in ("folded", "channels_last"):
        got = make_engine(model, name).run(x, y)
        cmp = compare_outputs(ref, got)
        assert cmp["max_abs_prob_diff"] < 1e-4, (name, cmp)
        assert cmp["threshold_agreement"] > 0.999, (name, cmp)
        # the depth head is unnormalised (|D| up to ~300 here): a float32 reordering (folded weights, channels-last
        # kernels) moves it by ~1e-5 of its scale, which depends on the CPU's kernels (an AMD EPYC: 2.4e-3 at
        # |D| 272, 9e-6 of it, over the absolute 1e-3 this test had); a wrong fold moves it by whole units
        scale = float(ref["D"].abs().max())
        assert float((got["D"] - ref["D"]).abs().max()) <= 5e-5 * scale, name


def test_bf16_is_close_where_supported(model):
    if not bf16_supported("cpu"):
        with pytest.raises(ValueError, match="bf16"):
            make_engine(model, "bf16")
        return
    x, y = torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128)
    cmp = compare_outputs(make_engine(model, "eager").run(x, y), make_engine(model, "bf16").run(x, y))
    assert cmp["max_abs_prob_diff"] < 0.1 and cmp["threshold_agreement"] > 0.98, cmp


def test_unknown_engine_is_refused(model):
    with pytest.raises(ValueError, match="engine must be one of"):
        make_engine(model, "tensorrt")
    assert "compiled" in ENGINES
