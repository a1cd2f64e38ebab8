"""Source -> cache: frame selection, the source's poses, the jobs of its frames and the generic run
(:func:`run_source`: `adi-prep kitti`, `rig`, `bag` and any registered source kind).

Nothing here knows a file format: a source (adi_prep.sources) gives its frames, camera, navigation records and
a reader of its frames; the jobs carry the reader's keys and the reader itself to the workers (cache.compute).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from adi_prep.cache.compute import JobCompute
from adi_prep.cache.jobs import (
    LAGS,
    FrameCalib,
    FrameJob,
    PipelineError,
    PrepConfig,
    RunOptions,
    RunSummary,
    parse_shard,
)
from adi_prep.cache.runner import WorkItem, fill_cache, start_summary
from adi_prep.cache.writer import CacheSpec, CacheWriter
from adi_prep.geometry.deskew import scan_twists
from adi_prep.geometry.transforms import previous_scan_indices, relative_velo_transform
from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.poses import frame_poses
from adi_prep.sources.protocol import FrameReader, Source
from adi_prep.sources.record import FrameRef


def parse_frames(spec: str | None, n: int) -> range:
    """``A:B`` (Python slice semantics, either end optional) over a source's n frames -> positions."""
    if spec is None or spec.strip() in ("", ":"):
        return range(n)
    parts = spec.split(":")
    if len(parts) != 2:
        raise ValueError(f"--frames must be A:B, got {spec!r}")
    try:
        a = int(parts[0]) if parts[0].strip() else None
        b = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ValueError(f"--frames must be A:B with integers, got {spec!r}") from None
    return range(n)[slice(a, b)]


def _channels(frames: list[FrameRef], k: int, poses: np.ndarray | None, T_lidar_imu: np.ndarray | None) -> list:
    """Channel candidates of frame position k: (scan key, T_lidar(k)<-lidar(s)) per the start-of-drive rule."""
    channels = []
    for s0 in [k, *previous_scan_indices(k, LAGS, first=0)]:
        cands = []
        for s in range(s0, k + 1):
            if s == k:
                T = np.eye(4)
            elif poses is None or T_lidar_imu is None:
                raise ValueError("earlier scans need poses and the IMU-to-LiDAR calibration")
            else:
                T = relative_velo_transform(poses[k], poses[s], T_lidar_imu)
            key = frames[s].scan
            if key is not None:
                cands.append((key, T))
        channels.append(cands)
    return channels


@dataclass(frozen=True)
class JobOptions:
    """What the jobs of a source's frames take besides the source's own records (each None: from the source)."""

    calib: FrameCalib | None = None  # the source's camera
    slots: Iterable[int] | None = None  # the frames' slots in the cache (0, 1, ... in position order)
    frame_ids: Mapping[int, str] | None = None  # slot -> frame id (the source's own ids otherwise)
    labels: bool = True  # labels from the source where it has them
    image_size: tuple[int, int] | None = None  # (H, W) every image must have (another size: a reading error)
    reader: FrameReader | None = None  # the source's reader


def source_frame_jobs(
    source: Source,
    frames: list[FrameRef],
    positions: Iterable[int],
    poses: np.ndarray | None,
    config: PrepConfig,
    options: JobOptions = JobOptions(),
) -> list[FrameJob]:
    """Jobs of the given frame positions of a source (channels per the start-of-drive rule)."""
    calib = FrameCalib.from_camera(source.camera()) if options.calib is None else options.calib
    reader = options.reader if options.reader is not None else source.reader()
    stamps = np.array([f.t_ns for f in frames], dtype=np.int64)
    twists, period = _twists(source, frames, poses, stamps, calib) if config.deskew else (None, 0.1)
    positions = list(positions)
    slots = list(range(len(positions))) if options.slots is None else list(options.slots)
    jobs = []
    for slot, k in zip(slots, positions, strict=True):
        f = frames[k]
        if f.scan is None:
            channels = []
        elif config.pose_source == "none":  # no registration: the frame's own scan alone
            channels = [[(f.scan, np.eye(4))]]
        else:
            channels = _channels(frames, k, poses, calib.T_velo_imu)
        jobs.append(
            FrameJob(
                slot=slot,
                frame_id=f.frame_id if options.frame_ids is None else options.frame_ids[slot],
                source=source.location,
                category="",
                image=f.image,
                channels=channels,
                calib=calib,
                reader=reader,
                label=f.label if options.labels else None,
                pose=None if poses is None else poses[k],
                timestamp_ns=int(stamps[k]),
                standard=config.pose_source == "none",
                drive_image_size=options.image_size,
                twists=None if twists is None else _job_twists(twists, channels),
                scan_period_s=period,
            )
        )
    return jobs


