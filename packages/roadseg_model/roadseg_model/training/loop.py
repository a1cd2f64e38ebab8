"""The training loop: Adam + poly schedule, AMP on CUDA, per-epoch validation, atomic checkpoints, exact resume, DDP.

Settings (reference.md §5): Adam, lr 1e-4, weight decay 1e-4, poly schedule lr = lr0 · (1 − i / I)^0.9 applied
per iteration (i = global step, I = epochs × steps per epoch; the per-iteration form of (1 − epoch/E)^0.9).

Every epoch: train on the training caches (shuffled by a DistributedSampler seeded with (seed, epoch), flips decided
by (seed, epoch, index); the loader's workers return raw items, resized, flipped and normalised as a batch on the
training device, the same tensors bit for bit as the per-item path: data.batch), validate on the validation caches
at the frames' native size with the devkit metrics (rank 0), append a row to metrics.csv / metrics.json, redraw
curves.png, write last.pt and, when the validation MaxF improves, best.pt. Checkpoints are written atomically and
hold everything needed to continue exactly (see training.checkpoint). Ctrl-C or SIGTERM (e.g. a cluster's
preemption) stops the run after the step in progress and writes last.pt at that step (``step_in_epoch``);
``checkpoint_every`` writes it every N steps as well, so a hard kill loses at most N steps. A resumed epoch skips
the batches it had done (the sampler's order is a function of (seed, epoch)), giving the same weights as an
uninterrupted run. A non-finite loss stops the run with TrainingError before the step is applied: last.pt stays the
last good one.

``train`` runs the steps below in order: settings (``_restore_settings``), data (``_open_datasets``), the run's
record (``_run_config``), network and optimiser (``_build_run``), then per epoch ``_train_epoch`` and
``_end_epoch`` (precise BN, validation, metrics, checkpoints).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from adi_prep.base.progress import Progress, open_bar, text_progress
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from roadseg_model.data.cache_dataset import AdiNorm, CacheDataset, cache_has_labels, compute_adi_norm
from roadseg_model.data.decoded import decoded_folder, ensure_decoded
from roadseg_model.data.preprocessing import (
    PreprocessingMismatch,
    cache_contract,
    describe,
    differences,
    training_contract,
)
from roadseg_model.forward import batch_inputs
from roadseg_model.losses import compute_loss
from roadseg_model.model import ModelConfig, build_model, load_pretrained
from roadseg_model.training.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_atomic,
    set_rng_state,
)
from roadseg_model.training.config import (
    FREE_ON_RESUME,
    TrainConfig,
    TrainingError,
    TrainingInterrupted,
    resume_conflicts,
)
from roadseg_model.training.control import SkippingBatchSampler, StopRequest, poly_factor, seed_everything, worker_init
from roadseg_model.training.distributed import DistInfo, any_rank, barrier, setup_distributed
from roadseg_model.training.precise_bn import calibration_batches, dataset_loader, recalibrate_batchnorm
from roadseg_model.training.records import mean_over_ranks, scalar_terms, validate, write_metrics


@dataclass
class _Run:
    """A run in progress: network, optimiser, data, and the counters a checkpoint records."""

    info: DistInfo
    model_cfg: ModelConfig
    tcfg: TrainConfig
    run_dir: Path
    config: dict[str, Any]
    train_ds: CacheDataset
    val_ds: CacheDataset
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    sampler: DistributedSampler
    batch_sampler: SkippingBatchSampler
    loader: DataLoader
    steps: int  # steps per epoch
    use_amp: bool
    say: Callable[[str], None]
    net: torch.nn.Module  # the model, wrapped in DistributedDataParallel under torchrun
    start_epoch: int = 0
    global_step: int = 0
    best: float = -math.inf
    history: list[dict[str, Any]] = field(default_factory=list)
    resume_step: int = 0  # steps of start_epoch done before the resume
    resume_sums: dict[str, float] = field(default_factory=dict)

    @property
    def last_path(self) -> Path:
        """run_dir/last.pt."""
        return self.run_dir / "last.pt"

    def state(
        self, epochs_done: int, step_in_epoch: int = 0, sums: dict | None = None, val: dict | None = None
    ) -> dict[str, Any]:
        """The checkpoint of this point (layout: training.checkpoint)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": epochs_done,
            "global_step": self.global_step,
            "step_in_epoch": step_in_epoch,
            "partial_sums": dict(sums or {}),
            "rng": rng_state(),
            "config": self.config,
            "best_maxf": self.best,
            "history": self.history,
            "val": val or {},
        }


