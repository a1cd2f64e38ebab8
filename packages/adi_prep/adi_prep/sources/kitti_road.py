"""The KITTI road benchmark as a set of independent frames (sources.record.FrameSet): the train/val/test split
rule, the labelled-frame checks, each frame's own calibration, and the raw drive a mapping ties it to.

Splits (``split_road_frames``): the 3MT paper splits the 289 training frames 70/30; its public code trains on
indices 000000-000067 of each category (204 frames: 68 x um, umm, uu) and validates on the rest (85).  ``train``
= training frames with index <= 67, ``val`` = index >= 68, ``test`` = data_road/testing.  A category whose
indices all lie below 68 (a small synthetic set) is split 70/30 by position instead (the first round(0.7 n)
frames train), so that every category keeps validation frames.

Road frames that the mapping ties to a raw drive take their scans (t, t-1, t-2) and poses from that drive
(sources.kitti_raw), so their depth/normal targets aggregate three scans as for raw drives; unmapped frames have
one scan (standard ADI, single-scan depth).  Road frames without any scan (the real samples have none) are an
error unless ``allow_missing_scans``: then the frame is written with empty LiDAR channels (ADI, depth, normals
all 0 and invalid) but with its image, label and calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adi_prep.readers import RoadDataset, read_road_mapping
from adi_prep.readers.calib import RoadCalib
from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.images import png_size
from adi_prep.sources.kitti_raw import KittiFiles, KittiRawSource
from adi_prep.sources.poses import frame_poses
from adi_prep.sources.record import CameraRecord, FrameRef, FrameSet, FrameSetRun, SequenceContext, SetFrame

ROAD_SPLITS = ("train", "val", "test")
TRAIN_MAX_INDEX = 67  # public 3MT code: indices 000000-000067 of each category train, the rest validate
TRAIN_FRACTION = 0.7  # categories without indices above 67 (small synthetic sets): the first 70 % train
#: the reader of road frames: KITTI files, labels from the benchmark's ground truth
ROAD_FILES = KittiFiles("road_gt")


@dataclass(frozen=True)
class RoadInput:
    """Which road-benchmark frames a run reads, and the raw drives their earlier scans come from."""

    road_root: str | Path  # the folder holding data_road/{training,testing}
    split: str  # train, val (the training frames split by split_road_frames) or test
    raw_root: str | Path | None = None  # the raw drives the mapping's paths are relative to
    mapping: str | Path | None = None  # road frame -> raw drive and frame (readers.road.read_road_mapping)
    allow_missing_scans: bool = False  # a frame without a scan is written with empty LiDAR channels
    # temporal ADIs were asked for explicitly: a train/val split the mapping maps no frame of is an error
    require_mapped: bool = False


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
            raise InputFormatError(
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
            raise InputFormatError(
                f.gt_path,
                f"road ground truth of {f.name} not found (a frame of the labelled "
                f"{split!r} split; --skip-bad leaves it out and reports it)",
            )
        problems.append(f"left out {f.name}: {f.gt_path}: road ground truth not found")
    return kept


def _road_size(frames: list) -> tuple[int, int]:
    """(H, W) of the cache: the largest image height and width (PNG headers only)."""
    sizes = []
    for f in frames:
        try:
            sizes.append(png_size(f.image_path))
        except OSError as exc:
            raise InputFormatError(f.image_path, f"cannot read the image ({exc})") from None
    return max(s[0] for s in sizes), max(s[1] for s in sizes)


class _MappedDrives:
    """The raw drives the mapping ties road frames to, each opened once with its frames and poses."""

    def __init__(self, raw_root: str | Path | None, run: FrameSetRun, problems: list[str]) -> None:
        self.raw_root, self.run, self.problems = raw_root, run, problems
        self.drives: dict[str, tuple[KittiRawSource, list[FrameRef], np.ndarray]] = {}

    def context(self, rel: str, index: int, name: str) -> SequenceContext:
        """The drive, its frames and poses, and the drive position of frame ``index`` that ``name`` maps to."""
        if self.raw_root is None:
            raise ValueError(f"{name}: a mapped road frame needs --raw-root")
        key = str(Path(self.raw_root) / rel)
        if key not in self.drives:
            src = KittiRawSource(key, self.run.timestamp_fallback)
            refs = src.frames()
            if not refs:
                raise InputFormatError(src.location, "the input has no frames")
            poses, probs = frame_poses(src, refs, self.run.pose_source)
            self.problems += [p for p in probs if p not in self.problems]
            self.drives[key] = (src, refs, poses)
        src, refs, poses = self.drives[key]
        ids = src.drive.frame_ids
        if not np.any(ids == index):
            raise InputFormatError(src.drive.path, f"frame {index} (mapped from {name}) not in the drive")
        return SequenceContext(src, refs, poses, int(np.flatnonzero(ids == index)[0]))


def road_camera(c: RoadCalib) -> CameraRecord:
    """A road frame's calibration (3x4 matrices padded to 4x4; the road plane for the BEV)."""
    return CameraRecord(
        P_rect=c.P2,
        R_rect=c.R0_rect_4x4,
        T_cam_lidar=c.Tr_velo_to_cam_4x4,
        T_lidar_imu=c.Tr_imu_to_velo_4x4,
        T_road_cam=c.Tr_cam_to_road_4x4,
    )


