"""fuse_features and FusedBackbone's structure (one or two backbones)."""

from __future__ import annotations

import pytest
import torch
from roadseg_model.fusion import FusedBackbone, fuse_features


def test_fuse_features_by_hand():
    f_rgb = [torch.full((1, 2, 2, 2), 1.0), torch.full((1, 3, 1, 1), -2.0)]
    f_lidar = [torch.full((1, 2, 2, 2), 10.0), torch.full((1, 3, 1, 1), 4.0)]
    out = fuse_features(f_rgb, f_lidar, 0.7)
    assert torch.allclose(out[0], torch.full((1, 2, 2, 2), 8.0))
    assert torch.allclose(out[1], torch.full((1, 3, 1, 1), 0.8))
    with pytest.raises(ValueError, match="feature maps"):
        fuse_features(f_rgb, f_lidar[:1], 0.7)


@pytest.mark.parametrize(
    "inputs,shared,names",
    [
        ("rgb", False, ["rgb"]),
        ("lidar", False, ["lidar"]),
        ("rgb+lidar", False, ["rgb", "lidar"]),
        ("rgb+lidar", True, ["shared"]),
        ("rgb", True, ["rgb"]),
    ],
)
def test_backbones_per_input(inputs, shared, names):
    enc = FusedBackbone("hrnet_w18_small_v2", inputs=inputs, shared=shared)
    assert list(enc.backbones) == names
    assert enc.out_channels == (18, 36, 72, 144)


def test_separate_backbones_have_separate_weights():
    enc = FusedBackbone("hrnet_w18_small_v2", inputs="rgb+lidar")
    assert enc.backbones["rgb"].conv1.weight.data_ptr() != enc.backbones["lidar"].conv1.weight.data_ptr()
    with pytest.raises(ValueError, match="needs an rgb tensor"):
        enc(None, torch.zeros(1, 3, 32, 32))
