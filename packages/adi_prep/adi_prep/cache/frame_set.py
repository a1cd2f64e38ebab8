"""A set of independent frames (sources.record.FrameSet: e.g. a road benchmark split, sources.kitti_road) ->
one cache: each frame with its own calibration, its earlier scans from the sequence it was taken from where
known (temporal ADI), its own scan only otherwise (standard ADI), or none where the set allows it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from adi_prep.cache.compute import JobCompute
from adi_prep.cache.jobs import FrameCalib, FrameJob, PipelineError, PrepConfig, RunOptions, RunSummary, parse_shard
from adi_prep.cache.runner import WorkItem, fill_cache, start_summary
from adi_prep.cache.source_run import JobOptions, source_frame_jobs
from adi_prep.cache.writer import CacheSpec, CacheWriter
from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.record import FrameSet, FrameSetRun, SetFrame


def set_job(s: SetFrame, frames: FrameSet, config: PrepConfig) -> FrameJob:
    """The job of one frame of a set: the sequence's channels and pose where it has a context."""
    calib = FrameCalib.from_camera(s.camera)
    if s.context is not None:
        ctx = s.context
        how = JobOptions(
            calib=calib, slots=[s.slot], frame_ids={s.slot: s.ref.frame_id}, labels=False, reader=frames.reader
        )
        job = source_frame_jobs(ctx.source, ctx.frames, [ctx.position], ctx.poses, config, how)[0]
        job.source, job.category = frames.location, s.category
        job.image, job.label = s.ref.image, s.ref.label
        return job
    return FrameJob(
        slot=s.slot,
        frame_id=s.ref.frame_id,
        source=frames.location,
        category=s.category,
        image=s.ref.image,
        channels=[[(s.ref.scan, np.eye(4))]] if s.ref.scan is not None else [],
        calib=calib,
        reader=frames.reader,
        label=s.ref.label,
        timestamp_ns=s.ref.t_ns,
        standard=True,
        allow_missing_scans=frames.allow_missing_scans,
        missing_scan=s.scan_hint,
    )


def set_run(config: PrepConfig, options: RunOptions) -> FrameSetRun:
    """What reading a set takes of a run's configuration and options."""
    return FrameSetRun(
        config.adi_mode, config.pose_source, config.timestamp_fallback, options.skip_bad, parse_shard(options.shard)
    )


def run_frame_set(
    open_set: Callable[[FrameSetRun], FrameSet], out: str | Path, config: PrepConfig, options: RunOptions = RunOptions()
) -> RunSummary:
    """Open a set with this run's reading options (``open_set``, e.g. sources.kitti_road.open_road_split) and
    write it into one cache (a bad input raises PipelineError naming the file)."""
    try:
        fs = open_set(set_run(config, options))
        jobs = [set_job(s, fs, config) for s in fs.frames]
    except InputFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    params = config.to_dict() | fs.params | {"compression": options.compression or "none"}
    H, W = fs.image_size
    spec = CacheSpec(
        fs.names, [fs.location] * len(fs.names), fs.categories, H, W, params, fs.attrs, options.compression
    )
    writer = CacheWriter(out, spec, overwrite=options.overwrite)
    summary = start_summary(out, writer, len(fs.names), fs.problems)
    summary.notes += fs.notes
    if writer.up_to_date:
        return summary
    items = [WorkItem(j.slot, j.frame_id, j) for j in jobs]
    fill_cache(items, JobCompute(config, options.skip_bad), writer, summary, options)
    summary.total = len(fs.names) - len(summary.skipped) - (len(fs.names) - len(jobs))
    return summary
