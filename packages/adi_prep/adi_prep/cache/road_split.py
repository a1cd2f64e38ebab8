"""Road benchmark -> cache: the train/val/test split rule, the labelled-frame checks and `adi-prep road`
(run_road).

Splits (``split_road_frames``): the 3MT paper splits the 289 training frames 70/30; its public code trains on
indices 000000-000067 of each category (204 frames: 68 x um, umm, uu) and validates on the rest (85).  ``train``
= training frames with index <= 67, ``val`` = index >= 68, ``test`` = data_road/testing.  A category whose
indices all lie below 68 (a small synthetic set) is split 70/30 by position instead (the first round(0.7 n)
frames train), so that every category keeps validation frames.

Road frames that the mapping ties to a raw drive take their scans (t, t-1, t-2) and poses from that drive, so
their depth/normal targets aggregate three scans as for raw drives; unmapped frames have one scan (standard
ADI, single-scan depth).  Road frames without any scan (the real samples have none) are an error unless
``allow_missing_scans``: then the frame is written with empty LiDAR channels (ADI, depth, normals all 0 and
invalid) but with its image, label and calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adi_prep.cache.compute import JobCompute
from adi_prep.cache.jobs import (
    ROAD_SPLITS,
    TRAIN_FRACTION,
    TRAIN_MAX_INDEX,
    FrameCalib,
    FrameJob,
    PipelineError,
    PrepConfig,
    RunOptions,
    RunSummary,
    parse_shard,
)
from adi_prep.cache.runner import WorkItem, fill_cache, start_summary
from adi_prep.cache.source_run import JobOptions, source_frame_jobs, source_frames, source_poses
from adi_prep.cache.writer import CacheSpec, CacheWriter
from adi_prep.readers import (
    KittiFormatError,
    RoadDataset,
    read_road_mapping,
)
from adi_prep.readers.images import png_size
from adi_prep.sources.kitti_raw import KittiFiles, KittiRawSource
from adi_prep.sources.record import FrameRef

#: the reader of road frames: KITTI files, labels from the benchmark's ground truth
ROAD_FILES = KittiFiles("road_gt")


@dataclass(frozen=True)
class RoadSource:
    """Which road-benchmark frames a run reads, and the raw drives their earlier scans come from."""

    road_root: str | Path  # the folder holding data_road/{training,testing}
    split: str  # train, val (the training frames split by split_road_frames) or test
    raw_root: str | Path | None = None  # the raw drives the mapping's paths are relative to
    mapping: str | Path | None = None  # road frame -> raw drive and frame (readers.road.read_road_mapping)
    allow_missing_scans: bool = False  # a frame without a scan is written with empty LiDAR channels
    # temporal ADIs were asked for explicitly: a train/val split the mapping maps no frame of is an error
    require_mapped: bool = False


# ---- road benchmark ----------------------------------------------------------------------------------------------
def split_road_frames(dataset, split: str) -> list:
    """The frames of ``train`` / ``val`` / ``test`` (see the module docstring for the rule)."""
    if split == "test":
        return list(dataset)
    if split not in ("train", "val"):
        raise ValueError(f"split must be one of {ROAD_SPLITS}, got {split!r}")
    frames = list(dataset)
    out = []
    for cat in dict.fromkeys(getattr(f, "category", "") for f in frames):
        group = sorted((f for f in frames if getattr(f, "category", "") == cat), key=lambda f: f.index)
        if max(f.index for f in group) > TRAIN_MAX_INDEX:  # the real benchmark: the public 3MT code's split
            train = [f for f in group if f.index <= TRAIN_MAX_INDEX]
        else:  # a smaller set (synthetic): the same 70/30 by position
            train = group[: int(round(TRAIN_FRACTION * len(group)))]
        chosen = {id(f) for f in train}
        out += [f for f in group if (id(f) in chosen) == (split == "train")]
    return out


def _check_labelled_frames(dataset, frames: list, split: str, skip_bad: bool, problems: list[str]) -> list:
    """Train / val frames need their ground truth, and ground truth needs its image: an error naming the file,
    or with skip_bad the frame left out and reported (a missing label would silently drop a category)."""
    if split == "test":
        return frames
    gt_dir = dataset.split_dir / "gt_image_2"
    names = {f.name for f in dataset}
    orphans = []
    if gt_dir.is_dir():
        for path in sorted(gt_dir.glob("*_road_*.png")):
            cat, _, idx = path.stem.partition("_road_")
            if cat in dataset.categories and f"{cat}_{idx}" not in names:
                orphans.append(dataset.split_dir / "image_2" / f"{cat}_{idx}.png")
    for img in orphans:
        if not skip_bad:
            raise PipelineError(
                img,
                "image not found, but its road ground truth exists (a frame of a labelled "
                "split; --skip-bad leaves it out and reports it)",
            )
        problems.append(f"left out {img.stem}: {img}: image not found (its ground truth exists)")
    kept = []
    for f in frames:
        if f.has_ground_truth:
            kept.append(f)
            continue
        if not skip_bad:
            raise PipelineError(
                f.gt_path,
                f"road ground truth of {f.name} not found (a frame of the labelled "
                f"{split!r} split; --skip-bad leaves it out and reports it)",
            )
        problems.append(f"left out {f.name}: {f.gt_path}: road ground truth not found")
    return kept


def _road_frames(
    road_root: str | Path, split: str, mapping: str | Path | None, shard: str | None, skip_bad: bool
) -> tuple[RoadDataset, dict, list, list[str], str]:
    """The dataset, the mapping, the checked frames of the split in the shard, the problems met, and 'I/N'."""
    kitti_split = "testing" if split == "test" else "training"
    try:
        dataset = RoadDataset(road_root, kitti_split)
        mapping_d = read_road_mapping(mapping) if mapping is not None else {}
    except KittiFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    frames = split_road_frames(dataset, split)
    problems: list[str] = []
    frames = _check_labelled_frames(dataset, frames, split, skip_bad, problems)
    si, sn = parse_shard(shard)
    frames = [f for j, f in enumerate(frames) if j % sn == si]
    if not frames:
        raise PipelineError(dataset.split_dir, f"no frames in split {split!r} (shard {shard!r})")
    return dataset, mapping_d, frames, problems, f"{si}/{sn}"


def _road_size(frames: list) -> tuple[int, int]:
    """(H, W) of the cache: the largest image height and width (PNG headers only)."""
    sizes = []
    for f in frames:
        try:
            sizes.append(png_size(f.image_path))
        except OSError as exc:
            raise PipelineError(f.image_path, f"cannot read the image ({exc})") from None
    return max(s[0] for s in sizes), max(s[1] for s in sizes)


class _MappedDrives:
    """The raw drives the mapping ties road frames to, each opened once with its frames and poses."""

    def __init__(self, raw_root: str | Path | None, config: PrepConfig, problems: list[str]) -> None:
        self.raw_root, self.config, self.problems = raw_root, config, problems
        self.drives: dict[str, tuple[KittiRawSource, list[FrameRef], np.ndarray]] = {}

    def position(self, rel: str, index: int, name: str) -> tuple[KittiRawSource, list[FrameRef], np.ndarray, int]:
        """(drive, its frames, poses, drive position of frame ``index``) of the frame ``name`` maps to."""
        if self.raw_root is None:
            raise ValueError(f"{name}: a mapped road frame needs --raw-root")
        key = str(Path(self.raw_root) / rel)
        try:
            if key not in self.drives:
                src = KittiRawSource(key, self.config.timestamp_fallback)
                refs = source_frames(src)
                poses, probs = source_poses(src, refs, self.config.pose_source)
                self.problems += [p for p in probs if p not in self.problems]
                self.drives[key] = (src, refs, poses)
            src, refs, poses = self.drives[key]
            ids = src.drive.frame_ids
            pos = int(np.flatnonzero(ids == index)[0]) if np.any(ids == index) else -1
            if pos < 0:
                raise PipelineError(src.drive.path, f"frame {index} (mapped from {name}) not in the drive")
        except KittiFormatError as exc:
            raise PipelineError(exc.path, exc.problem) from None
        return src, refs, poses, pos


def _mapped_job(f, slot: int, calib: FrameCalib, entry: tuple, drives: _MappedDrives, source: str) -> FrameJob:
    """The job of a road frame the mapping ties to a raw drive: scans t, t-1, t-2 and poses from that drive."""
    src, refs, poses, pos = drives.position(entry[0], entry[1], f.name)
    how = JobOptions(calib=calib, slots=[slot], frame_ids={slot: f.name}, labels=False, reader=ROAD_FILES)
    job = source_frame_jobs(src, refs, [pos], poses, drives.config, how)[0]
    job.source, job.category = source, f.category
    job.image = str(f.image_path)
    job.label = str(f.gt_path) if f.has_ground_truth else None
    return job


def _standard_job(f, slot: int, calib: FrameCalib, source: str, allow_missing_scans: bool, skip_bad: bool) -> FrameJob:
    """The job of an unmapped road frame: its own scan only (standard ADI), or none where allowed."""
    vp = f.velodyne_path
    if vp is None and not allow_missing_scans and not skip_bad:
        raise PipelineError(
            f.velodyne_candidates[0],
            f"velodyne scan of {f.name} not found (nor {f.velodyne_candidates[1]}); pass "
            "--allow-missing-scans to write the frame with empty LiDAR channels, or "
            "--skip-bad to leave it out",
        )
    return FrameJob(
        slot=slot,
        frame_id=f.name,
        source=source,
        category=f.category,
        image=str(f.image_path),
        channels=[[(str(vp), np.eye(4))]] if vp is not None else [],
        calib=calib,
        reader=ROAD_FILES,
        label=str(f.gt_path) if f.has_ground_truth else None,
        standard=True,
        allow_missing_scans=allow_missing_scans,
        missing_scan=str(f.velodyne_candidates[0]),
    )


def _road_jobs(
    frames: list,
    mapping_d: dict,
    dataset: RoadDataset,
    drives: _MappedDrives,
    allow_missing_scans: bool,
    skip_bad: bool,
) -> list[FrameJob]:
    """One job per road frame; a frame whose calibration cannot be read is left out (and reported) with skip_bad."""
    source = str(dataset.split_dir)
    jobs: list[FrameJob] = []
    for slot, f in enumerate(frames):
        try:
            calib = FrameCalib.from_road(f.calib)
        except KittiFormatError as exc:
            if not skip_bad:
                raise PipelineError(exc.path, exc.problem) from None
            drives.problems.append(f"left out {f.name}: {exc}")
            continue
        entry = mapping_d.get((dataset.split, f.name))
        if entry is not None:
            jobs.append(_mapped_job(f, slot, calib, entry, drives, source))
        else:
            jobs.append(_standard_job(f, slot, calib, source, allow_missing_scans, skip_bad))
    return jobs


def _road_params(config: PrepConfig, road: RoadSource, shard: str, comp: str) -> dict:
    """The cache's ``params`` of a road run."""
    raw_root, mapping = road.raw_root, road.mapping
    return config.to_dict() | {
        "road_root": str(Path(road.road_root).resolve()),
        "split": road.split,
        "split_rule": f"train: index <= {TRAIN_MAX_INDEX} per category (first "
        f"{TRAIN_FRACTION:.0%} where no index > {TRAIN_MAX_INDEX}), "
        "val: the rest, test: data_road/testing",
        "raw_root": str(Path(raw_root).resolve()) if raw_root else None,
        "mapping": str(Path(mapping).resolve()) if mapping else None,
        "shard": shard,
        "allow_missing_scans": road.allow_missing_scans,
        "compression": comp or "none",
    }