def _set_frame(f, slot: int, camera: CameraRecord, entry: tuple | None, drives: _MappedDrives, road: RoadInput):
    """The SetFrame of a road frame: mapped (its drive's scans and poses) or with its own scan only."""
    label = str(f.gt_path) if f.has_ground_truth else None
    if entry is not None:
        ctx = drives.context(entry[0], entry[1], f.name)
        ref = FrameRef(
            f.name, int(ctx.frames[ctx.position].t_ns), ctx.frames[ctx.position].scan, str(f.image_path), label
        )
        return SetFrame(slot, ref, camera, f.category, ctx)
    vp = f.velodyne_path
    if vp is None and not road.allow_missing_scans and not drives.run.skip_bad:
        raise InputFormatError(
            f.velodyne_candidates[0],
            f"velodyne scan of {f.name} not found (nor {f.velodyne_candidates[1]}); pass "
            "--allow-missing-scans to write the frame with empty LiDAR channels, or "
            "--skip-bad to leave it out",
        )
    ref = FrameRef(f.name, 0, None if vp is None else str(vp), str(f.image_path), label)
    return SetFrame(slot, ref, camera, f.category, None, str(f.velodyne_candidates[0]))


def _check_mapped(road: RoadInput, mapping_d: dict, kitti_split: str, frames: list, adi_mode: str) -> str:
    """'' when the mapping ties frames of the split to raw drives; a note when it maps none (or no mapping was
    given); InputFormatError when temporal ADIs were required for a train/val split and none is mapped."""
    if adi_mode != "temporal":
        return ""
    if road.mapping is None:
        return f"no --mapping: all {len(frames)} frames get single-scan (standard) ADIs"
    mapped = sum((kitti_split, f.name) in mapping_d for f in frames)
    if mapped:
        return ""
    what = f"the mapping maps none of the {len(frames)} frames of split {road.split!r} ({len(mapping_d)} mapping lines)"
    if road.split == "test" or not road.require_mapped:  # the paper's own test set: single-scan ADIs
        return f"warning: {road.mapping}: {what}: all get single-scan (standard) ADIs"
    raise InputFormatError(
        Path(road.mapping),
        f"{what}: --adi temporal needs mapped frames; check --mapping / --raw-root, "
        "or pass --adi standard for single-scan ADIs",
    )


def _params(road: RoadInput, shard: str) -> dict:
    """The cache's params of a road split (after the preprocessing's own)."""
    raw_root, mapping = road.raw_root, road.mapping
    return {
        "road_root": str(Path(road.road_root).resolve()),
        "split": road.split,
        "split_rule": f"train: index <= {TRAIN_MAX_INDEX} per category (first "
        f"{TRAIN_FRACTION:.0%} where no index > {TRAIN_MAX_INDEX}), "
        "val: the rest, test: data_road/testing",
        "raw_root": str(Path(raw_root).resolve()) if raw_root else None,
        "mapping": str(Path(mapping).resolve()) if mapping else None,
        "shard": shard,
        "allow_missing_scans": road.allow_missing_scans,
    }


def open_road_split(road: RoadInput, run: FrameSetRun = FrameSetRun()) -> FrameSet:
    """One split of the road benchmark (in shard ``run.shard``) as a FrameSet."""
    if road.split not in ROAD_SPLITS:
        raise ValueError(f"split must be one of {ROAD_SPLITS}, got {road.split!r}")
    if (road.raw_root is None) != (road.mapping is None):
        raise InputFormatError(Path(str(road.mapping or road.raw_root)), "--raw-root and --mapping go together")
    dataset = RoadDataset(road.road_root, "testing" if road.split == "test" else "training")
    mapping_d = read_road_mapping(road.mapping) if road.mapping is not None else {}
    problems: list[str] = []
    frames = _check_labelled_frames(dataset, split_road_frames(dataset, road.split), road.split, run.skip_bad, problems)
    si, sn = run.shard
    frames = [f for j, f in enumerate(frames) if j % sn == si]
    if not frames:
        raise InputFormatError(dataset.split_dir, f"no frames in split {road.split!r} (shard '{si}/{sn}')")
    note = _check_mapped(road, mapping_d, dataset.split, frames, run.adi_mode)
    H, W = _road_size(frames)
    drives = _MappedDrives(road.raw_root, run, problems)
    out = []
    for slot, f in enumerate(frames):
        try:
            camera = road_camera(f.calib)
        except InputFormatError as exc:
            if not run.skip_bad:
                raise
            problems.append(f"left out {f.name}: {exc}")
            continue
        out.append(_set_frame(f, slot, camera, mapping_d.get((dataset.split, f.name)), drives, road))
    notes = [note] if note else []
    n_temporal = sum(s.context is not None for s in out)
    if n_temporal and run.adi_mode == "temporal":
        notes.append(
            f"{n_temporal} of {len(frames)} frames with 3-channel ADIs through the mapping, the rest standard ADIs"
        )
    return FrameSet(
        location=str(dataset.split_dir),
        names=[f.name for f in frames],
        categories=[f.category for f in frames],
        frames=out,
        reader=ROAD_FILES,
        image_size=(H, W),
        params=_params(road, f"{si}/{sn}"),
        attrs={"road_root": str(Path(road.road_root).resolve()), "raw_drives": sorted(drives.drives)},
        allow_missing_scans=road.allow_missing_scans,
        problems=problems,
        notes=notes,
    )
