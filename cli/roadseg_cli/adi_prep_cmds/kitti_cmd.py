"""`adi-prep kitti`: one raw KITTI drive -> an HDF5 training/inference cache (3-channel ADI, depth, normals)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
from adi_prep.adi.formula import AdiParams
from adi_prep.adi.multi import ADI_MODES
from adi_prep.base.progress import Progress
from adi_prep.cache.jobs import POSE_SOURCES, PrepConfig

from roadseg_cli.options import NON_NEGATIVE, POSITIVE, check_output, click_progress


def _adi_parameter_options() -> list[Callable]:
    """The options that set the ADI and the poses registering scans t-1, t-2 into frame t."""
    d = AdiParams()
    return [
        click.option(
            "--adi",
            "adi_mode",
            type=click.Choice(ADI_MODES),
            default="temporal",
            show_default=True,
            help="temporal: channels = scans t, t-1, t-2 in frame t; standard: the single-scan ADI in all "
            "three channels; plard: PLARD's published recipe.",
        ),
        click.option(
            "--pose-source",
            type=click.Choice(POSE_SOURCES),
            default="smoother",
            show_default=True,
            help="Poses registering t-1, t-2 into frame t: INS/GNSS smoother, filter, the OXTS (INS) solution, "
            "the synthetic drives' groundtruth/poses_imu.txt, the poses the input carries (given), or none (an "
            "input without navigation: --adi standard or plard, each frame from its own scan).",
        ),
        click.option(
            "--window", default=f"{d.window_h}x{d.window_w}", show_default=True, help="ADI window HxW in pixels (odd)."
        ),
        click.option(
            "--max-3d-dist",
            type=NON_NEGATIVE,
            default=d.max_3d_dist_m,
            show_default=True,
            help="3-D closeness threshold (m), constant part.",
        ),
        click.option(
            "--max-3d-dist-rel",
            type=NON_NEGATIVE,
            default=d.max_3d_dist_rel,
            show_default=True,
            help="3-D closeness threshold, part proportional to the range.",
        ),
        click.option(
            "--adi-scale",
            type=POSITIVE,
            default=d.scale_m_per_px,
            show_default=True,
            help="V (m/px) that maps to 1 (values above saturate).",
        ),
    ]


def _run_options() -> list[Callable]:
    """The options of how a cache job runs: bad timestamps, workers, shards, bad frames, compression, reruns."""
    return [
        click.option(
            "--timestamp-fallback",
            type=click.Choice(["none", "oxts"]),
            default="none",
            show_default=True,
            help="A bad velodyne_points/timestamps.txt (garbled, repeated, backwards, wrong count) stops the "
            "run; 'oxts' takes the synced OXTS stamps as scan times instead (recorded in the cache's "
            "params and problems). A missing file always falls back to them, reported.",
        ),
        click.option(
            "--workers",
            type=click.IntRange(1),
            default=1,
            show_default=True,
            help="Worker processes computing frames (the parent writes).",
        ),
        click.option(
            "--shard",
            default=None,
            metavar="I/N",
            help="Only frames k with k mod N == I (k = the frame's position in the drive for `kitti`, in "
            "the split for `road`), for a cluster array job; one cache per shard.",
        ),
        click.option(
            "--skip-bad", is_flag=True, help="Report unreadable frames and leave them out instead of stopping."
        ),
        click.option(
            "--compression",
            type=click.Choice(["lzf", "gzip", "none"]),
            default="lzf",
            show_default=True,
            help="HDF5 filter per frame chunk: lzf (fast, ~2.4 MB per KITTI frame), gzip (level 4, ~25 % "
            "smaller, slower), none (~10 MB per frame).",
        ),
        click.option(
            "--overwrite",
            is_flag=True,
            help="Replace an existing cache (or partial cache) written with other parameters.",
        ),
    ]


def adi_options(f: Callable) -> Callable:
    """The ADI parameter and run options shared by `kitti` and `road` (in this order in their --help)."""
    for opt in reversed(_adi_parameter_options() + _run_options()):
        f = opt(f)
    return f


def make_config(
    adi_mode: str,
    pose_source: str,
    window: str,
    max_3d_dist: float,
    max_3d_dist_rel: float,
    adi_scale: float,
    timestamp_fallback: str = "none",
) -> PrepConfig:
    """PrepConfig from the command-line options (bad values -> click.BadParameter)."""
    try:
        h, w = (int(x) for x in window.lower().split("x"))
        adi = AdiParams(
            window_h=h, window_w=w, max_3d_dist_m=max_3d_dist, max_3d_dist_rel=max_3d_dist_rel, scale_m_per_px=adi_scale
        )
    except ValueError as exc:
        raise click.BadParameter(
            f"{window!r}: {exc}" if "window" in str(exc) or "x" in window else str(exc),
            param_hint="--window/--max-3d-dist/--adi-scale",
        ) from None
    try:
        return PrepConfig(adi_mode=adi_mode, pose_source=pose_source, adi=adi, timestamp_fallback=timestamp_fallback)
    except ValueError as exc:  # a combination of options that does not go together
        raise click.UsageError(str(exc)) from None


def run_options(
    shard: str | None,
    workers: int,
    skip_bad: bool,
    overwrite: bool,
    compression: str,
    progress: Progress,
):
    """The RunOptions of a cache command's options (--compression none: no filter)."""
    from adi_prep.cache.jobs import RunOptions

    comp = "" if compression == "none" else compression
    return RunOptions(shard, workers, skip_bad, overwrite, comp, progress)