def _check_mapped(
    mapping, mapping_d: dict, kitti_split: str, split: str, frames: list, config: PrepConfig, require: bool
) -> str:
    """'' when the mapping ties frames of the split to raw drives; a note when it maps none (or no mapping was
    given); PipelineError when temporal ADIs were required (``require``) for a train/val split and none is mapped."""
    if config.adi_mode != "temporal":
        return ""
    if mapping is None:
        return f"no --mapping: all {len(frames)} frames get single-scan (standard) ADIs"
    mapped = sum((kitti_split, f.name) in mapping_d for f in frames)
    if mapped:
        return ""
    what = f"the mapping maps none of the {len(frames)} frames of split {split!r} ({len(mapping_d)} mapping lines)"
    if split == "test" or not require:  # the paper's own test set: single-scan ADIs where no raw drive is known
        return f"warning: {mapping}: {what}: all get single-scan (standard) ADIs"
    raise PipelineError(
        Path(mapping),
        f"{what}: --adi temporal needs mapped frames; check --mapping / --raw-root, "
        "or pass --adi standard for single-scan ADIs",
    )


def run_road(road: RoadSource, out: str | Path, config: PrepConfig, options: RunOptions = RunOptions()) -> RunSummary:
    """`adi-prep road`: one split of the road benchmark -> one cache."""
    split, raw_root, mapping = road.split, road.raw_root, road.mapping
    if split not in ROAD_SPLITS:
        raise ValueError(f"split must be one of {ROAD_SPLITS}, got {split!r}")
    if (raw_root is None) != (mapping is None):
        raise PipelineError(Path(str(mapping or raw_root)), "--raw-root and --mapping go together")
    skip_bad = options.skip_bad
    dataset, mapping_d, frames, problems, shard_s = _road_frames(
        road.road_root, split, mapping, options.shard, skip_bad
    )
    unmapped_note = _check_mapped(mapping, mapping_d, dataset.split, split, frames, config, road.require_mapped)
    H, W = _road_size(frames)
    drives = _MappedDrives(raw_root, config, problems)
    jobs = _road_jobs(frames, mapping_d, dataset, drives, road.allow_missing_scans, skip_bad)
    params = _road_params(config, road, shard_s, options.compression)
    spec = CacheSpec(
        [f.name for f in frames],
        [str(dataset.split_dir)] * len(frames),
        [f.category for f in frames],
        H,
        W,
        params,
        {"road_root": str(Path(road.road_root).resolve()), "raw_drives": sorted(drives.drives)},
        options.compression,
    )
    writer = CacheWriter(out, spec, overwrite=options.overwrite)
    summary = start_summary(out, writer, len(frames), problems)
    if unmapped_note:
        summary.notes.append(unmapped_note)
    n_temporal = sum(not j.standard for j in jobs)
    if n_temporal and config.adi_mode == "temporal":
        summary.notes.append(
            f"{n_temporal} of {len(frames)} frames with 3-channel ADIs through the mapping, the rest standard ADIs"
        )
    if writer.up_to_date:
        return summary
    items = [WorkItem(j.slot, j.frame_id, j) for j in jobs]
    fill_cache(items, JobCompute(config, skip_bad), writer, summary, options)
    summary.total = len(frames) - len(summary.skipped) - (len(frames) - len(jobs))
    return summary
