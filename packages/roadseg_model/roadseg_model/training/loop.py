"""The training loop: Adam + poly schedule, AMP on CUDA, per-epoch validation, atomic checkpoints, exact resume, DDP.

Settings (reference.md §5): Adam, lr 1e-4, weight decay 1e-4, poly schedule lr = lr0 · (1 − i / I)^0.9 applied
per iteration (i = global step, I = epochs × steps per epoch; the per-iteration form of (1 − epoch/E)^0.9).

Every epoch: train on the training caches (shuffled by a DistributedSampler seeded with (seed, epoch), flips
decided by (seed, epoch, index)), validate on the validation caches at the frames' native size with the devkit
metrics (rank 0), append a row to metrics.csv / metrics.json, redraw curves.png, write last.pt and, when the
validation MaxF improves, best.pt.  Checkpoints are written atomically and hold everything needed to continue
exactly (see training.checkpoint).  Ctrl-C or SIGTERM (e.g. a cluster's preemption) stops the run after the
step in progress and writes last.pt at that step (``step_in_epoch``); ``checkpoint_every`` writes it every N
steps as well, so a hard kill loses at most N steps.  A resumed epoch skips the batches it had done (the
sampler's order is a function of (seed, epoch)), giving the same weights as an uninterrupted run.
A non-finite loss stops the run with TrainingError before the step is applied: last.pt stays the last good one.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from roadseg_model.data.cache_dataset import AdiNorm, CacheDataset, cache_has_labels, compute_adi_norm
from roadseg_model.data.preprocessing import (
    PreprocessingMismatch,
    cache_contract,
    describe,
    differences,
    training_contract,
)
from roadseg_model.inference import evaluate_dataset
from roadseg_model.losses import compute_loss
from roadseg_model.metrics.road import MetricError
from roadseg_model.model import ModelConfig, build_model, load_pretrained
from roadseg_model.training.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_atomic,
    set_rng_state,
)
from roadseg_model.training.distributed import DistInfo, any_rank, barrier, setup_distributed
from roadseg_model.training.precise_bn import calibration_batches, dataset_loader, recalibrate_batchnorm

VAL_KEYS = ("MaxF", "AP", "PRE", "REC", "FPR", "FNR")


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, bad run directory, nothing to train on)."""


@dataclass
class TrainConfig:
    """Optimisation and data settings of a run (defaults: the paper's, reference.md §5)."""

    epochs: int = 100
    batch_size: int = 4
    lr: float = 1e-4
    weight_decay: float = 1e-4
    poly_power: float = 0.9
    seed: int = 0
    amp: bool = False
    workers: int = 2
    height: int = 384
    width: int = 1280
    flip: bool = True
    max_steps_per_epoch: int | None = None
    val_batch_size: int = 4
    precise_bn_batches: int = 32  # BN statistics recomputed over this many training batches before validation
    checkpoint_every: int | None = None  # also write last.pt every N steps inside an epoch

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch size must be >= 1")
        if self.height % 32 or self.width % 32 or self.height <= 0 or self.width <= 0:
            raise ValueError(f"height and width must be positive multiples of 32, got {self.height}x{self.width}")
        if self.lr <= 0:
            raise ValueError("lr must be > 0")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C / SIGTERM: the run stopped after a complete step and last.pt holds that point."""


class _StopRequest:
    """SIGINT / SIGTERM set a flag checked between steps (a second Ctrl-C interrupts at once)."""

    def __init__(self) -> None:
        self.requested = False
        self._old: dict = {}

    def _handler(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def install(self) -> None:
        """Take over SIGINT and SIGTERM (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)

    def uninstall(self) -> None:
        """Give the signals back."""
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