def cache_job(opts: dict[str, Any], prefix: str = ""):
    """The PrepConfig and RunOptions of the options ``adi_options`` adds (progress bars labelled ``prefix``...)."""
    config = make_config(
        opts["adi_mode"],
        opts["pose_source"],
        opts["window"],
        opts["max_3d_dist"],
        opts["max_3d_dist_rel"],
        opts["adi_scale"],
        opts["timestamp_fallback"],
    )
    keys = ("shard", "workers", "skip_bad", "overwrite", "compression")
    return config, run_options(*(opts[k] for k in keys), click_progress(prefix))


def run_and_report(fn: Callable, out: Path, **kwargs) -> None:
    """Run a pipeline; translate bad input into click errors, keep the partial cache on interruption."""
    from adi_prep.cache.writer import CacheError, partial_path
    from adi_prep.readers import KittiFormatError

    try:
        summary = fn(out=out, **kwargs)
    except (CacheError, KittiFormatError) as exc:
        part = partial_path(out)
        hint = f"\nframes written so far are kept in {part}; rerun the same command to resume" if part.exists() else ""
        raise click.ClickException(f"{exc}{hint}") from None
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    except KeyboardInterrupt:
        raise click.ClickException(
            f"interrupted: frames written so far are kept in {partial_path(out)}; rerun the same command to resume"
        ) from None
    click.echo(summary.text())


def sequence_cache_options(deskew_help: str) -> Callable[[Callable], Callable]:
    """--out, --frames and --deskew of the commands that turn one sequence (a drive, a rig folder, a bag, any
    registered input) into a cache."""

    def add(f: Callable) -> Callable:
        for opt in reversed(
            [
                click.option(
                    "--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="Cache file (.h5)."
                ),
                click.option(
                    "--frames", default=None, metavar="A:B", help="Frame positions A..B-1 (Python slice; default all)."
                ),
                click.option("--deskew/--no-deskew", default=False, show_default=True, help=deskew_help),
            ]
        ):
            f = opt(f)
        return f

    return add


def run_sequence_cache(
    path: Path, kind: str, out: Path, frames: str | None, deskew: bool, opts: dict[str, Any], source_options: dict
) -> None:
    """One input of a registered kind into the cache OUT (source_run.run_input), errors and interruption
    reported as the cache commands do."""
    from adi_prep.cache.source_run import run_input

    check_output(out)
    config, options = cache_job(opts)
    config = dataclasses.replace(config, deskew=deskew)
    run_and_report(
        run_input,
        out,
        path=path,
        kind=kind,
        config=config,
        frames=frames,
        options=options,
        source_options=source_options,
    )


@click.command("kitti")
@click.option(
    "--drive",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Raw drive folder (…/<date>/<date>_drive_NNNN_sync, calibration files in its parent).",
)
@sequence_cache_options(
    "Motion-compensate every scan to its trigger time with the drive's poses (recorded in the cache's "
    "params; predict --drive applies the model's setting). Measured in docs/alignment.md."
)
@adi_options
def kitti(drive: Path, out: Path, frames: str | None, deskew: bool, **cache_opts: Any) -> None:
    """Preprocess a raw KITTI drive into an HDF5 cache: RGB, 3-channel ADI, depth, normals, labels, poses.

    The cache is written to OUT.partial and renamed to OUT when complete; an interrupted run is resumed by
    rerunning the same command (written frames are skipped).  Labels come from groundtruth/road_mask of
    synthetic drives (255 = not evaluated elsewhere).
    """
    fallback = {"timestamp_fallback": cache_opts["timestamp_fallback"]}
    run_sequence_cache(drive, "kitti", out, frames, deskew, cache_opts, fallback)
