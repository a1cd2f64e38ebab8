"""The decoded training cache (roadseg_model.data.decoded): raw items read from it are those of the LZF cache bit
for bit (a training run through it: tests/test_data_loader.py), and it is used only while its source
is unchanged (stale: rebuilt; made from another cache: refused naming both; damaged: rebuilt), written atomically
(an interruption leaves nothing), with its size said before writing."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from roadseg_cli.roadseg_main import main as roadseg_main
from roadseg_model._testing.toy_cache import toy_frames, write_cache
from roadseg_model.data import AdiNorm, CacheDataset, DataError
from roadseg_model.data import decoded as dec
from torch.utils.data import DataLoader

NORM = AdiNorm((0.3, -0.1, 0.05), (1.7, 0.9, 2.3))

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    """Two caches of different array sizes; in the first, frame 1 is smaller than its arrays (stored top-left),
    the second has no depth (a target the loader fills as unknown)."""
    d = tmp_path_factory.mktemp("decoded")
    a = write_cache(d / "a.h5", toy_frames(3, 45, 110, seed=1))
    with h5py.File(a, "a") as f:
        f["image_size"][1] = (37, 101)
    b = write_cache(d / "b.h5", toy_frames(2, 30, 70, seed=2))
    with h5py.File(b, "a") as f:
        del f["depth"]
    return a, b


def _bits(t: torch.Tensor) -> torch.Tensor:
    """A tensor's bytes (NaN payloads and signed zeros compared too)."""
    return t if t.dtype == torch.bool else t.contiguous().view(torch.uint8)


def _same_raw(x: dict, y: dict) -> None:
    assert x.keys() == y.keys()
    for k in x:
        assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
        assert torch.equal(_bits(x[k]), _bits(y[k])), k


@pytest.mark.parametrize("modality", ["rgb+lidar", "lidar", "rgb"])
def test_raw_items_from_the_decoded_cache_are_the_lzf_caches_bit_for_bit(caches, tmp_path, modality):
    folders = dec.ensure_decoded(list(caches), tmp_path, say=lambda _m: None)
    kw = {"size": (32, 96), "flip": True, "modality": modality, "adi_norm": NORM, "seed": 4, "raw": True}
    lzf, fast = CacheDataset(list(caches), **kw), CacheDataset(list(caches), decoded=folders, **kw)
    for epoch in (0, 1):
        lzf.set_epoch(epoch)
        fast.set_epoch(epoch)
        for i in range(len(lzf)):
            _same_raw(lzf[i]["raw"], fast[i]["raw"])
    # through DataLoader workers (each maps the arrays itself) as well
    a, b = (next(iter(DataLoader(ds, batch_size=5, num_workers=2))) for ds in (lzf, fast))
    _same_raw(a["raw"], b["raw"])
    assert fast[1]["raw"]["label"].shape == (45, 110) and not fast[3]["raw"]["depth"].any()


def _status(folder, cache):
    with h5py.File(cache) as f:
        return dec.check_decoded(folder, dec.source_stamp(cache, f), dec.array_specs(f))


def test_its_size_is_the_estimate_and_a_changed_source_makes_it_stale_then_rebuilt(caches, tmp_path):
    src = tmp_path / "a.h5"
    src.write_bytes(caches[0].read_bytes())
    said = []
    (folder,) = dec.ensure_decoded([src], tmp_path / "d", say=said.append)
    with h5py.File(src) as f:
        need = dec.estimate_bytes(dec.array_specs(f))
    # 3 frames of 45 x 110: rgb 3 B, adi 6 B, adi_valid 3 B, label 1 B, depth 2 B, normals 6 B, normals_valid 1 B
    assert need == 3 * 45 * 110 * 22 + 7 * 128
    assert sum(p.stat().st_size for p in folder.glob("*.npy")) == need
    assert any(f"{need / 1e9:.2f} GB" in m for m in said)
    assert _status(folder, src)[0] == "fresh"
    with h5py.File(src, "a") as f:  # the source rewritten: another label in frame 2
        lab = f["label"][2]
        f["label"][2] = np.where(lab == 1, 0, 1).astype(np.uint8)
    status, why = _status(folder, src)
    assert status == "stale" and str(src.resolve()) in why and str(folder) in why
    with pytest.raises(DataError, match="stale.*decode-cache"):
        CacheDataset([src], size=(32, 64), adi_norm=NORM, raw=True, decoded=[folder])
    said.clear()
    dec.ensure_decoded([src], tmp_path / "d", say=said.append)
    assert any("rebuilding" in m for m in said) and _status(folder, src)[0] == "fresh"
    with h5py.File(src) as f:
        assert np.array_equal(np.load(folder / "label.npy")[2], f["label"][2])