def _restore_settings(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    train_paths: Sequence[str | Path],
    run_dir: Path,
    resume: bool,
    say: Callable[[str], None],
    given: Mapping[str, Any] | None = None,
) -> tuple[ModelConfig, TrainConfig, AdiNorm | None, dict[str, Any] | None]:
    """(model config, train config, ADI norm, last.pt or None): from last.pt with ``resume``, else as given.

    ``given``: the options the user set explicitly; a resume refuses those that differ from last.pt's
    (config.resume_conflicts) and takes the FREE_ON_RESUME ones.
    """
    last_path = run_dir / "last.pt"
    if not resume:
        if last_path.exists():
            raise TrainingError(f"{run_dir}: already holds a run (last.pt); use --resume or another --out")
        return model_cfg, tcfg, compute_adi_norm(train_paths) if model_cfg.uses_lidar else None, None
    if not last_path.is_file():
        raise TrainingError(f"{last_path}: nothing to resume (no last.pt in the run directory)")
    ck = load_checkpoint(last_path)
    # without ``given`` (a library call) tcfg.epochs is the requested length; from the CLI, --epochs when given
    given = dict(given) if given is not None else {"epochs": tcfg.epochs}
    try:
        saved = ck["config"]
        conflicts = resume_conflicts(saved, given)
        if conflicts:
            raise TrainingError(
                f"{last_path}: --resume refused: {'; '.join(conflicts)} differ(s) from the run's settings "
                "(a resume continues the run as it was; use another --out for a new run)"
            )
        model_cfg = ModelConfig.from_dict(saved["model"])
        saved_train = dict(saved["train"])
        # a resume may train longer (never shorter: refused above) and change what does not touch the maths
        saved_train["epochs"] = int(given["epochs"]) if "epochs" in given else int(saved_train["epochs"])
        saved_train.update({k: given[k] for k in FREE_ON_RESUME if k in given})
        tcfg = TrainConfig(**saved_train)
        adi_norm = AdiNorm.from_dict(saved["adi_norm"]) if saved.get("adi_norm") else None
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{last_path}: its configuration cannot be used to resume ({exc})") from exc
    say(f"resuming {run_dir} after epoch {ck['epoch']} (step {ck['global_step']})")
    return model_cfg, tcfg, adi_norm, ck


