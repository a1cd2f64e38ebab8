"""`roadseg train`: train a 3MT-RoadSeg configuration on adi-prep caches (one process, or DDP under torchrun)."""

from __future__ import annotations

from pathlib import Path

import click
from roadseg_model.backbone import BACKBONES
from roadseg_model.norm import NORMS

from roadseg_cli.options import NON_NEGATIVE, POSITIVE, check_output, click_progress, run_lock


def _explicit(ctx: click.Context, names: dict[str, str], values: dict) -> dict:
    """{setting: value} of the options the user set (command line or environment), not left at their default."""
    from click.core import ParameterSource

    given = {}
    for param, setting in names.items():
        src = ctx.get_parameter_source(param)
        if src in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            given[setting] = values[param]
    return given


@click.command("train")
@click.option(
    "--train",
    "train_caches",
    multiple=True,
    required=True,
    type=click.Path(dir_okay=False),
    help="Training cache (HDF5); repeat for several.",
)
@click.option(
    "--val",
    "val_caches",
    multiple=True,
    required=True,
    type=click.Path(dir_okay=False),
    help="Validation cache (HDF5); repeat for several. best.pt is chosen by its MaxF.",
)
@click.option(
    "--config",
    "config_name",
    default=None,
    help="Model configuration name (e.g. paper-fusion-sd-n); not needed with --resume.",
)
@click.option(
    "--out",
    "run_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Run directory: config.json, last.pt, best.pt, metrics.csv/json, curves.png.",
)
@click.option("--epochs", default=100, show_default=True, type=click.IntRange(1))
@click.option("--batch-size", default=4, show_default=True, type=click.IntRange(1), help="Per process.")
@click.option("--lr", default=1e-4, show_default=True, type=POSITIVE, help="Adam learning rate (poly schedule, 0.9).")
@click.option("--weight-decay", default=1e-4, show_default=True, type=NON_NEGATIVE)
@click.option(
    "--backbone",
    default=None,
    type=click.Choice(BACKBONES),
    help="A registered backbone instead of the configuration's hrnet_w32 (`roadseg summary --backbones` lists them).",
)
@click.option(
    "--pretrained",
    default=None,
    type=click.Path(dir_okay=False),
    help="ImageNet checkpoint of the backbone (official HRNet file, torchvision/timm ResNet), loaded with "
    "weights_only=True.",
)
@click.option(
    "--norm",
    default=None,
    type=click.Choice(NORMS),
    help="Normalisation: bn (the paper's BatchNorm, default), frozen-bn (backbone BN frozen at the --pretrained "
    "ImageNet statistics, decoder GroupNorm) or gn (GroupNorm); the last two work at --batch-size 1.",
)
@click.option(
    "--checkpoint-activations/--no-checkpoint-activations",
    default=False,
    show_default=True,
    help="Recompute the backbone stages in the backward pass instead of storing them: less memory, more time, "
    "the same weights (may change on --resume).",
)
@click.option("--alpha", default=None, type=NON_NEGATIVE, help="Override the LiDAR fusion weight alpha.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--amp/--no-amp", default=False, show_default=True, help="Mixed precision (CUDA only).")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(0), help="DataLoader worker processes.")
@click.option(
    "--height", default=384, show_default=True, type=click.IntRange(32), help="Network input height (multiple of 32)."
)
@click.option(
    "--width", default=1280, show_default=True, type=click.IntRange(32), help="Network input width (multiple of 32)."
)
@click.option("--flip/--no-flip", default=True, show_default=True, help="Random horizontal flips.")
@click.option("--max-steps-per-epoch", default=None, type=click.IntRange(1), help="Cap the iterations of an epoch.")
@click.option(
    "--checkpoint-every",
    default=None,
    type=click.IntRange(1),
    help="Also write last.pt every N steps inside an epoch (Ctrl-C/SIGTERM always save the current step).",
)
@click.option(
    "--precise-bn-batches",
    default=32,
    show_default=True,
    type=click.IntRange(0),
    help="Recompute BatchNorm statistics over this many training batches before each validation "
    "(HRNet's BN momentum 0.01 lags in short runs); 0 = off.",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue the run in --out from its last.pt exactly: --epochs may be raised (never lowered), --workers, "
    "--checkpoint-every and --checkpoint-activations may change; any other option given with another value than "
    "the run's, or training caches preprocessed otherwise than the run's, is refused.",
)
@click.option(
    "--decoded",
    "decoded_dir",
    default=None,
    type=click.Path(file_okay=False),
    help="Folder of decoded training caches (<cache name>.decoded/, uncompressed, memory-mapped; ~10 MB per KITTI "
    "frame): built there on first use (or by `roadseg decode-cache`), rebuilt when its cache changed, then read "
    "instead of the LZF chunks (about 10x less CPU per item, the same batches bit for bit). May change on --resume.",
)
@click.option("--device", default=None, type=click.Choice(["cpu", "cuda"]), help="Default: CUDA when available.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.pass_context
def train(
    ctx: click.Context,
    train_caches,
    val_caches,
    config_name,
    run_dir,
    backbone,
    pretrained,
    norm,
    alpha,
    resume,
    decoded_dir,
    device,
    quiet,
    **train_opts,
) -> None:
    """Train with Adam + poly schedule, validating each epoch with the KITTI devkit metrics.

    Run it under `torchrun --nproc_per_node N` for DistributedDataParallel (NCCL on GPUs, gloo on CPU).
    Checkpoints are written atomically after every epoch (last.pt, and best.pt by validation MaxF); Ctrl-C or
    SIGTERM stops after the current step and saves it; --resume continues exactly from last.pt.
    """
    from roadseg_model.data.cache_dataset import DataError
    from roadseg_model.model import PretrainedLoadError
    from roadseg_model.training.checkpoint import CheckpointError
    from roadseg_model.training.config import TrainingError, train_settings
    from roadseg_model.training.loop import train as run_train

    for p in (*train_caches, *val_caches):
        if not Path(p).is_file():
            raise click.ClickException(f"{p}: cache file not found")
    check_output(run_dir, "dir")
    try:
        # train_opts: the TrainConfig fields (epochs, batch_size, lr, ... precise_bn_batches)
        model_cfg, tcfg = train_settings(config_name, resume, backbone, alpha, norm, **train_opts)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    if model_cfg.norm == "frozen-bn" and not pretrained and not resume:
        click.echo(
            "warning: --norm frozen-bn without --pretrained freezes the backbone's BatchNorms at their initial "
            "identity (no normalisation); give the ImageNet checkpoint, or use --norm gn",
            err=True,
        )
    names = {
        "config_name": "config",
        "backbone": "backbone",
        "alpha": "alpha",
        "pretrained": "pretrained",
        "norm": "norm",
    }
    names.update({k: k for k in train_opts})
    values = dict(train_opts, config_name=config_name, backbone=backbone, alpha=alpha, pretrained=pretrained, norm=norm)
    given = _explicit(ctx, names, values)
    lock = run_lock(Path(run_dir) / "run")
    try:
        result = run_train(
            model_cfg,
            tcfg,
            list(train_caches),
            list(val_caches),
            run_dir,
            resume=resume,
            pretrained=pretrained,
            progress=None if quiet else click_progress(),
            log=click.echo,
            device=device,
            given=given,
            decoded_dir=decoded_dir,
        )
    except (TrainingError, CheckpointError, DataError, PretrainedLoadError) as exc:
        raise click.ClickException(str(exc)) from exc
    except KeyboardInterrupt as exc:  # TrainingInterrupted says where it stopped; a second Ctrl-C is a bare one
        msg = str(exc) or "interrupted during a step; last.pt holds the last saved point"
        raise click.ClickException(f"{msg} (roadseg train --train ... --val ... --out {run_dir} --resume)") from exc
    finally:
        lock.release()
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    if result["history"]:
        click.echo(f"done: {result['epochs']} epochs, best val MaxF {result['best_maxf']:.2f}; run in {run_dir}")
