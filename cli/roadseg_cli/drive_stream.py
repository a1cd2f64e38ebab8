"""`roadseg predict --drive / --bag`: any source (adi_prep.sources: a raw drive, a ROS bag ...) preprocessed on the
fly by adi_prep and streamed into the model's loop.

The preprocessing (pose estimation for the input, then per frame: reading, projection, ADI, targets) runs through
adi_prep.cache (its per-frame jobs and compute, in the runner's process pool) with exactly the parameters of the
model's training caches; the frames go to roadseg_model.predict.predict_frames in order (roadseg_model itself
never imports adi_prep).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np
from adi_prep.base.progress import Progress
from roadseg_model.predict import (
    Forward,
    PredictionWriter,
    PreparedFrame,
    Timings,
    overlay,
    predict_frames,
)


def drive_prep_config(loaded, pose_source: str | None, adi_mode: str | None, allow: bool):
    """The PrepConfig of the model's training caches (their ADI mode and parameters and pose source).

    A --pose-source or --adi that differs from the training caches' is refused unless allowed. A checkpoint
    without a preprocessing record falls back to the model's ADI mode, default ADI parameters and OXTS poses.
    """
    from adi_prep.cache.jobs import prep_config_from_params

    contract = loaded.preprocessing
    if contract is None:
        click.echo("warning: the checkpoint predates the preprocessing record: default ADI parameters used", err=True)
        contract = {"adi_mode": adi_mode or loaded.cfg.adi_mode, "pose_source": pose_source or "oxts"}
    wanted = dict(contract)
    for key, opt, value in (("pose_source", "--pose-source", pose_source), ("adi_mode", "--adi", adi_mode)):
        if value is None or value == contract.get(key):
            continue
        msg = f"{opt} {value} differs from the training caches' {key} {contract.get(key)!r}"
        if not allow:
            raise click.ClickException(msg + "; pass --allow-preprocessing-mismatch to use it anyway")
        click.echo(f"warning: {msg}", err=True)
        wanted[key] = value
    try:
        return prep_config_from_params(wanted)
    except ValueError as exc:
        raise click.ClickException(f"the checkpoint's preprocessing record cannot be used: {exc}") from None


@dataclass(frozen=True)
class StreamInput:
    """What to stream: a path, its source kind (adi_prep.sources.registry), the kind's options and --frames."""

    path: Path
    kind: str = "kitti"
    options: dict = field(default_factory=dict)
    frames: str | None = None  # 'A:B' positions (cache.source_run.parse_frames); None: all


@dataclass(frozen=True)
class _TimedCompute:
    """The stream's compute (picklable, for the runner's pool): one frame's record and the seconds it took."""

    prep: Any

    def __call__(self, job, state: dict | None) -> tuple:
        from adi_prep.cache.compute import compute_frame

        t0 = time.perf_counter()
        rec = compute_frame(job, self.prep)
        return rec, time.perf_counter() - t0


def prepared_frames(jobs: list, prep, workers: int):
    """(job, record, preprocessing seconds) in frame order: computed here (workers 0) or by the runner's pool of
    worker processes, which run ahead of the model through a bounded queue (2 x workers frames in flight)."""
    from adi_prep.cache.runner import WorkItem, computed
    from adi_prep.readers import KittiFormatError

    items = [WorkItem(k, job.frame_id, job) for k, job in enumerate(jobs)]
    stream = computed(items, _TimedCompute(prep), workers, in_order=True, expected=(KittiFormatError, OSError))
    with closing(stream) as results:
        for it, got, err in results:
            if err is not None:
                raise click.ClickException(str(err)) from err
            rec, t = got
            yield it.payload, rec, t