def _open_datasets(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    train_paths: Sequence[str | Path],
    val_paths: Sequence[str | Path],
    adi_norm: AdiNorm | None,
    decoded: Sequence[Path] | None = None,
) -> tuple[CacheDataset, CacheDataset]:
    """Training (with flips) and validation datasets at the network size; caches without road labels refused.
    ``decoded``: the training caches' decoded caches (data.decoded), read instead of their LZF chunks."""
    size = (tcfg.height, tcfg.width)
    # raw items: the workers decode, the training device resizes, flips and normalises (_loss_on_batch)
    train_ds = CacheDataset(
        train_paths,
        size=size,
        flip=tcfg.flip,
        modality=model_cfg.inputs,
        adi_norm=adi_norm,
        seed=tcfg.seed,
        raw=True,
        decoded=decoded,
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
    return train_ds, val_ds


def _run_config(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    train_paths: Sequence[str | Path],
    val_paths: Sequence[str | Path],
    adi_norm: AdiNorm | None,
    ck: dict[str, Any] | None,
    info: DistInfo,
    pretrained: str | Path | None,
    say: Callable[[str], None],
) -> dict[str, Any]:
    """The run's config.json (stored in every checkpoint too), with the training caches' preprocessing contract."""
    try:
        here = training_contract(train_paths)
    except PreprocessingMismatch as exc:
        raise TrainingError(str(exc)) from None
    preprocessing = (ck["config"].get("preprocessing") if ck is not None else None) or here
    diff = differences(preprocessing, here)
    if diff:  # a resume on caches preprocessed otherwise than the run's (e.g. standard ADIs for a temporal run)
        raise TrainingError(
            f"{train_paths[0]}: --resume refused: the training caches are preprocessed differently from the "
            f"run's checkpoint ({describe(diff).replace('(model)', '(checkpoint)')})"
        )
    for vp in val_paths:
        vdiff = differences(preprocessing, cache_contract(vp))
        if vdiff:
            say(f"warning: validation cache {vp} preprocessed differently from the training caches: {describe(vdiff)}")
    return {
        "model": model_cfg.to_dict(),
        "train": dataclasses.asdict(tcfg),
        "preprocessing": preprocessing,
        "adi_norm": adi_norm.to_dict() if adi_norm else None,
        "train_caches": [str(p) for p in train_paths],
        "val_caches": [str(p) for p in val_paths],
        "world_size": info.world_size,
        "pretrained": str(pretrained) if pretrained else None,
    }


def _build_run(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    info: DistInfo,
    run_dir: Path,
    config: dict[str, Any],
    datasets: tuple[CacheDataset, CacheDataset],
    pretrained: str | Path | None,
    ck: dict[str, Any] | None,
    say: Callable[[str], None],
) -> _Run:
    """Network (pretrained backbone for a new run), sampler, loader, Adam, poly schedule, scaler; last.pt's state."""
    dev = info.device
    train_ds, val_ds = datasets
    model = build_model(model_cfg, checkpoint_activations=tcfg.checkpoint_activations)
    if pretrained and ck is None:
        report = load_pretrained(model, pretrained, "both")
        say(f"pretrained weights from {pretrained}: {report}")
    model.to(dev)
    sampler: DistributedSampler = DistributedSampler(
        train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=tcfg.seed, drop_last=False
    )
    batch_sampler = SkippingBatchSampler(sampler, tcfg.batch_size)
    loader = DataLoader(
        train_ds,
        batch_sampler=batch_sampler,
        num_workers=tcfg.workers,
        pin_memory=dev.startswith("cuda"),
        worker_init_fn=worker_init,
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
    run = _Run(
        info=info,
        model_cfg=model_cfg,
        tcfg=tcfg,
        run_dir=run_dir,
        config=config,
        train_ds=train_ds,
        val_ds=val_ds,
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        scaler=scaler,
        sampler=sampler,
        batch_sampler=batch_sampler,
        loader=loader,
        steps=steps,
        use_amp=use_amp,
        say=say,
        net=model,
    )
    if ck is not None:
        _restore_state(run, ck)
    if info.distributed:  # wrapped after loading: DDP broadcasts rank 0's weights
        run.net = DistributedDataParallel(model)
    return run


def _restore_state(run: _Run, ck: dict[str, Any]) -> None:
    """Weights, optimiser, schedule, scaler, counters, history and RNG states of last.pt."""
    run.model.load_state_dict(ck["model"])
    run.optimizer.load_state_dict(ck["optimizer"])
    run.scheduler.load_state_dict(ck["scheduler"])
    if ck.get("scaler"):
        run.scaler.load_state_dict(ck["scaler"])
    run.start_epoch, run.global_step = int(ck["epoch"]), int(ck["global_step"])
    run.best = float(ck.get("best_maxf", -math.inf))
    run.history = list(ck.get("history", []))
    run.resume_step = int(ck.get("step_in_epoch", 0))
    run.resume_sums = {k: float(v) for k, v in ck.get("partial_sums", {}).items()}
    set_rng_state(ck["rng"])


def _loss_on_batch(run: _Run, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The forward pass and the loss of one training batch (float16 autocast on CUDA with amp)."""
    dev = run.info.device
    batch = run.train_ds.prepare_batch(batch, dev, non_blocking=True)
    rgb, lidar = batch_inputs(run.model_cfg, batch, dev, non_blocking=True)
    targets = {k: batch[k].to(dev, non_blocking=True) for k in ("label", "depth", "normals", "normals_valid")}
    with torch.autocast("cuda", dtype=torch.float16, enabled=run.use_amp):
        out = run.net(rgb, lidar)
        return compute_loss(out, targets, run.model_cfg)


def _apply_step(run: _Run, loss: torch.Tensor) -> None:
    """Backward pass (scaled), Adam step and the poly schedule's next learning rate."""
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.step(run.optimizer)
    run.scaler.update()
    run.scheduler.step()
    run.global_step += 1


def _save_within_epoch(run: _Run, epoch: int, n: int, sums: dict[str, float], stopper: StopRequest) -> bool:
    """last.pt after step ``n`` on a stop request or every ``checkpoint_every`` steps; True: stop the epoch here.

    A stop after the epoch's last step returns True (the epoch is then validated and saved as usual); a stop
    before it raises TrainingInterrupted.
    """
    steps = run.steps
    stop = any_rank(stopper.requested, run.info)
    every = run.tcfg.checkpoint_every or 0
    periodic = every > 0 and n < steps and run.global_step % every == 0
    if (stop or periodic) and run.info.is_main and n < steps:
        save_atomic(run.state(epoch, n, sums), run.last_path)
    if not stop:
        return False
    if n >= steps:
        return True
    barrier(run.info)
    raise TrainingInterrupted(
        f"interrupted at epoch {epoch + 1}, step {n} of {steps}; "
        f"{run.last_path} holds this point: continue with --resume"
    )


def _train_epoch(
    run: _Run, epoch: int, stopper: StopRequest, progress: Progress | None
) -> tuple[dict[str, float], int]:
    """The steps of one epoch (a resumed epoch continues after those it had done); (loss term sums, steps)."""
    run.sampler.set_epoch(epoch)
    run.train_ds.set_epoch(epoch)
    skip = run.resume_step if epoch == run.start_epoch else 0
    run.batch_sampler.skip = skip  # a resumed epoch continues after the batches it had done
    run.net.train()
    sums: dict[str, float] = dict(run.resume_sums) if skip else {}
    n = skip
    shown = progress if run.info.is_main else None
    bar_cm = open_bar(shown, f"epoch {epoch + 1}/{run.tcfg.epochs}", run.steps - skip)
    bar = bar_cm.__enter__()
    try:
        for batch in run.loader:
            if n >= run.steps:
                break
            loss, terms = _loss_on_batch(run, batch)
            if any_rank(not bool(torch.isfinite(loss)), run.info):
                values = ", ".join(f"{k} {float(v):.4g}" for k, v in scalar_terms(terms).items())
                raise TrainingError(
                    f"non-finite loss at epoch {epoch + 1}, step {run.global_step + 1} "
                    f"({values}); stopped without applying the step; {run.last_path} holds "
                    "the last good state (lower --lr or check the caches)"
                )
            _apply_step(run, loss)
            for k, v in scalar_terms(terms).items():
                sums[k] = sums.get(k, 0.0) + v
            n += 1
            bar.update(1, " ".join(f"{k} {sums[k] / n:.3f}" for k in sums))
            if _save_within_epoch(run, epoch, n, sums, stopper):
                break
    finally:
        bar_cm.__exit__(None, None, None)
    return sums, n


def _end_epoch(run: _Run, epoch: int, sums: dict[str, float], n: int, t0: float) -> None:
    """Precise BN, validation (rank 0), the metrics row and files, last.pt and (MaxF improved) best.pt."""
    tcfg, model, dev = run.tcfg, run.model, run.info.device
    row: dict[str, Any] = {
        "epoch": epoch + 1,
        "global_step": run.global_step,
        "lr": run.optimizer.param_groups[0]["lr"],
    }
    row.update({f"train_{k}": v for k, v in mean_over_ranks(sums, n, run.info).items()})
    if tcfg.precise_bn_batches > 0:  # the same batches on every rank, so the statistics agree
        used = recalibrate_batchnorm(
            model,
            calibration_batches(len(run.train_ds), tcfg.batch_size, tcfg.precise_bn_batches, tcfg.seed + epoch),
            dataset_loader(run.train_ds),
            lambda b: model(*batch_inputs(run.model_cfg, run.train_ds.prepare_batch(b, dev), dev)),
        )
        row["precise_bn_batches"] = used
    if run.info.is_main:
        row.update(validate(model, run.model_cfg, run.val_ds, dev, tcfg.val_batch_size, run.say))
        row["seconds"] = time.perf_counter() - t0
        run.history.append(row)
        maxf = row.get("val_MaxF", -math.inf)
        improved = maxf > run.best
        run.best = max(run.best, maxf)
        state = run.state(epoch + 1, 0, None, {k: v for k, v in row.items() if k.startswith("val_")})
        save_atomic(state, run.last_path)
        if improved:
            save_atomic(state, run.run_dir / "best.pt")
        write_metrics(run.run_dir, run.history)
        shown = ", ".join(f"{k} {v:.4g}" for k, v in row.items() if k.startswith(("train_total", "val_")))
        run.say(f"epoch {epoch + 1}: {shown}" + (" (best)" if improved else ""))
    barrier(run.info)


def train(
    model_cfg: ModelConfig,
    tcfg: TrainConfig,
    train_paths: Sequence[str | Path],
    val_paths: Sequence[str | Path],
    run_dir: str | Path,
    resume: bool = False,
    pretrained: str | Path | None = None,
    progress: Progress | None = text_progress,
    log: Callable[[str], None] = print,
    device: str | None = None,
    given: Mapping[str, Any] | None = None,
    decoded_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Train (or continue with ``resume``) a run in ``run_dir``; returns {'epochs', 'best_maxf', 'history'}.

    ``given``: the options set explicitly (name -> value); a resume refuses those that differ from last.pt's.
    ``decoded_dir``: a folder of decoded training caches (data.decoded: built there when missing or stale, reused
    when their source is unchanged) that the loader reads instead of the LZF chunks; the same batches bit for bit.
    """
    info = setup_distributed(device)
    run_dir = Path(run_dir)
    say = log if info.is_main else (lambda _msg: None)
    model_cfg, tcfg, adi_norm, ck = _restore_settings(model_cfg, tcfg, train_paths, run_dir, resume, say, given)
    if info.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    decoded = None
    if decoded_dir is not None:  # built by rank 0 while the others wait
        if info.is_main:
            ensure_decoded(train_paths, decoded_dir, progress or None, say)
        decoded = [decoded_folder(decoded_dir, p) for p in train_paths]
    barrier(info)
    seed_everything(tcfg.seed)
    train_ds, val_ds = _open_datasets(model_cfg, tcfg, train_paths, val_paths, adi_norm, decoded)
    config = _run_config(model_cfg, tcfg, train_paths, val_paths, adi_norm, ck, info, pretrained, say)
    if info.is_main:
        (run_dir / "config.json").write_text(json.dumps(config, indent=1))
    say(f"model {model_cfg.describe()}")
    say(f"train: {train_ds.describe()}; val: {len(val_ds)} frames; {info.world_size} process(es) on {info.device}")
    run = _build_run(model_cfg, tcfg, info, run_dir, config, (train_ds, val_ds), pretrained, ck, say)
    stopper = StopRequest()
    stopper.install()
    try:
        for epoch in range(run.start_epoch, tcfg.epochs):
            t0 = time.perf_counter()
            sums, n = _train_epoch(run, epoch, stopper, progress)
            _end_epoch(run, epoch, sums, n, t0)
            if any_rank(stopper.requested, info):
                raise TrainingInterrupted(
                    f"interrupted after epoch {epoch + 1}; {run.last_path} holds it: continue with --resume"
                )
    finally:
        stopper.uninstall()
        train_ds.close()
        val_ds.close()
    return {"epochs": tcfg.epochs, "best_maxf": run.best, "history": run.history, "run_dir": str(run_dir)}


__all__ = [
    "TrainConfig",
    "TrainingError",
    "TrainingInterrupted",
    "CheckpointError",
    "train",
    "poly_factor",
    "write_metrics",
]
