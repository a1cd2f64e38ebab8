"""`roadseg export`: the ExportedProgram (default) and TorchScript round trips equal the original model, the
ExportedProgram loads without the project's code; ONNX gives a clear message without onnx."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch
from click.testing import CliRunner
from roadseg_cli.roadseg_main import main as roadseg
from roadseg_model.data import AdiNorm
from roadseg_model.export import ExportError, FinalOutputs, export_model
from roadseg_model.model import build_model, get_config
from roadseg_model.training.checkpoint import model_checkpoint, save_atomic

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    cfg = get_config("paper-rgb-sd", backbone="hrnet_w18_small_v2")
    torch.manual_seed(0)
    conf = {
        "model": cfg.to_dict(),
        "train": {"height": 32, "width": 64},
        "adi_norm": AdiNorm((0.1,) * 3, (0.2,) * 3).to_dict(),
    }
    return save_atomic(model_checkpoint(build_model(cfg), conf), d / "m.pt")


_LOAD_WITHOUT_PROJECT = """
import importlib.abc, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("roadseg_model", "adi_prep", "roadseg_cli", "input_guard"):
            raise ImportError("the project is not to be imported: " + name)
sys.meta_path.insert(0, Block())
import torch
torch.set_num_threads(1)  # the test process's setting (conftest one_torch_thread): the same reduction order
extra = {"roadseg.json": ""}
ep = torch.export.load(sys.argv[1], extra_files=extra)
rgb = torch.load(sys.argv[2], weights_only=True)
with torch.no_grad():
    s, d = ep.module()(rgb)
torch.save({"S": s, "D": d, "meta": json.loads(extra["roadseg.json"])}, sys.argv[3])
"""


@pytest.mark.filterwarnings("error::DeprecationWarning")
def test_exported_program_round_trip_without_the_project(ckpt, tmp_path):
    """The default export: an ExportedProgram that a bare torch process (the project's packages blocked) loads
    and runs to the checkpoint's road probabilities within 1e-5, with no deprecation warning on the way."""
    import subprocess
    import sys

    out = tmp_path / "m.pt2"
    r = CliRunner().invoke(roadseg, ["export", "--ckpt", str(ckpt), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("exported model written") and "outputs S, D" in r.output
    cfg = get_config("paper-rgb-sd", backbone="hrnet_w18_small_v2")
    model = build_model(cfg)
    model.load_state_dict(torch.load(ckpt, weights_only=True)["model"])
    model.eval()
    rgb = torch.randn(1, 3, 32, 64, generator=torch.Generator().manual_seed(11))
    torch.save(rgb, tmp_path / "in.pt")
    res = subprocess.run(
        [sys.executable, "-c", _LOAD_WITHOUT_PROJECT, str(out), str(tmp_path / "in.pt"), str(tmp_path / "o.pt")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    got = torch.load(tmp_path / "o.pt", weights_only=True)
    assert got["meta"]["inputs"] == ["rgb"] and got["meta"]["outputs"] == ["S", "D"] and got["meta"]["width"] == 64
    with torch.no_grad():
        ref = model(rgb, None)["final"]
    prob = torch.softmax(got["S"], dim=1)[:, 1]
    assert float((prob - torch.softmax(ref["S"], dim=1)[:, 1]).abs().max()) <= 1e-5
    assert float((got["D"] - ref["D"]).abs().max()) <= 1e-4


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit is deprecated: the format exists on request
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")  # the input checks trace as constants (known)
def test_torchscript_round_trip(ckpt, tmp_path):
    out = tmp_path / "m.ts"
    r = CliRunner().invoke(roadseg, ["export", "--ckpt", str(ckpt), "--format", "torchscript", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "max abs diff" in r.output and "outputs S, D" in r.output
    extra = {"roadseg.json": ""}
    ts = torch.jit.load(str(out), _extra_files=extra)
    meta = json.loads(extra["roadseg.json"])
    assert meta["inputs"] == ["rgb"] and meta["outputs"] == ["S", "D"] and meta["height"] == 32
    # an independent sample, through the original model and the exported one
    cfg = get_config("paper-rgb-sd", backbone="hrnet_w18_small_v2")
    model = build_model(cfg)
    model.load_state_dict(torch.load(ckpt, weights_only=True)["model"])
    model.eval()
    g = torch.Generator().manual_seed(7)
    rgb = torch.randn(1, 3, 32, 64, generator=g)
    with torch.no_grad():
        ref = model(rgb, None)["final"]
        s, d = ts(rgb)
    assert s.shape == (1, 2, 32, 64) and d.shape == (1, 1, 32, 64)
    assert float((s - ref["S"]).abs().max()) <= 1e-4 and float((d - ref["D"]).abs().max()) <= 1e-4


class TinyNet(torch.nn.Module):
    """A one-conv stand-in with the RoadSegNet output layout (fast to trace)."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 2, 3, padding=1)

    def forward(self, rgb, lidar):
        return {"final": {"S": self.conv(rgb)}, "initial": {}}


@pytest.mark.parametrize("fmt", ["exported", "torchscript"])
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_export_refuses_a_wrong_model(tmp_path, fmt):
    cfg = get_config("paper-rgb-s", backbone="hrnet_w18_small_v2")
    model = TinyNet().eval()
    rep = export_model(model, cfg, tmp_path / "ok.ts", fmt=fmt, height=64, width=128)
    assert rep.max_abs_diff <= 1e-6 and (tmp_path / "ok.ts").is_file()

    class Noisy(FinalOutputs):  # eager output differs from the traced one: the check must catch it
        calls = 0

        def forward(self, *inputs):
            Noisy.calls += 1
            out = super().forward(*inputs)
            return tuple(o + Noisy.calls for o in out)

    import roadseg_model.export as ex

    orig = ex.FinalOutputs
    ex.FinalOutputs = Noisy
    try:
        with pytest.raises(ExportError, match="differs from the original"):
            export_model(model, cfg, tmp_path / "bad.ts", fmt=fmt, height=64, width=128)
    finally:
        ex.FinalOutputs = orig
    assert not (tmp_path / "bad.ts").exists() and not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ExportError, match="multiples of 32"):
        export_model(model, cfg, tmp_path / "x.ts", height=60, width=128)


@pytest.mark.skipif(importlib.util.find_spec("onnx") is not None, reason="onnx is installed")
def test_onnx_without_the_package_gives_a_clear_message(ckpt, tmp_path):
    r = CliRunner().invoke(
        roadseg, ["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(tmp_path / "m.onnx")]
    )
    assert r.exit_code == 1 and "needs the 'onnx' package" in r.output and "Traceback" not in r.output