def drive_jobs(loaded, inp: StreamInput, prep, bev: bool) -> tuple[list, float]:
    """The input's per-frame jobs (labels off; --frames positions) and the seconds its pose estimation took
    (temporal ADI only)."""
    try:
        from adi_prep.cache.source_run import (
            JobOptions,
            image_size,
            parse_frames,
            source_frame_jobs,
            source_frames,
        )
        from adi_prep.readers import KittiFormatError
        from adi_prep.sources.poses import frame_poses
        from adi_prep.sources.registry import open_source
    except ImportError as exc:  # pragma: no cover - adi_prep is part of this repository
        raise click.ClickException(f"--drive / --bag need adi_prep's per-frame pipeline ({exc})") from exc
    from adi_prep.cache.writer import CacheError

    from roadseg_cli.options import without_option_hint

    if bev:  # before any work: the input's poses can take minutes
        raise click.ClickException(f"{inp.path}: raw frames have no Tr_cam_to_road: --bev needs road frames")
    options = dict(inp.options)
    if inp.kind == "kitti":
        options["timestamp_fallback"] = prep.timestamp_fallback
    try:
        source = open_source(inp.path, inp.kind, options)
        t0 = time.perf_counter()
        temporal = loaded.cfg.uses_lidar and prep.adi_mode == "temporal"
        refs = source_frames(source)
        positions = list(parse_frames(inp.frames, len(refs)))
        if not positions:
            raise ValueError(f"--frames {inp.frames} selects none of its {len(refs)} frames")
        # standard ADI / RGB-only models need no registration of earlier scans: identity poses, standard jobs
        poses, problems = frame_poses(source, refs, prep.pose_source if temporal else "none")
        for p in dict.fromkeys(problems):
            click.echo(f"warning: {p}", err=True)
        pose_s = time.perf_counter() - t0
        reader = source.reader()
        size = image_size(reader, refs[positions[0]].image)  # every image must have the first one's size
        how = JobOptions(labels=False, image_size=size, reader=reader)
        jobs = source_frame_jobs(source, refs, positions, poses, prep, how)
    except (KittiFormatError, CacheError, ValueError, FileNotFoundError) as exc:
        # predict takes the training caches' scan-time policy: it has no --timestamp-fallback to suggest
        raise click.ClickException(f"{inp.path}: {without_option_hint(exc)}") from exc
    if not temporal:
        for j in jobs:
            j.standard = True
    return jobs, pose_s


def drive_panel(rgb: np.ndarray, adi: np.ndarray | None, adi_valid: np.ndarray | None, pred: dict) -> np.ndarray:
    """Image, the ADI channels and the prediction one above the other, each titled (RGB)."""
    from adi_prep.cache.export import adi_channel_panels, legend_strip

    W = rgb.shape[1]
    rows = [legend_strip(W, ["camera image"]), rgb]
    if adi is not None and adi_valid is not None:
        rows.append(adi_channel_panels(adi, adi_valid))
    if "road_prob" in pred:
        rows += [legend_strip(W, ["road probability: green tint, alpha = 0.5 x p"]), overlay(rgb, pred["road_prob"])]
    return np.vstack(rows)


def _frames(jobs: list, prep, workers: int) -> Iterator[PreparedFrame]:
    """The preprocessed records as the library's PreparedFrame."""
    for job, rec, t in prepared_frames(jobs, prep, workers):
        yield PreparedFrame(job.frame_id, rec.rgb, rec.adi, rec.adi_valid, t)


def predict_drive(
    loaded,
    inp: StreamInput,
    writer: PredictionWriter,
    prep,
    bev: bool,
    prep_workers: int = 1,
    progress: Progress | None = None,
    forward: Forward | None = None,
) -> tuple[Timings, float]:
    """Preprocess and predict the frames of an input (PNGs and panels); (timings, pose estimation seconds)."""
    jobs, pose_s = drive_jobs(loaded, inp, prep, bev)
    label = f"preprocessing ({prep_workers} worker{'s' if prep_workers != 1 else ''}) + predicting"
    frames = _frames(jobs, prep, prep_workers)
    # with workers the three stages overlap (preprocessing in them, the model here, the PNG writes behind it);
    # without, everything runs one after the other in this thread
    times = predict_frames(
        loaded, frames, writer, len(jobs), label, drive_panel, progress, forward, write_behind=prep_workers > 0
    )
    return times, pose_s
