"""The training input pipeline: raw items (stored dtypes, native size) prepared as a batch give the per-item path's
tensors bit for bit (the oracle: tests/cache_item_reference.py, revision 21c6a31's code), and a training run on
them, read from the LZF chunks or from the decoded cache, has the same loss curve and weights as one fed by the
per-item path."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from cache_item_reference import normalise_adi, normalise_rgb, reference_item, resize_nearest, resize_rgb
from roadseg_model._testing.toy_cache import toy_frames, write_cache
from roadseg_model.data import AdiNorm, CacheDataset
from roadseg_model.data.batch import vector_norm3
from roadseg_model.data.cache_dataset import frame_inputs
from roadseg_model.model import get_config
from roadseg_model.training import loop
from roadseg_model.training.loop import TrainConfig, train
from torch.utils.data import DataLoader, default_collate

NORM = AdiNorm((0.3, -0.1, 0.05), (1.7, 0.9, 2.3))

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


def _varied(n: int, h: int, w: int, seed: int) -> list[dict]:
    """Toy frames whose ADI, depth and normals take arbitrary float16 values: zeros, negatives, tiny and huge
    numbers, normals of any length (unit, below 1e-6, zero) and random valid masks."""
    rng = np.random.default_rng(seed)
    frames = toy_frames(n, h, w, seed=seed)
    for fr in frames:
        adi = rng.normal(0, 3, (h, w, 3)) * (rng.random((h, w, 3)) < 0.6)
        adi[rng.random((h, w, 3)) < 0.01] = 6e4  # near float16's largest
        fr["adi"] = adi.astype(np.float16)
        fr["adi_valid"] = rng.random((h, w, 3)) < 0.5
        d = rng.exponential(20, (h, w))
        d[rng.random((h, w)) < 0.3] = 0
        d[rng.random((h, w)) < 0.05] = -1
        fr["depth"] = d.astype(np.float16)
        nrm = rng.normal(0, 1, (h, w, 3)) * rng.choice([1.0, 1e-7, 0.0, 3.0], (h, w, 1), p=[0.7, 0.1, 0.1, 0.1])
        fr["normals"] = nrm.astype(np.float16)
        fr["normals_valid"] = rng.random((h, w)) < 0.7
    return frames


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    """Two caches of different array sizes; in the first, frame 1 is smaller than its arrays (stored top-left)."""
    d = tmp_path_factory.mktemp("loader")
    a = write_cache(d / "a.h5", _varied(3, 45, 110, seed=1))
    with h5py.File(a, "a") as f:
        f["image_size"][1] = (37, 101)
    b = write_cache(d / "b.h5", _varied(2, 30, 70, seed=2))
    return a, b


def _assert_same_bits(got: dict, ref: dict) -> None:
    for k, v in ref.items():
        g = got[k]
        assert g.dtype == v.dtype and g.shape == v.shape and g.is_contiguous(), k
        assert np.array_equal(g.numpy().view(np.uint8), v.numpy().view(np.uint8)), k  # bits, NaN included


def _reference(ds: CacheDataset, i: int) -> dict:
    return reference_item(
        ds.paths[ds.items[i][0]],
        ds.items[i][1],
        ds.native_sizes[i],
        ds.size,
        ds.flipped(i),
        ds.modality,
        NORM.mean,
        NORM.std,
    )


@pytest.mark.parametrize("size", [(32, 64), (64, 128), (32, 96)])  # shrinking, growing, mixed
@pytest.mark.parametrize("modality", ["rgb+lidar", "lidar", "rgb"])
def test_raw_batches_prepared_on_the_device_equal_the_per_item_path_bit_for_bit(caches, size, modality):
    ds = CacheDataset(list(caches), size=size, flip=True, modality=modality, adi_norm=NORM, seed=4, raw=True)
    assert ds.stored_shape == (45, 110)
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        batch = ds.prepare_batch(default_collate([ds[i] for i in range(len(ds))]))
        assert batch["index"].tolist() == list(range(len(ds)))
        assert batch["orig_size"][1].tolist() == [37, 101] and batch["orig_size"][3].tolist() == [30, 70]
        for i in range(len(ds)):
            _assert_same_bits({k: v[i] for k, v in batch.items() if torch.is_tensor(v)}, _reference(ds, i))
    assert any(ds.flipped(i) for i in range(len(ds))) and not all(ds.flipped(i) for i in range(len(ds)))


def test_raw_items_hold_the_stored_arrays_and_workers_collate_them(caches):
    ds = CacheDataset(list(caches), size=(32, 64), flip=False, adi_norm=NORM, raw=True)
    it = ds[1]["raw"]
    with h5py.File(caches[0]) as f:
        adi, lab = f["adi"][1], f["label"][1]
    assert it["adi"].dtype == torch.float16 and it["adi"].shape == (45, 110, 3)
    assert np.array_equal(it["adi"][:37, :101].numpy(), adi[:37, :101]) and not it["adi"][37:].any()
    assert it["label"].dtype == torch.uint8 and np.array_equal(it["label"][:37, :101].numpy(), lab[:37, :101])
    assert it["rgb"].shape == (32, 64, 3) and it["rgb"].dtype == torch.uint8
    # the nearest maps of a 37 x 101 frame: floor((i + 0.5) * 37 / 32), floor((j + 0.5) * 101 / 64)
    assert it["rows"].tolist()[:3] == [0, 1, 2] and it["rows"][-1] == 36 and it["cols"][5] == int(5.5 * 101 / 64)
    batches = list(DataLoader(ds, batch_size=5, num_workers=2, shuffle=False))
    assert len(batches) == 1 and batches[0]["raw"]["adi"].shape == (5, 45, 110, 3)
    ready = ds.prepare_batch(batches[0])
    for i in range(5):
        _assert_same_bits({k: v[i] for k, v in ready.items() if torch.is_tensor(v)}, _reference(ds, i))


def test_prepared_items_and_missing_targets_equal_the_per_item_path(caches, tmp_path):
    """Items without raw (eval, predict) are prepared as a batch of one; a cache without depth, normals or
    normals_valid gets the per-item path's fillers (0, 0, the normals' norm > 0)."""
    bare = tmp_path / "bare.h5"
    bare.write_bytes(caches[1].read_bytes())
    with h5py.File(bare, "a") as f:
        del f["depth"], f["normals_valid"]
    ds = CacheDataset([bare], size=(64, 128), flip=True, adi_norm=NORM, seed=1)
    ds.set_epoch(3)
    for i in range(len(ds)):
        _assert_same_bits(ds[i], _reference(ds, i))
    assert not ds[0]["depth"].any()


def test_frame_inputs_equal_the_per_item_normalisation():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (45, 110, 3)).astype(np.uint8)
    adi = rng.normal(0, 2, (45, 110, 3)).astype(np.float16)
    val = rng.random((45, 110, 3)) < 0.4
    got = frame_inputs(rgb, adi, val, (64, 96), "rgb+lidar", NORM)
    exp_rgb = normalise_rgb(resize_rgb(rgb, (64, 96)))
    exp_lidar = normalise_adi(resize_nearest(adi, (64, 96)), resize_nearest(val, (64, 96)), NORM.mean, NORM.std)
    assert np.array_equal(got["rgb"][0].numpy(), exp_rgb) and np.array_equal(got["lidar"][0].numpy(), exp_lidar)


def test_vector_norm_is_numpys_float32_norm_bit_for_bit():
    x = np.random.default_rng(0).normal(0, 3, (200_000, 3)).astype(np.float32)
    assert np.array_equal(vector_norm3(torch.from_numpy(x)).numpy(), np.linalg.norm(x, axis=-1))


class PerItemDataset(CacheDataset):
    """The training set fed by the per-item path of revision 21c6a31 (the oracle): prepared items, no batch step."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.pop("raw", None)
        super().__init__(*args, **kwargs)

    def __getitem__(self, index: int) -> dict:
        item = self._meta(index)
        mean, std = self.adi_norm.mean, self.adi_norm.std  # type: ignore[union-attr]
        ci, r = self.items[index]
        ref = reference_item(
            self.paths[ci], r, self.native_sizes[index], self.size, self.flipped(index), self.modality, mean, std
        )
        item.update(ref)
        return item

    def prepare_batch(self, batch, device="cpu", non_blocking=False):
        return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def test_a_training_run_gives_the_per_item_paths_loss_curve_and_weights_from_lzf_or_decoded_caches(
    caches, tmp_path, monkeypatch
):
    cfg = get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2")
    tcfg = TrainConfig(
        epochs=2, batch_size=2, lr=1e-3, workers=0, height=32, width=64, seed=3, flip=True, precise_bn_batches=2
    )
    runs = {}
    # raw batches from the LZF chunks, from the decoded cache (data.decoded), and the per-item oracle
    for name in ("batch", "decoded", "per_item"):
        if name == "per_item":
            monkeypatch.setattr(loop, "CacheDataset", PerItemDataset)
        decoded = tmp_path / "decoded_caches" if name == "decoded" else None
        runs[name] = train(
            cfg,
            tcfg,
            [caches[0]],
            [caches[1]],
            tmp_path / name,
            progress=False,
            log=lambda _m: None,
            decoded_dir=decoded,
        )
    assert (tmp_path / "decoded_caches" / "a.decoded" / "decoded.json").is_file()
    curves = {n: [(r["train_total"], r["val_MaxF"]) for r in res["history"]] for n, res in runs.items()}
    assert len(curves["batch"]) == 2 and curves["batch"] == curves["per_item"] == curves["decoded"]
    a = torch.load(tmp_path / "batch" / "last.pt", weights_only=True)["model"]
    for other in ("decoded", "per_item"):
        b = torch.load(tmp_path / other / "last.pt", weights_only=True)["model"]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), other