class _SkippingBatchSampler(Sampler[list[int]]):
    """Batches of a (Distributed)Sampler's indices; ``skip`` drops the first batches (a resumed epoch)."""

    def __init__(self, sampler: Sampler[int], batch_size: int) -> None:
        self.sampler, self.batch_size, self.skip = sampler, batch_size, 0

    def full_length(self) -> int:
        """Batches in a whole epoch."""
        return math.ceil(len(self.sampler) / self.batch_size)  # type: ignore[arg-type]  # a DistributedSampler

    def __len__(self) -> int:
        return max(self.full_length() - self.skip, 0)

    def __iter__(self):
        idx = list(self.sampler)
        for b in range(self.skip, self.full_length()):
            yield idx[b * self.batch_size : (b + 1) * self.batch_size]


def poly_factor(step: int, total: int, power: float = 0.9) -> float:
    """Poly schedule factor (1 − step/total)^power, 0 past the end."""
    return max(0.0, 1.0 - step / max(total, 1)) ** power


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seed the legacy global RNG too
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    s = torch.initial_seed() % 2**32
    np.random.seed(s)  # noqa: NPY002
    random.seed(s)


def _scalar_terms(terms: dict[str, torch.Tensor]) -> dict[str, float]:
    """Loss terms without the per-scale entries (S_init0 ...), as floats."""
    return {k: float(v) for k, v in terms.items() if not k[-1].isdigit()}


