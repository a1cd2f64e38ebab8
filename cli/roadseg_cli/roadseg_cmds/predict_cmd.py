"""`roadseg predict`: road probability PNGs (benchmark names), BEV, depth PNGs and overlays from a checkpoint.

The output layout and the prediction loops are roadseg_model.predict's; with --drive the preprocessing (pose
estimation for the drive, then per frame: reading, projection, ADI, targets) runs on the fly through
adi_prep.cache's jobs and process pool (roadseg_cli.drive_stream), and the time per frame is reported split into
preprocessing and model.
"""

from __future__ import annotations

from pathlib import Path

import click
from roadseg_model.predict import depth_png, output_name

from roadseg_cli.adi_prep_cmds.bag_cmd import bag_options_of, bag_source_options
from roadseg_cli.options import check_output, click_progress, run_lock

#: the pose sources of adi_prep.cache.jobs.POSE_SOURCES (written out: importing adi_prep at start-up is slow)
POSE_SOURCES = ("smoother", "filter", "oxts", "groundtruth", "given")

__all__ = ["depth_png", "output_name", "predict"]


def _checked_inputs(loaded, caches, pose_source, adi_mode, allow: bool):
    """Before any output exists: the caches' preprocessing contracts (--data: None) or the drive's PrepConfig."""
    from roadseg_model.data.cache_dataset import DataError
    from roadseg_model.predict import PredictError, check_cache_contract

    from roadseg_cli.drive_stream import drive_prep_config

    try:
        if caches:
            for p in caches:
                check_cache_contract(loaded, p, allow, lambda m: click.echo(m, err=True))
            return None
        return drive_prep_config(loaded, pose_source, adi_mode, allow)
    except (DataError, PredictError) as exc:
        raise click.ClickException(str(exc)) from exc


def _remove_if_empty(out: Path) -> None:
    """Remove the output folder this run created when nothing was written into it (a refused run)."""
    try:
        out.rmdir()
    except OSError:  # not empty (frames were written), or already gone
        pass


def _stream_input(caches, drive, bag, frames, bev: bool, bag_opts: dict):
    """The drive or bag to stream (None for --data), after the checks that need neither model nor input."""
    from roadseg_cli.drive_stream import StreamInput

    if sum(bool(x) for x in (caches, drive, bag)) != 1:
        raise click.ClickException("give either --data CACHE (one or more), --drive DIR or --bag BAG")
    if (drive or bag) and bev:  # refused before the model, the input's poses or any output
        raise click.ClickException(
            f"{drive or bag}: raw frames have no Tr_cam_to_road: --bev needs road frames (--data)"
        )
    if caches and frames:
        raise click.ClickException("--frames selects frames of --drive or --bag (a cache is predicted whole)")
    source_opts = bag_options_of(bag_opts)
    if source_opts and not bag:
        raise click.ClickException(f"{', '.join(sorted(source_opts))}: options of --bag only")
    if caches:
        return None
    return StreamInput(Path(bag), "bag", source_opts, frames) if bag else StreamInput(Path(drive), "kitti", {}, frames)


