"""load_pretrained with checkpoints fabricated from the official key lists (random tensors of the listed shapes)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from roadseg_model.backbone import build_hrnet
from roadseg_model.model import PretrainedLoadError, build_model, get_config, load_pretrained
from test_backbone import is_head, read_key_file


def fabricate(key_file: Path, seed: int = 0, drop_num_batches_tracked: bool = False) -> dict[str, torch.Tensor]:
    """A state dict with every listed key (head included), random values of the listed shapes."""
    _, keys = read_key_file(key_file)
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, shape in keys.items():
        if name.endswith("num_batches_tracked"):
            if not drop_num_batches_tracked:
                sd[name] = torch.tensor(7, dtype=torch.long)
        elif name.endswith("running_var"):
            sd[name] = torch.rand(shape, generator=g) + 0.5
        else:
            sd[name] = torch.randn(shape, generator=g)
    return sd


@pytest.fixture(scope="module")
def keys_dir(shared_dir: Path) -> Path:
    return shared_dir / "docs" / "hrnet_keys"


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory, keys_dir) -> tuple[Path, dict[str, torch.Tensor]]:
    """hrnet_w18_small_model_v2.pth look-alike saved as {'state_dict': {'module.' + key: ...}} (DataParallel)."""
    sd = fabricate(keys_dir / "hrnet_w18_small_v2.txt")
    path = tmp_path_factory.mktemp("ckpt") / "hrnet_w18_small_model_v2.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in sd.items()}}, path)
    return path, sd


def test_fabricated_checkpoint_loads_with_only_head_keys_left_over(small_ckpt, keys_dir):
    path, sd = small_ckpt
    backbone = build_hrnet("hrnet_w18_small_v2")
    report = load_pretrained(backbone, path)
    assert report.ok and report.missing == [] and report.unexpected == []
    (b,) = report.backbones
    n_head = sum(1 for k in sd if is_head(k))
    assert n_head == 126  # "head entries: 126" in the key file header
    assert b.head_keys_ignored == n_head
    assert b.loaded == len(sd) - n_head == 864
    own = backbone.state_dict()
    for key in (
        "conv1.weight",
        "layer1.0.downsample.1.running_var",
        "stage4.1.fuse_layers.3.2.0.0.weight",
        "transition3.3.0.1.bias",
    ):
        assert torch.equal(own[key], sd[key]), key
    assert report.path == str(path) and "ignored 126 classification-head keys, 0 missing" in str(report)


def test_bare_state_dict_without_num_batches_tracked_loads(tmp_path, keys_dir):
    sd = fabricate(keys_dir / "hrnet_w32.txt", seed=1, drop_num_batches_tracked=True)
    path = tmp_path / "hrnetv2_w32_imagenet_pretrained.pth"
    torch.save(sd, path)
    backbone = build_hrnet("hrnet_w32")
    report = load_pretrained(backbone, path)
    assert report.ok
    assert torch.equal(
        backbone.state_dict()["stage4.2.branches.3.3.conv2.weight"], sd["stage4.2.branches.3.3.conv2.weight"]
    )


def test_fusion_model_loads_both_backbones_or_one(small_ckpt):
    path, sd = small_ckpt
    model = build_model(get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2"))
    before_rgb = model.backbones["rgb"].conv1.weight.clone()
    report = load_pretrained(model, path, which="lidar")
    assert [b.target for b in report.backbones] == ["lidar"]
    assert torch.equal(model.backbones["lidar"].conv1.weight, sd["conv1.weight"])  # 3-channel stem reused for ADI
    assert torch.equal(model.backbones["rgb"].conv1.weight, before_rgb)
    report = load_pretrained(model, path, which="both")
    assert [b.target for b in report.backbones] == ["rgb", "lidar"] and report.ok
    assert torch.equal(model.backbones["rgb"].conv1.weight, sd["conv1.weight"])


def test_which_must_exist_in_the_model(small_ckpt):
    path, _ = small_ckpt
    model = build_model(get_config("paper-lidar-s", backbone="hrnet_w18_small_v2"))
    with pytest.raises(ValueError, match="none for which='rgb'"):
        load_pretrained(model, path, which="rgb")
    assert [b.target for b in load_pretrained(model, path).backbones] == ["lidar"]
    with pytest.raises(ValueError, match="which must be"):
        load_pretrained(model, path, which="depth")


def test_missing_and_unexpected_backbone_keys_are_reported(tmp_path, keys_dir):
    sd = fabricate(keys_dir / "hrnet_w18_small_v2.txt")
    del sd["stage3.2.branches.1.0.conv2.weight"]
    sd["stage5.0.weight"] = torch.zeros(3)
    path = tmp_path / "broken.pth"
    torch.save(sd, path)
    with pytest.raises(PretrainedLoadError) as err:
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and "stage3.2.branches.1.0.conv2.weight" in msg and "stage5.0.weight" in msg
    report = load_pretrained(build_hrnet("hrnet_w18_small_v2"), path, strict=False)
    assert report.missing == ["hrnet_w18_small_v2:stage3.2.branches.1.0.conv2.weight"]
    assert report.unexpected == ["hrnet_w18_small_v2:stage5.0.weight"]
    assert not report.ok


def test_checkpoint_of_another_backbone_is_refused(tmp_path, keys_dir):
    path = tmp_path / "w32.pth"
    torch.save(fabricate(keys_dir / "hrnet_w32.txt"), path)
    with pytest.raises(PretrainedLoadError, match="another backbone"):
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), path)


def test_unreadable_files_name_the_path(tmp_path):
    with pytest.raises(PretrainedLoadError, match="no such checkpoint file"):
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), tmp_path / "absent.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(PretrainedLoadError, match=str(junk)):
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), junk)
    listy = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], listy)
    with pytest.raises(PretrainedLoadError, match="expected a state dict"):
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), listy)


def test_safetensors_checkpoint_loads_the_same_weights_as_the_pth(tmp_path, keys_dir, small_ckpt):
    """timm's model.safetensors (same names and shapes): read without pickle, the same weights as the .pth."""
    from safetensors.torch import save_file

    _, sd = small_ckpt
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    a, b = build_hrnet("hrnet_w18_small_v2"), build_hrnet("hrnet_w18_small_v2")
    rep = load_pretrained(a, path)
    assert rep.ok, rep
    load_pretrained(b, small_ckpt[0])
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(PretrainedLoadError, match="bad.safetensors"):
        load_pretrained(build_hrnet("hrnet_w18_small_v2"), bad)
