"""`make bench`: the training input pipeline, this code beside today's (a baseline revision), one run.

On one cache of KITTI-size toy frames (375x1242, the toy writer's chunks and filters, as adi-prep writes them),
three readers: the baseline's per-item path, this code's raw items from the LZF chunks, and this code's raw items
from the decoded cache (roadseg_model.data.decoded, built once before the runs: its CPU time and size per frame
are reported):

- **items per second per worker**: one process pinned to one core reads every item once at 384x1280 with flips,
  as a DataLoader worker does (each epoch's workers map the decoded arrays afresh): the baseline's prepared items
  (resize, flip, normalise per item in numpy) against this code's raw items (stored arrays, the RGB image
  resized; the rest happens on the training device). Process CPU seconds per item (the one core's work, the
  least disturbed by a shared machine) and wall seconds are reported, and this code's batch preparation on the
  CPU per item (what a CPU-only run adds to the main process);
- **the same samples**: SHA-256 of every prepared tensor of every item, baseline against this code (raw items
  prepared as a batch): ``same_samples`` is True when all are equal bit for bit, ``same_samples_decoded`` the
  same for the decoded cache against the LZF chunks;
- **training steps per second on the CPU**: the DataLoader (2 workers) feeding Adam steps of paper-fusion-sd-n
  (HRNet-W18-Small-v2, batch 2), loading included, for each reader.

The baseline is checked out with ``git worktree`` into a temporary folder (skipped, with the reason, without
git or the revision). ``loader_step`` is the step measurement bench_gpu runs on the GPU.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from roadseg_cli.benchmarks.prep_throughput import REPO_ROOT, _checkout, _remove_checkout

#: main before the batch-side pipeline: the per-item path
DEFAULT_BASELINE = "21c6a31"

#: run in a fresh interpreter per revision: argv = mode, cache, json arguments; prints one JSON line
_DRIVER = """
import json, sys
from roadseg_cli.benchmarks.loader import driver_main
print(json.dumps(driver_main(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))))
"""


def _pythonpath(root: Path) -> str:
    """The PYTHONPATH that imports a checkout's packages (not the installed ones); this module comes from here."""
    here = [str(REPO_ROOT / "cli")]
    parts = ("packages/input_guard", "packages/adi_prep", "packages/roadseg_model")
    return os.pathsep.join([str(root / p) for p in parts] + here)


def _digest(item: dict) -> str:
    """SHA-256 over an item's prepared tensors (rgb, lidar, targets) in a fixed order."""
    import hashlib

    import torch

    h = hashlib.sha256()
    for k in ("rgb", "lidar", "label", "depth", "normals", "normals_valid"):
        if k in item:
            t = item[k]
            h.update(k.encode() + str(t.dtype).encode() + str(tuple(t.shape)).encode())
            h.update(t.contiguous().view(torch.uint8).numpy().tobytes() if t.dtype != torch.bool else t.numpy())
    return h.hexdigest()


def _dataset(cache: str, size: tuple[int, int], raw: bool, decoded: str | None = None):
    """CacheDataset at ``size`` with flips; raw items where this revision has them, read from the decoded cache
    folder ``decoded`` when given."""
    import inspect

    from roadseg_model.data.cache_dataset import CacheDataset

    has_raw = "raw" in inspect.signature(CacheDataset).parameters
    kw: dict[str, Any] = {"raw": True} if raw and has_raw else {}
    if decoded is not None:
        kw["decoded"] = [decoded]
    return CacheDataset([cache], size=size, flip=True, seed=0, **kw), "raw" in kw


def _items(cache: str, args: dict) -> dict[str, Any]:
    """Every item once (CPU and wall seconds each), then their digests (raw items prepared in batches of one)."""
    import torch
    from torch.utils.data import default_collate

    torch.set_num_threads(1)
    ds, raw = _dataset(cache, tuple(args["size"]), raw=True, decoded=args.get("decoded"))
    cpu, wall, prep = [], [], []
    for i in range(len(ds)):
        c0, w0 = time.process_time(), time.perf_counter()
        item = ds[i]
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        if raw:
            c0 = time.process_time()
            ds.prepare_batch(default_collate([item]))
            prep.append(time.process_time() - c0)
    digests = []
    for i in range(len(ds)):
        item = ds[i]
        if raw:
            batch = ds.prepare_batch(default_collate([item]))
            item = {k: v[0] for k, v in batch.items() if torch.is_tensor(v)}
        digests.append(_digest(item))
    return {"raw": raw, "cpu_s": cpu, "wall_s": wall, "prepare_cpu_s": prep, "digests": digests}