def _mean_over_ranks(sums: dict[str, float], n: int, info: DistInfo) -> dict[str, float]:
    """Per-step means of the loss terms over this epoch's steps of every rank."""
    keys = sorted(sums)
    if not info.distributed:
        return {k: sums[k] / max(n, 1) for k in keys}
    dev = info.device if info.backend == "nccl" else "cpu"
    t = torch.tensor([sums[k] for k in keys] + [float(n)], dtype=torch.float64, device=dev)
    torch.distributed.all_reduce(t)
    return {k: float(t[i] / max(float(t[-1]), 1.0)) for i, k in enumerate(keys)}


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """metrics.json (list of rows), metrics.csv (union of the columns) and curves.png."""
    (run_dir / "metrics.json.tmp").write_text(json.dumps(history, indent=1))
    (run_dir / "metrics.json.tmp").replace(run_dir / "metrics.json")
    cols: list[str] = []
    for row in history:
        cols += [k for k in row if k not in cols]
    with open(run_dir / "metrics.csv.tmp", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for row in history:
            w.writerow(row)
    (run_dir / "metrics.csv.tmp").replace(run_dir / "metrics.csv")
    plot_curves(run_dir / "curves.png", history)


def plot_curves(path: Path, history: list[dict[str, Any]]) -> None:
    """Train loss terms and validation MaxF/AP per epoch (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for k in sorted({k for r in history for k in r if k.startswith("train_")}):
        a.plot(ep, [r.get(k, math.nan) for r in history], marker="o", label=k[6:])
    a.set_xlabel("epoch")
    a.set_ylabel("training loss")
    a.set_yscale("log")
    a.legend(fontsize=7)
    for k in ("val_MaxF", "val_AP", "val_PRE", "val_REC"):
        if any(k in r for r in history):
            b.plot(ep, [r.get(k, math.nan) for r in history], marker="o", label=k[4:])
    b.set_xlabel("epoch")
    b.set_ylabel("validation (%)")
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path.with_name(path.name + ".tmp.png"), dpi=90)
    plt.close(fig)
    path.with_name(path.name + ".tmp.png").replace(path)


def _forward_inputs(model: torch.nn.Module, cfg: ModelConfig, batch: dict, dev: str) -> object:
    """One forward pass of a training batch (inputs only), for BN recalibration."""
    rgb = batch["rgb"].to(dev) if cfg.uses_rgb else None
    lidar = batch["lidar"].to(dev) if cfg.uses_lidar else None
    return model(rgb, lidar)


class TextProgress:
    """A plain progress line on stderr ('label done/total info'): the library's default, no UI toolkit needed.

    The CLI passes its own factory (a click progress bar) as ``train(progress=...)``; any callable
    ``(total, label) -> object with __enter__/__exit__/update(n, info)`` works.
    """

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label, self.done = total, label, 0

    def __enter__(self) -> TextProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        sys.stderr.write("\n")
        sys.stderr.flush()

    def update(self, n: int, info: str = "") -> None:
        """Advance by n steps and redraw the line."""
        self.done += n
        sys.stderr.write(f"\r{self.label} {self.done}/{self.total} {info}")
        sys.stderr.flush()


def _validate(
    model: torch.nn.Module,
    cfg: ModelConfig,
    ds: CacheDataset,
    device: str,
    batch_size: int,
    log: Callable[[str], None] = print,
) -> dict[str, float]:
    """Validation figures for metrics.csv: val_MaxF ... (overall, perspective), val_SILog, val_normals_mean."""
    try:
        res = evaluate_dataset(model, cfg, ds, device=device, batch_size=batch_size)
    except MetricError as exc:
        log(f"validation metrics unavailable: {exc}")
        return {}
    row: dict[str, float] = {}
    overall = res.get("perspective", {}).get("overall")
    if overall:
        row.update({f"val_{k}": overall[k] for k in VAL_KEYS})
        row["val_threshold"] = overall["threshold"]
    if "depth" in res:
        row["val_SILog"] = res["depth"]["SILog"]
    if "normals" in res:
        row["val_normals_mean_deg"] = res["normals"]["mean_deg"]
    return row


def train(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    train_paths: Sequence[str | Path],
    val_paths: Sequence[str | Path],
    run_dir: str | Path,
    resume: bool = False,
    pretrained: str | Path | None = None,
    progress: bool | Callable[[int, str], Any] = True,
    log: Callable[[str], None] = print,
    device: str | None = None,
) -> dict[str, Any]:
    """Train (or continue with ``resume``) a run in ``run_dir``; returns {'epochs', 'best_maxf', 'history'}."""
    info = setup_distributed(device)
    dev = info.device
    run_dir = Path(run_dir)
    say = log if info.is_main else (lambda _msg: None)
    last_path = run_dir / "last.pt"
    ck = None
    if resume:
        if not last_path.is_file():
            raise TrainingError(f"{last_path}: nothing to resume (no last.pt in the run directory)")
        ck = load_checkpoint(last_path)
        try:
            saved = ck["config"]
            model_cfg = ModelConfig.from_dict(saved["model"])
            saved_train = dict(saved["train"])
            saved_train["epochs"] = tcfg.epochs  # the only setting a resume may change: train longer
            tcfg = TrainConfig(**saved_train)
            adi_norm = AdiNorm.from_dict(saved["adi_norm"]) if saved.get("adi_norm") else None
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{last_path}: its configuration cannot be used to resume ({exc})") from exc
        say(f"resuming {run_dir} after epoch {ck['epoch']} (step {ck['global_step']})")
    else:
        if last_path.exists():
            raise TrainingError(f"{run_dir}: already holds a run (last.pt); use --resume or another --out")
        adi_norm = compute_adi_norm(train_paths) if model_cfg.uses_lidar else None
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    barrier(info)

    seed_everything(tcfg.seed)
    size = (tcfg.height, tcfg.width)
    train_ds = CacheDataset(
        train_paths, size=size, flip=tcfg.flip, modality=model_cfg.inputs, adi_norm=adi_norm, seed=tcfg.seed
    )
    val_ds = CacheDataset(val_paths, size=size, flip=False, modality=model_cfg.inputs, adi_norm=adi_norm)
    if len(train_ds) == 0:
        raise TrainingError("the training caches hold no frame")
    for role, paths in (("training", train_paths), ("validation", val_paths)):
        for p in paths:
            if not cache_has_labels(p):
                raise TrainingError(
                    f"{p}: no road labels (every pixel 'not evaluated', e.g. a raw-drive cache): "
                    f"it cannot be a {role} cache"
                )
    try:
        preprocessing = (ck["config"].get("preprocessing") if ck is not None else None) or training_contract(
            train_paths
        )
    except PreprocessingMismatch as exc:
        raise TrainingError(str(exc)) from None
    for vp in val_paths:
        vdiff = differences(preprocessing, cache_contract(vp))
        if vdiff:
            say(f"warning: validation cache {vp} preprocessed differently from the training caches: {describe(vdiff)}")
    config = {
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(tcfg),
        "preprocessing": preprocessing,
        "adi_norm": adi_norm.to_dict() if adi_norm else None,
        "train_caches": [str(p) for p in train_paths],
        "val_caches": [str(p) for p in val_paths],
        "world_size": info.world_size,
        "pretrained": str(pretrained) if pretrained else None,
    }
    if info.is_main:
        (run_dir / "config.json").write_text(json.dumps(config, indent=1))
    say(f"model {model_cfg.describe()}")
    say(f"train: {train_ds.describe()}; val: {len(val_ds)} frames; {info.world_size} process(es) on {dev}")

    model = build_model(model_cfg)
    if pretrained and ck is None:
        report = load_pretrained(model, pretrained, "both")
        say(f"pretrained weights from {pretrained}: {report}")
    model.to(dev)
    sampler: DistributedSampler = DistributedSampler(
        train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=tcfg.seed, drop_last=False
    )
    batch_sampler = _SkippingBatchSampler(sampler, tcfg.batch_size)
    loader = DataLoader(
        train_ds,
        batch_sampler=batch_sampler,
        num_workers=tcfg.workers,
        pin_memory=dev.startswith("cuda"),
        worker_init_fn=_worker_init,
    )
    full = batch_sampler.full_length()
    steps = full if tcfg.max_steps_per_epoch is None else min(full, tcfg.max_steps_per_epoch)
    total_steps = steps * tcfg.epochs
    optimizer = torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: poly_factor(it, total_steps, tcfg.poly_power))
    use_amp = bool(tcfg.amp and dev.startswith("cuda"))
    if tcfg.amp and not use_amp:
        say("--amp ignored: mixed precision is used on CUDA only")
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    start_epoch, global_step, best, history = 0, 0, -math.inf, []
    resume_step, resume_sums = 0, {}
    if ck is not None:
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        if ck.get("scaler"):
            scaler.load_state_dict(ck["scaler"])
        start_epoch, global_step = int(ck["epoch"]), int(ck["global_step"])
        best = float(ck.get("best_maxf", -math.inf))
        history = list(ck.get("history", []))
        resume_step = int(ck.get("step_in_epoch", 0))
        resume_sums = {k: float(v) for k, v in ck.get("partial_sums", {}).items()}
        set_rng_state(ck["rng"])
    net = DistributedDataParallel(model) if info.distributed else model

    def state_dict(
        epochs_done: int, step_in_epoch: int = 0, sums: dict | None = None, val: dict | None = None
    ) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict(),
            "epoch": epochs_done,
            "global_step": global_step,
            "step_in_epoch": step_in_epoch,
            "partial_sums": dict(sums or {}),
            "rng": rng_state(),
            "config": config,
            "best_maxf": best,
            "history": history,
            "val": val or {},
        }

    stopper = _StopRequest()
    stopper.install()
    try:
        for epoch in range(start_epoch, tcfg.epochs):
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            train_ds.set_epoch(epoch)
            skip = resume_step if epoch == start_epoch else 0
            batch_sampler.skip = skip  # a resumed epoch continues after the batches it had done
            net.train()
            sums: dict[str, float] = dict(resume_sums) if skip else {}
            n = skip
            bar = None
            if progress and info.is_main:
                make_bar = progress if callable(progress) else TextProgress
                bar = make_bar(steps - skip, f"epoch {epoch + 1}/{tcfg.epochs}")
            if bar is not None:
                bar.__enter__()
            try:
                for batch in loader:
                    if n >= steps:
                        break
                    rgb = batch["rgb"].to(dev, non_blocking=True) if model_cfg.uses_rgb else None
                    lidar = batch["lidar"].to(dev, non_blocking=True) if model_cfg.uses_lidar else None
                    targets = {
                        k: batch[k].to(dev, non_blocking=True) for k in ("label", "depth", "normals", "normals_valid")
                    }
                    with torch.autocast("cuda", dtype=torch.float16, enabled=use_amp):
                        out = net(rgb, lidar)
                        loss, terms = compute_loss(out, targets, model_cfg)
                    if any_rank(not bool(torch.isfinite(loss)), info):
                        values = ", ".join(f"{k} {float(v):.4g}" for k, v in _scalar_terms(terms).items())
                        raise TrainingError(
                            f"non-finite loss at epoch {epoch + 1}, step {global_step + 1} "
                            f"({values}); stopped without applying the step; {last_path} holds "
                            "the last good state (lower --lr or check the caches)"
                        )
                    optimizer.zero_grad(set_to_none=True)
                    scaler.scale(loss).backward()
                    scaler.step(optimizer)
                    scaler.update()
                    scheduler.step()
                    global_step += 1
                    for k, v in _scalar_terms(terms).items():
                        sums[k] = sums.get(k, 0.0) + v
                    n += 1
                    if bar is not None:
                        bar.update(1, " ".join(f"{k} {sums[k] / n:.3f}" for k in sums))
                    stop = any_rank(stopper.requested, info)
                    every = tcfg.checkpoint_every or 0
                    periodic = every > 0 and n < steps and global_step % every == 0
                    if (stop or periodic) and info.is_main and n < steps:
                        save_atomic(state_dict(epoch, n, sums), last_path)
                    if stop:
                        if n >= steps:  # the epoch's steps are done: validate and save it below, then stop
                            break
                        barrier(info)
                        raise TrainingInterrupted(
                            f"interrupted at epoch {epoch + 1}, step {n} of {steps}; "
                            f"{last_path} holds this point: continue with --resume"
                        )
            finally:
                if bar is not None:
                    bar.__exit__(None, None, None)
            row: dict[str, Any] = {
                "epoch": epoch + 1,
                "global_step": global_step,
                "lr": optimizer.param_groups[0]["lr"],
            }
            row.update({f"train_{k}": v for k, v in _mean_over_ranks(sums, n, info).items()})
            if tcfg.precise_bn_batches > 0:  # the same batches on every rank, so the statistics agree
                used = recalibrate_batchnorm(
                    model,
                    calibration_batches(len(train_ds), tcfg.batch_size, tcfg.precise_bn_batches, tcfg.seed + epoch),
                    dataset_loader(train_ds),
                    lambda b: _forward_inputs(model, model_cfg, b, dev),
                )
                row["precise_bn_batches"] = used
            if info.is_main:
                row.update(_validate(model, model_cfg, val_ds, dev, tcfg.val_batch_size, say))
                row["seconds"] = time.perf_counter() - t0
                history.append(row)
                maxf = row.get("val_MaxF", -math.inf)
                improved = maxf > best
                best = max(best, maxf)
                state = state_dict(epoch + 1, 0, None, {k: v for k, v in row.items() if k.startswith("val_")})
                save_atomic(state, last_path)
                if improved:
                    save_atomic(state, run_dir / "best.pt")
                write_metrics(run_dir, history)
                shown = ", ".join(f"{k} {v:.4g}" for k, v in row.items() if k.startswith(("train_total", "val_")))
                say(f"epoch {epoch + 1}: {shown}" + (" (best)" if improved else ""))
            barrier(info)
            if any_rank(stopper.requested, info):
                raise TrainingInterrupted(
                    f"interrupted after epoch {epoch + 1}; {last_path} holds it: continue with --resume"
                )
    finally:
        stopper.uninstall()
        train_ds.close()
        val_ds.close()
    return {"epochs": tcfg.epochs, "best_maxf": best, "history": history, "run_dir": str(run_dir)}


__all__ = [
    "TrainConfig",
    "TrainingError",
    "TrainingInterrupted",
    "CheckpointError",
    "train",
    "poly_factor",
    "write_metrics",
]