@click.command("predict")
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint (best.pt / last.pt).")
@click.option("--data", "caches", multiple=True, type=click.Path(dir_okay=False), help="Cache(s) to predict on.")
@click.option(
    "--drive",
    "drive",
    default=None,
    type=click.Path(file_okay=False),
    help="A raw KITTI drive (<date>_drive_<n>_sync): preprocessed on the fly.",
)
@click.option(
    "--bag",
    "bag",
    default=None,
    type=click.Path(exists=True),
    help="A ROS 1 / ROS 2 / MCAP bag (as `adi-prep bag` reads it): preprocessed on the fly.",
)
@click.option("--frames", default=None, metavar="A:B", help="--drive / --bag: frame positions A..B-1 (Python slice).")
@bag_source_options
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output directory.")
@click.option("--bev", is_flag=True, help="Also write bird's-eye-view probability PNGs (needs Tr_cam_to_road).")
@click.option(
    "--batch-size", default=4, show_default=True, type=click.IntRange(1), help="Frames per forward pass (--data)."
)
@click.option(
    "--pose-source",
    default=None,
    type=click.Choice(POSE_SOURCES),
    help="Poses for the temporal ADI of a raw drive or a bag (default: the training caches' pose source).",
)
@click.option(
    "--adi",
    "adi_mode",
    default=None,
    type=click.Choice(["temporal", "standard", "plard"]),
    help="ADI of a raw drive (default: the training caches' ADI mode and parameters).",
)
@click.option(
    "--prep-workers",
    type=click.IntRange(0),
    default=1,
    show_default=True,
    help="--drive: worker processes preprocessing frames ahead of the model (streamed); 0 = one after "
    "the other in this process.",
)
@click.option(
    "--allow-preprocessing-mismatch",
    is_flag=True,
    help="Use caches or options preprocessed differently from the model's training caches (the "
    "differing parameters are still printed).",
)
@click.option(
    "--engine",
    default="eager",
    show_default=True,
    type=click.Choice(["eager", "onnxruntime"]),
    help="eager PyTorch, or ONNX Runtime on the CPU (optional packages: pip install 'roadseg3mt[onnx]'; the "
    "ONNX file is exported once and cached next to the checkpoint).",
)
@click.option(
    "--device", default=None, type=click.Choice(["cpu", "cuda"]), help="Default: CUDA when available (eager)."
)
def predict(
    ckpt,
    caches,
    drive,
    bag,
    frames,
    out,
    bev,
    batch_size,
    pose_source,
    adi_mode,
    prep_workers,
    allow_preprocessing_mismatch,
    engine,
    device,
    **bag_opts,
) -> None:
    """Write road probability PNGs named as the KITTI benchmark expects, depth PNGs and overlays.

    \b
    OUT/<cat>_road_<%06d>.png   uint8 probability x 255, original size (raw frames: road_<frame id>.png)
    OUT/bev/<same name>         the same in bird's-eye view, 800x400 (--bev; submission format)
    OUT/depth/<same name>       uint16 depth x 256, 0 = none (models with task D)
    OUT/overlay/<same name>     road tinted green on the RGB image
    OUT/panels/<same name>      raw drives: image, the three ADI channels (turbo) and the prediction, titled
    Prints the median time per frame, split into preprocessing (reading / ADI) and model.
    A raw drive is preprocessed with exactly the parameters of the model's training caches (ADI mode and
    parameters, pose source); caches or options that differ are refused unless --allow-preprocessing-mismatch.
    """
    import torch
    from roadseg_model.data.cache_dataset import DataError
    from roadseg_model.inference import load_model
    from roadseg_model.predict import (
        PredictError,
        PredictionWriter,
        engine_forward,
        predict_caches,
        stream_summary,
        timing_summary,
    )
    from roadseg_model.training.checkpoint import CheckpointError

    from roadseg_cli.drive_stream import predict_drive

    check_output(out, "dir")
    inp = _stream_input(caches, drive, bag, frames, bev, bag_opts)
    device = device or ("cuda" if torch.cuda.is_available() and engine == "eager" else "cpu")
    try:
        loaded = load_model(ckpt, device)
    except CheckpointError as exc:
        raise click.ClickException(str(exc)) from exc
    try:
        forward, note = engine_forward(loaded, engine, ckpt)
    except ValueError as exc:  # onnxruntime missing or not on the CPU
        raise click.ClickException(str(exc)) from exc
    if note:
        click.echo(f"engine {engine}: {note}", err=True)
    prep = _checked_inputs(loaded, caches, pose_source, adi_mode, allow_preprocessing_mismatch)
    out_path = Path(out)
    existed = out_path.exists()
    writer = PredictionWriter(out_path, bev)
    lock = run_lock(out_path / "predict")
    try:
        if caches:
            times = predict_caches(loaded, list(caches), writer, batch_size, bev, click_progress(), forward)
            extra, what = "", "preprocessing (cache read + resize)"
        else:
            times, pose_s = predict_drive(loaded, inp, writer, prep, bev, prep_workers, click_progress(), forward)
            click.echo(stream_summary(times, prep_workers))
            extra, what = f"; pose estimation for the input {pose_s:.2f} s", "preprocessing (read, project, ADI)"
    except (DataError, PredictError) as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        lock.release()
        if not existed:
            _remove_if_empty(out_path)
    click.echo(f"{writer.count} frames written to {out}")
    if times.prep_s:
        click.echo(timing_summary(times, what, device, extra))