def test_one_made_from_another_cache_is_refused_naming_both(caches, tmp_path):
    other = tmp_path / "x" / "a.h5"
    other.parent.mkdir()
    write_cache(other, toy_frames(3, 45, 110, seed=9))
    dec.ensure_decoded([other], tmp_path / "d", say=lambda _m: None)
    with pytest.raises(DataError) as exc:
        dec.ensure_decoded([caches[0]], tmp_path / "d", say=lambda _m: None)
    msg = str(exc.value)
    assert str(other.resolve()) in msg and str(caches[0].resolve()) in msg and "another decoded folder" in msg
    with pytest.raises(DataError, match="same file name"):
        dec.ensure_decoded([caches[0], other], tmp_path / "e", say=lambda _m: None)


def test_a_damaged_one_is_found_and_rebuilt(caches, tmp_path):
    (folder,) = dec.ensure_decoded([caches[0]], tmp_path, say=lambda _m: None)
    npy = folder / "normals.npy"
    npy.write_bytes(npy.read_bytes()[:-10])
    status, why = _status(folder, caches[0])
    assert status == "damaged" and "normals.npy" in why and "truncated" in why
    dec.ensure_decoded([caches[0]], tmp_path, say=lambda _m: None)
    assert _status(folder, caches[0])[0] == "fresh"


def test_an_interrupted_build_leaves_no_folder_and_a_killed_ones_leftovers_are_removed(caches, tmp_path):
    class Stop:
        def __init__(self, label, total):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def update(self, n, info=""):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dec.ensure_decoded([caches[0]], tmp_path, progress=Stop, say=lambda _m: None)
    assert list(tmp_path.iterdir()) == []
    # a partial build of a process that no longer runs (a kill -9) is removed by the next build
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    left = tmp_path / f".a.decoded.{gone.pid}.partial"
    left.mkdir()
    (left / "adi.npy").write_bytes(b"x")
    dec.ensure_decoded([caches[0]], tmp_path, say=lambda _m: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.decoded"]


def test_a_build_that_does_not_fit_on_the_disk_is_refused_before_writing(caches, tmp_path, monkeypatch):
    monkeypatch.setattr(dec.shutil, "disk_usage", lambda _p: _Usage(1000))
    with pytest.raises(DataError, match=r"GB needed for the decoded cache, 0.00 GB free"):
        dec.ensure_decoded([caches[0]], tmp_path / "d", say=lambda _m: None)
    assert not (tmp_path / "d" / "a.decoded").exists()


class _Usage:
    def __init__(self, free: int) -> None:
        self.free = free


def test_decode_cache_command_builds_then_keeps_an_up_to_date_one(caches, tmp_path):
    out = tmp_path / "dec"
    res = CliRunner().invoke(roadseg_main, ["decode-cache", str(caches[0]), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "uncompressed" in res.output and "done: 1 decoded cache(s)" in res.output
    header = json.loads((out / "a.decoded" / dec.HEADER_NAME).read_text())
    assert header["source"]["path"] == str(caches[0].resolve()) and header["arrays"]["adi"]["shape"] == [3, 45, 110, 3]
    res = CliRunner().invoke(roadseg_main, ["decode-cache", str(caches[0]), "--out", str(out), "--quiet"])
    assert res.exit_code == 0 and "up to date" in res.output
    res = CliRunner().invoke(roadseg_main, ["decode-cache", str(tmp_path / "none.h5"), "--out", str(out)])
    assert res.exit_code != 0 and "none.h5: cache file not found" in res.output and "Traceback" not in res.output


def test_train_refuses_a_decoded_folder_that_is_a_file(caches, tmp_path):
    bad = tmp_path / "decoded"
    bad.write_text("")
    args = ["train", "--train", str(caches[0]), "--val", str(caches[1]), "--config", "paper-fusion-sd-n"]
    res = CliRunner().invoke(roadseg_main, [*args, "--out", str(tmp_path / "run"), "--decoded", str(bad)])
    assert res.exit_code != 0 and "'--decoded'" in res.output and "is a file" in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "run").exists()