def _twists(
    source: Source, frames: list[FrameRef], poses: np.ndarray | None, stamps: np.ndarray, calib: FrameCalib
) -> tuple[dict[str, tuple[float, ...]], float]:
    """Scan key -> the scanner's twist from the source's poses (geometry.deskew.scan_twists), and one rotation's
    period (the median scan interval)."""
    if poses is None or calib.T_velo_imu is None:
        raise PipelineError(source.location, "--deskew needs poses and the IMU-to-LiDAR calibration")
    t = (np.asarray(stamps, dtype=np.int64) - int(stamps[0])) / 1e9
    tw = scan_twists(poses, t, calib.T_velo_imu)
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    return {
        f.scan: tuple(float(x) for x in (*w.v, *w.w)) for f, w in zip(frames, tw, strict=True) if f.scan is not None
    }, period


def _job_twists(twists: dict[str, tuple[float, ...]], channels: list) -> dict[str, tuple[float, ...]]:
    """The twists of the scans a job's channels may read."""
    return {key: twists[key] for cands in channels for key, _ in cands if key in twists}


def select_positions(n: int, frames: str | None, shard: str | None, where: str) -> tuple[list[int], str]:
    """The positions of ``--frames`` in shard ``--shard`` (frame k belongs to shard k mod N), and 'I/N'."""
    positions = list(parse_frames(frames, n))
    si, sn = parse_shard(shard)
    positions = [p for p in positions if p % sn == si]
    if not positions:
        raise PipelineError(where, f"no frames selected (frames {frames!r}, shard {shard!r})")
    return positions, f"{si}/{sn}"


def image_size(reader: FrameReader, key: str) -> tuple[int, int]:
    """(H, W) of the cache from one image (a bad frame is handled later like the others)."""
    try:
        return reader.image_size(key)
    except FileNotFoundError:
        raise PipelineError(key, "image not found") from None
    except InputFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    except OSError as exc:
        raise PipelineError(key, f"cannot read the image ({exc})") from None


def source_frames(source: Source) -> list[FrameRef]:
    """The source's frames (InputFormatError for a bad input, PipelineError for none)."""
    frames = source.frames()
    if not frames:
        raise PipelineError(source.location, "the input has no frames")
    return frames


def run_source(
    source: Source,
    out: str,
    config: PrepConfig,
    frames: str | None = None,
    options: RunOptions = RunOptions(),
) -> RunSummary:
    """One source -> one cache (``frames``: 'A:B' positions, parse_frames; poses per ``config.pose_source``)."""
    try:
        refs = source_frames(source)
        positions, shard_s = select_positions(len(refs), frames, options.shard, source.location)
        reader = source.reader()
        H, W = image_size(reader, refs[positions[0]].image)
        poses, problems = frame_poses(source, refs, config.pose_source)
        jobs = source_frame_jobs(source, refs, positions, poses, config, JobOptions(image_size=(H, W), reader=reader))
        params = config.to_dict() | source.cache_params()
        attrs = source.cache_attrs()
    except InputFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    params |= {"frames": frames or ":", "shard": shard_s, "compression": options.compression or "none"}
    ids, sources, categories = [j.frame_id for j in jobs], [j.source for j in jobs], ["" for _ in jobs]
    spec = CacheSpec(ids, sources, categories, H, W, params, attrs, options.compression)
    writer = CacheWriter(out, spec, overwrite=options.overwrite)
    summary = start_summary(out, writer, len(jobs), problems)
    if writer.up_to_date:
        return summary
    items = [WorkItem(j.slot, j.frame_id, j) for j in jobs]
    fill_cache(items, JobCompute(config, options.skip_bad), writer, summary, options)
    summary.total = len(jobs) - len(summary.skipped)
    return summary


def run_input(
    path: str,
    out: str,
    config: PrepConfig,
    kind: str | None = None,
    frames: str | None = None,
    options: RunOptions = RunOptions(),
    source_options: Mapping[str, object] | None = None,
) -> RunSummary:
    """Open ``path`` through the source registry (``kind`` None: detected) and run it into one cache."""
    from adi_prep.sources.registry import open_source

    try:
        source = open_source(path, kind, source_options)
    except InputFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    return run_source(source, out, config, frames, options)