def loader_step(
    cache: str,
    size: tuple[int, int],
    device: str,
    batch: int,
    steps: int,
    workers: int,
    raw: bool = True,
    decoded: str | None = None,
) -> dict[str, Any]:
    """Seconds per training step with the loader (workers, prepare on ``device``, forward, loss, backward, Adam);
    ``decoded``: the cache's decoded cache folder, read instead of the LZF chunks."""
    import torch
    from roadseg_model.forward import batch_inputs
    from roadseg_model.losses import compute_loss
    from roadseg_model.model import build_model, get_config
    from torch.utils.data import DataLoader

    ds, is_raw = _dataset(cache, size, raw, decoded)
    cfg = get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2")
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    cuda = device.startswith("cuda")
    loader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, pin_memory=cuda, drop_last=True)
    keys = ("label", "depth", "normals", "normals_valid")
    times: list[float] = []
    it = iter(loader)
    for n in range(steps + 1):  # the first step warms up (workers start, allocator, kernels)
        t0 = time.perf_counter()
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        b = ds.prepare_batch(b, device, non_blocking=True) if is_raw else b
        loss, _ = compute_loss(
            model(*batch_inputs(cfg, b, device, non_blocking=True)), {k: b[k].to(device) for k in keys}, cfg
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if cuda:
            torch.cuda.synchronize()
        if n:
            times.append(time.perf_counter() - t0)
    step_s = sorted(times)[len(times) // 2]
    return {"raw": is_raw, "step_s": step_s, "steps_per_s": 1.0 / step_s, "frames_per_s": batch / step_s}


def driver_main(mode: str, cache: str, args: dict) -> dict[str, Any]:
    """One measurement in this process (what ``_DRIVER`` runs for each revision)."""
    if mode == "items":
        return _items(cache, args)
    size = tuple(args["size"])
    return loader_step(cache, size, "cpu", args["batch"], args["steps"], args["workers"], decoded=args.get("decoded"))


def _run(root: Path, mode: str, cache: Path, args: dict, core: int | None) -> dict[str, Any]:
    """The driver in a fresh interpreter on ``root``'s packages (pinned to ``core`` when given)."""
    env = dict(os.environ, PYTHONPATH=_pythonpath(root), OMP_NUM_THREADS="1")

    def pin() -> None:
        if core is not None:
            os.sched_setaffinity(0, {core})

    res = subprocess.run(
        [sys.executable, "-c", _DRIVER, mode, str(cache), json.dumps(args)],
        env=env,
        capture_output=True,
        text=True,
        preexec_fn=pin if hasattr(os, "sched_setaffinity") and core is not None else None,
        check=False,
    )
    if res.returncode != 0:
        return {"error": (res.stderr.strip().splitlines() or ["no output"])[-1][:300]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def toy_kitti_cache(path: Path, frames: int) -> Path:
    """A cache of ``frames`` KITTI-size (375x1242) toy frames at ``path`` (what the loader benchmarks read)."""
    from roadseg_model._testing.toy_cache import toy_frames, write_cache

    return write_cache(path, toy_frames(frames, 375, 1242, seed=0))


def _median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2] if xs else float("nan")


def _item_summary(r: dict[str, Any]) -> dict[str, Any]:
    """ms per item (CPU, wall), items/s per worker, and the CPU batch preparation per item."""
    if "error" in r:
        return r
    cpu = _median(r["cpu_s"])
    out = {"raw_items": r["raw"], "cpu_ms_per_item": 1e3 * cpu, "wall_ms_per_item": 1e3 * _median(r["wall_s"])}
    out["items_per_s_per_worker"] = 1.0 / cpu
    if r["prepare_cpu_s"]:
        out["prepare_cpu_ms_per_item"] = 1e3 * _median(r["prepare_cpu_s"])
    return out


#: the readers of this code, by name: extra driver arguments ('decoded' is filled with the decoded cache's folder)
LZF, DECODED = "this code, LZF chunks", "this code, decoded cache"


def _decode_once(cache: Path, out: Path) -> tuple[Path, dict[str, Any]]:
    """The decoded cache of ``cache`` under ``out``, with its build's CPU and wall seconds and its bytes per frame."""
    from roadseg_model.data.decoded import ensure_decoded

    c0, w0 = time.process_time(), time.perf_counter()
    (folder,) = ensure_decoded([cache], out, say=lambda _m: None)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    n = _frame_count(cache)
    size = sum(p.stat().st_size for p in folder.glob("*.npy"))
    return folder, {
        "build_cpu_ms_per_frame": 1e3 * cpu / n,
        "build_wall_ms_per_frame": 1e3 * wall / n,
        "mb_per_frame": size / n / 1e6,
        "source_mb_per_frame": cache.stat().st_size / n / 1e6,
    }


def _frame_count(cache: Path) -> int:
    """Frames of a cache."""
    import h5py
    from adi_prep import cache_format as fmt

    with h5py.File(cache, "r") as f:
        return int(f[fmt.FRAME_IDS].shape[0])


def bench_loader(
    quick: bool,
    baseline: str | None = DEFAULT_BASELINE,
    frames: int | None = None,
    frame_size: tuple[int, int] = (375, 1242),
    size: tuple[int, int] = (384, 1280),
    train_steps: bool = True,
) -> dict[str, Any]:
    """Items/s per worker, the same samples and training steps/s on the CPU: the baseline's per-item path, this
    code's raw items from the LZF chunks and from the decoded cache, side by side (smaller frames for the tests)."""
    frames = frames or (8 if quick else 24)
    step_args = {"size": [128, 384] if quick else list(size), "batch": 2, "steps": 2 if quick else 3, "workers": 2}
    core = sorted(os.sched_getaffinity(0))[-1] if hasattr(os, "sched_getaffinity") else None
    out: dict[str, Any] = {"frames": frames, "frame_size": list(frame_size), "size": list(size), "core": core}
    out["train_step"] = {k: v for k, v in step_args.items() if k != "steps"} | {"config": "paper-fusion-sd-n W18-S"}
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        from roadseg_model._testing.toy_cache import toy_frames, write_cache

        cache = write_cache(Path(tmp) / "kitti_toy.h5", toy_frames(frames, *frame_size, seed=0))
        folder, out["decoded_cache"] = _decode_once(cache, Path(tmp) / "decoded")
        readers: dict[str, tuple[Path, dict[str, Any]]] = {
            LZF: (REPO_ROOT, {}),
            DECODED: (REPO_ROOT, {"decoded": str(folder)}),
        }
        base_root = None
        if baseline:
            base_root, skipped = _checkout(baseline, Path(tmp) / "baseline")
            if base_root is None:
                out["baseline_skipped"] = skipped
            else:
                readers[f"baseline {baseline}"] = (base_root, {})
        try:
            items = {
                n: _run(root, "items", cache, {"size": list(size), **kw}, core) for n, (root, kw) in readers.items()
            }
            steps = {
                n: _run(root, "steps", cache, {**step_args, **kw}, None) if train_steps else {"skipped": "not asked"}
                for n, (root, kw) in readers.items()
            }
        finally:
            if base_root is not None:
                _remove_checkout(base_root)
    out["revisions"] = {n: {**_item_summary(items[n]), "train": steps[n]} for n in readers}
    if baseline and base_root is not None:
        out["same_samples"] = _same(items[LZF], items[f"baseline {baseline}"])
    out["same_samples_decoded"] = _same(items[DECODED], items[LZF])
    out["target_ms_per_item"] = 30.0
    out["meets_target"] = bool(out["revisions"][DECODED].get("cpu_ms_per_item", float("inf")) <= 30.0)
    return out


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two readers gave the same digests for every item."""
    return "digests" in a and "digests" in b and a["digests"] == b["digests"]


def markdown_lines(res: dict[str, Any] | None) -> list[str]:
    """The side-by-side table of :func:`bench_loader` (empty without a result)."""
    if not res or "revisions" not in res:
        return []
    st, dc = res["train_step"], res.get("decoded_cache", {})
    lines = [
        "",
        f"Training input pipeline: {res['frames']} toy frames of {res['frame_size'][0]}x{res['frame_size'][1]}, items "
        f"at {res['size'][0]}x{res['size'][1]} with flips, one worker on core {res['core']}, process CPU time; "
        f"training steps {st['config']} batch {st['batch']} at {st['size'][0]}x{st['size'][1]} on the CPU with "
        f"{st['workers']} workers:",
        "",
        "| reader | item (CPU) | item (wall) | items/s per worker | batch prepare (CPU) per item | train steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in res["revisions"].items():
        if "error" in r:
            lines.append(f"| {name} | failed: {r['error'][:80]} | | | | |")
            continue
        prep = f"{r['prepare_cpu_ms_per_item']:.1f} ms" if "prepare_cpu_ms_per_item" in r else "(in the item)"
        tr = r["train"]
        steps = (
            f"{tr['steps_per_s']:.3f}"
            if "steps_per_s" in tr
            else tr.get("skipped", f"failed: {tr.get('error', '')[:60]}")
        )
        lines.append(
            f"| {name} | {r['cpu_ms_per_item']:.1f} ms | {r['wall_ms_per_item']:.1f} ms | "
            f"{r['items_per_s_per_worker']:.1f} | {prep} | {steps} |"
        )
    if dc:
        lines.append(
            f"\ndecoded cache: {dc['mb_per_frame']:.2f} MB per frame on disk (the LZF cache "
            f"{dc['source_mb_per_frame']:.2f} MB), built once in {dc['build_cpu_ms_per_frame']:.0f} ms CPU "
            f"({dc['build_wall_ms_per_frame']:.0f} ms wall) per frame"
        )
    same = res.get("same_samples", "no baseline: " + res.get("baseline_skipped", ""))
    lines.append(
        f"\nsame samples bit for bit: LZF vs baseline {same}, decoded vs LZF {res['same_samples_decoded']}; "
        f"target {res['target_ms_per_item']:.0f} ms (decoded cache) met: {res['meets_target']}"
    )
    return lines
