"""Raw drive / road benchmark -> HDF5 cache: frame jobs, per-frame computation, the (parallel) write loop.

The parent process builds one small, picklable :class:`FrameJob` per frame (paths, transforms into frame t,
calibration, label source); :func:`compute_frame` turns a job into a :class:`FrameRecord` (in the parent, or in a
worker process with ``workers > 1``); only the parent writes the cache (:class:`CacheWriter`).

Road benchmark splits (``split_road_frames``): the 3MT paper splits the 289 training frames 70/30; its public
code trains on indices 000000-000067 of each category (204 frames: 68 x um, umm, uu) and validates on the rest
(85).  ``train`` = training frames with index <= 67, ``val`` = index >= 68, ``test`` = data_road/testing.  A
category whose indices all lie below 68 (a small synthetic set) is split 70/30 by position instead (the first
round(0.7 n) frames train), so that every category keeps validation frames.

Road frames that the mapping ties to a raw drive take their scans (t, t-1, t-2) and poses from that drive, so
their depth/normal targets aggregate three scans as for raw drives; unmapped frames have one scan (standard
ADI, single-scan depth).

Missing and corrupt scans: by default the first unreadable scan stops the run with its path and problem.
``skip_bad``: a frame whose own scan (or image) cannot be read is reported and left out; an unreadable earlier
scan t-k is replaced by the nearest readable scan after it (the start-of-drive rule).  Road frames without any
scan (the real samples have none) are an error unless ``allow_missing_scans``: then the frame is written with
empty LiDAR channels (ADI, depth, normals all 0 and invalid) but with its image, label and calibration.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from adi_prep.adi.formula import AdiParams
from adi_prep.adi.multi import ADI_MODES, channels_adi
from adi_prep.adi.plard import PlardParams, plard_adi
from adi_prep.adi.targets import (
    NormalParams,
    depth_image,
    label_from_ground_truth,
    label_from_road_mask,
    normals_image,
    unknown_label,
)
from adi_prep.cache.lock import die_with_parent
from adi_prep.cache.writer import CacheError, CacheWriter, FrameRecord
from adi_prep.geometry.projection import merge_projections, project_to_image, velo_to_image_matrix
from adi_prep.geometry.transforms import previous_scan_indices, relative_velo_transform
from adi_prep.readers import (
    KittiFormatError,
    RawDrive,
    RoadDataset,
    decode_road_gt,
    read_image,
    read_road_mapping,
    read_velodyne_bin,
)
from adi_prep.readers.scan_times import TIMESTAMP_FALLBACKS, scan_times

POSE_SOURCES = ("smoother", "filter", "oxts", "groundtruth")
ROAD_SPLITS = ("train", "val", "test")
TRAIN_MAX_INDEX = 67  # public 3MT code: indices 000000-000067 of each category train, the rest validate
TRAIN_FRACTION = 0.7  # categories without indices above 67 (small synthetic sets): the first 70 % train
LAGS = (1, 2)


class PipelineError(CacheError):
    """Bad input for a preprocessing run; the message starts with the offending path."""


@dataclass(frozen=True)
class PrepConfig:
    """Every parameter that changes the cache's content (stored as the cache's ``params``)."""

    adi_mode: str = "temporal"
    pose_source: str = "smoother"
    # scan times when velodyne_points/timestamps.txt is bad: 'none' stops, 'oxts' takes the synced OXTS stamps
    # (readers.scan_times; a missing file always falls back to them, reported)
    timestamp_fallback: str = "none"
    adi: AdiParams = field(default_factory=AdiParams)
    normals: NormalParams = field(default_factory=NormalParams)
    plard: PlardParams = field(default_factory=PlardParams)

    def __post_init__(self) -> None:
        if self.adi_mode not in ADI_MODES:
            raise ValueError(f"adi mode must be one of {ADI_MODES}, got {self.adi_mode!r}")
        if self.pose_source not in POSE_SOURCES:
            raise ValueError(f"pose source must be one of {POSE_SOURCES}, got {self.pose_source!r}")
        if self.timestamp_fallback not in TIMESTAMP_FALLBACKS:
            raise ValueError(
                f"timestamp fallback must be one of {TIMESTAMP_FALLBACKS}, got {self.timestamp_fallback!r}"
            )

    def to_dict(self) -> dict:
        """Flat-ish dict: adi_mode, pose_source, adi_window_h, ... (the ``params`` JSON)."""
        out = {
            "adi_mode": self.adi_mode,
            "pose_source": self.pose_source,
            "adi_scale_range": [0.0, 1.0],
            "adi_channels": ["t", "t-1 in frame t", "t-2 in frame t"],
            "start_of_drive_rule": "channel k reuses the nearest existing scan after t-k (t itself at t=0)",
            "depth": "camera z of the aggregated t, t-1, t-2 points, nearest per pixel",
            "normals_method": "PCA of 3-D window neighbours, camera frame, facing the camera",
        }
        out.update({f"adi_{k}": v for k, v in asdict(self.adi).items()})
        out.update({f"normals_{k}": v for k, v in asdict(self.normals).items()})
        if self.adi_mode == "plard":
            out.update({f"plard_{k}": v for k, v in asdict(self.plard).items()})
        return out


def prep_config_from_params(params: dict) -> PrepConfig:
    """The PrepConfig that wrote a cache, from its params (or a model's preprocessing record): adi_mode,
    pose_source, adi_* and plard_* keys; the targets' parameters (normals_*) keep their defaults when absent."""

    def sub(prefix: str, cls):
        names = {f.name for f in fields(cls)}
        vals = {k[len(prefix) :]: v for k, v in params.items() if k.startswith(prefix) and k[len(prefix) :] in names}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in vals.items()})

    try:
        return PrepConfig(
            adi_mode=params.get("adi_mode", "temporal"),
            pose_source=params.get("pose_source", "smoother"),
            adi=sub("adi_", AdiParams),
            normals=sub("normals_", NormalParams),
            plard=sub("plard_", PlardParams),
        )
    except TypeError as exc:
        raise ValueError(f"preprocessing parameters do not fit this version: {exc}") from None


@dataclass
class FrameJob:
    """One frame to compute: everything a worker needs, small and picklable."""

    slot: int
    frame_id: str
    source: str
    category: str
    image_path: Path
    # channel k (0 = t): candidate (scan path, T_velo(t)<-velo(s)) in order of preference; [] = no scan
    channels: list[list[tuple[Path, np.ndarray]]]
    P2: np.ndarray
    R0_rect: np.ndarray  # 4x4
    Tr_velo_to_cam: np.ndarray  # 4x4
    Tr_cam_to_road: np.ndarray | None
    label_kind: str = "none"  # "none" | "road_gt" | "mask"
    label_path: Path | None = None
    pose: np.ndarray | None = None
    timestamp_ns: int = 0
    standard: bool = False  # no temporal channels available (road frame without mapping): standard ADI
    allow_missing_scans: bool = False


@dataclass
class RunSummary:
    """What a run did: frames, timings, problems."""

    out: Path
    total: int = 0
    written: int = 0
    resumed: int = 0
    skipped: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    stage_seconds: dict = field(default_factory=dict)
    up_to_date: bool = False

    def text(self) -> str:
        """The closing summary printed by the commands."""
        per = self.seconds / self.written if self.written else 0.0
        lines = [
            f"{self.out}: {self.written} frames written this run, {self.resumed} resumed, "
            f"{len(self.skipped)} left out, {self.total} in the cache"
            + (" (already complete: nothing to do)" if self.up_to_date else "")
        ]
        lines += self.notes
        if self.written:
            stages = ", ".join(f"{k} {v / self.written * 1e3:.1f} ms" for k, v in self.stage_seconds.items())
            lines.append(f"time: {self.seconds:.1f} s, {per * 1e3:.1f} ms per frame ({stages})")
        if self.problems:
            lines.append(f"problems ({len(self.problems)}):")
            lines += [f"  {p}" for p in self.problems[:50]]
            if len(self.problems) > 50:
                lines.append(f"  ... and {len(self.problems) - 50} more (see the cache's 'problems' attribute)")
        return "\n".join(lines)


# ---- per-frame computation ------------------------------------------------------------------------------------
#: a scan with fewer points is empty or truncated, not data: a real HDL-64E sweep has ~120,000, the synthetic
#: world's smallest test drives ~1,000 (README "Data layout")
MIN_SCAN_POINTS = 100


def _read_scan(path: Path) -> np.ndarray:
    """A scan with at least MIN_SCAN_POINTS points (KittiFormatError naming the file otherwise)."""
    pts = read_velodyne_bin(path)
    if len(pts) < MIN_SCAN_POINTS:
        what = "an empty file" if len(pts) == 0 else f"only {len(pts)} points"
        raise KittiFormatError(path, f"{what} (a scan needs at least {MIN_SCAN_POINTS}): empty or truncated scan")
    return pts


def _read_channel(
    candidates: list[tuple[Path, np.ndarray]], skip_bad: bool, notes: list[str], cache: dict
) -> tuple[np.ndarray, np.ndarray, Path] | None:
    """The first readable candidate scan of a channel (only the first one unless skip_bad)."""
    for j, (path, T) in enumerate(candidates):
        key = str(path)
        try:
            if key not in cache:
                cache[key] = _read_scan(path)
            if j:
                notes.append(f"{candidates[0][0]}: unreadable, channel uses {path} instead")
            return cache[key], T, path
        except KittiFormatError as exc:
            if not skip_bad or j == len(candidates) - 1:
                raise
            notes.append(str(exc))
    return None


def compute_frame(
    job: FrameJob, config: PrepConfig, skip_bad: bool = False, scan_cache: dict | None = None
) -> FrameRecord:
    """Read a frame's image, scans and ground truth; compute the ADI channels and the targets.

    ``scan_cache`` (path -> points), when given, keeps the scans read for the next frames (a sequential run
    reads each scan once instead of three times); entries not used by this frame are evicted.
    """
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}  # process CPU seconds per stage (the honest figure on a shared machine)
    notes: list[str] = []
    t0, c0 = time.perf_counter(), time.process_time()
    rgb = read_image(job.image_path)
    if rgb.ndim != 3:
        raise KittiFormatError(job.image_path, f"expected a colour image, got shape {rgb.shape}")
    H, W = rgb.shape[:2]
    if job.label_kind == "road_gt":
        road, valid = decode_road_gt(read_image(job.label_path))
        if road.shape != (H, W):
            raise KittiFormatError(job.label_path, f"ground truth {road.shape} does not match the image {H}x{W}")
        label = label_from_ground_truth(road, valid)
    elif job.label_kind == "mask":
        mask = read_image(job.label_path)
        if mask.shape[:2] != (H, W):
            raise KittiFormatError(job.label_path, f"road mask {mask.shape} does not match the image {H}x{W}")
        label = label_from_road_mask(mask)
    else:
        label = unknown_label(H, W)
    scans: list[tuple[np.ndarray, np.ndarray, Path]] = []
    cache: dict = {} if scan_cache is None else scan_cache
    if job.channels and job.channels[0]:
        for cands in job.channels:
            got = _read_channel(cands, skip_bad if scans else False, notes, cache)
            scans.append(got)
    elif not job.allow_missing_scans:
        raise KittiFormatError(
            job.image_path.parent.parent / "velodyne" / f"{job.frame_id}.bin",
            "velodyne scan not found (pass --allow-missing-scans to write the frame with empty LiDAR channels)",
        )
    else:
        notes.append(f"{job.frame_id}: no velodyne scan; LiDAR channels left empty")
    if scan_cache is not None:
        used = {str(path) for _, _, path in scans}
        for key in [k for k in scan_cache if k not in used]:
            del scan_cache[key]
    timings["reading"] = time.perf_counter() - t0
    cpu["reading"] = time.process_time() - c0

    P = velo_to_image_matrix(job.P2, job.R0_rect, job.Tr_velo_to_cam)
    T_cam_velo = np.asarray(job.R0_rect) @ np.asarray(job.Tr_velo_to_cam)
    prm = config.adi
    if not scans:
        zeros3 = np.zeros((H, W, 3), dtype=np.float32)
        return FrameRecord(
            rgb=rgb,
            adi=zeros3,
            adi_valid=np.zeros((H, W, 3), bool),
            depth=np.zeros((H, W)),
            normals=zeros3,
            normals_valid=np.zeros((H, W), bool),
            label=label,
            timestamp_ns=job.timestamp_ns,
            pose=job.pose,
            P2=job.P2,
            R0_rect=job.R0_rect,
            Tr_velo_to_cam=job.Tr_velo_to_cam,
            Tr_cam_to_road=job.Tr_cam_to_road,
            timings=timings,
            problems=notes,
            timings_cpu=cpu,
        )
    t1, c1 = time.perf_counter(), time.process_time()
    by_path: dict[str, object] = {}
    projections = []
    for pts, T, path in scans:
        key = str(path)
        if key not in by_path:
            by_path[key] = project_to_image(pts, P, H, W, T_t_s=T, min_depth=prm.min_depth)
        projections.append(by_path[key])
    timings["projection"] = time.perf_counter() - t1
    cpu["projection"] = time.process_time() - c1
    t2, c2 = time.perf_counter(), time.process_time()
    if config.adi_mode == "plard":
        img1, valid1 = plard_adi(scans[0][0], P, H, W, config.plard)
        adi = np.repeat(img1[..., None], 3, axis=2)
        adi_valid = np.repeat(valid1[..., None], 3, axis=2)
    elif config.adi_mode == "standard" or job.standard:
        adi, adi_valid = channels_adi([projections[0]] * 3, prm, np.float16)
    else:
        adi, adi_valid = channels_adi(projections, prm, np.float16)
    timings["adi"] = time.perf_counter() - t2
    cpu["adi"] = time.process_time() - c2
    t3, c3 = time.perf_counter(), time.process_time()
    unique = list({id(p): p for p in projections}.values())
    merged = merge_projections(unique)
    depth = depth_image(merged, np.float16)  # scattered straight into the cache's float16
    normals, normals_valid = normals_image(merged, T_cam_velo, config.normals, dtype=np.float16)
    timings["targets"] = time.perf_counter() - t3
    cpu["targets"] = time.process_time() - c3
    return FrameRecord(
        rgb=rgb,
        adi=adi.astype(np.float16, copy=False),
        adi_valid=adi_valid,
        depth=depth,
        normals=normals,
        normals_valid=normals_valid,
        label=label,
        timestamp_ns=job.timestamp_ns,
        pose=job.pose,
        P2=job.P2,
        R0_rect=job.R0_rect,
        Tr_velo_to_cam=job.Tr_velo_to_cam,
        Tr_cam_to_road=job.Tr_cam_to_road,
        timings=timings,
        problems=notes,
        timings_cpu=cpu,
    )


# ---- the write loop ---------------------------------------------------------------------------------------------
def _worker_run(job: FrameJob, config: PrepConfig, skip_bad: bool) -> tuple:
    """One frame in a worker process: (slot, record, None) or (slot, None, the reading error)."""
    try:
        return job.slot, compute_frame(job, config, skip_bad), None
    except KittiFormatError as exc:
        return job.slot, None, exc


def frame_handler(
    writer: CacheWriter, summary: RunSummary, skip_bad: bool, name_of: Callable[[int], str]
) -> Callable[[int, FrameRecord | None, Exception | None], None]:
    """``handle(slot, record, error)``: write a computed frame and account for it, or report/raise its error."""

    def handle(slot: int, rec: FrameRecord | None, err: Exception | None) -> None:
        if err is not None:
            if not skip_bad:
                raise err
            summary.skipped.append(name_of(slot))
            summary.problems.append(f"left out {name_of(slot)}: {err}")
            return
        tw = time.perf_counter()
        writer.write(slot, rec)
        rec.timings["hdf5_write"] = time.perf_counter() - tw
        for k, v in rec.timings.items():
            summary.stage_seconds[k] = summary.stage_seconds.get(k, 0.0) + v
        summary.problems.extend(rec.problems or [])
        summary.written += 1

    return handle


def run_jobs(
    jobs: list[FrameJob],
    writer: CacheWriter,
    config: PrepConfig,
    skip_bad: bool = False,
    workers: int = 1,
    progress: Callable[[int], object] | None = None,
    summary: RunSummary | None = None,
) -> RunSummary:
    """Compute the pending jobs (in order, or in a process pool) and write each frame as it arrives.

    An unreadable frame raises (the partial cache keeps every frame written so far) unless ``skip_bad``.
    """
    summary = summary or RunSummary(out=writer.out)
    pending = set(writer.pending())
    todo = [j for j in jobs if j.slot in pending]
    t_start = time.perf_counter()

    names = {j.slot: j.frame_id for j in todo}
    handle = frame_handler(writer, summary, skip_bad, names.__getitem__)
    bar_cm = progress(len(todo)) if progress is not None else nullcontext()
    try:
        with bar_cm as bar:
            _loop(todo, config, skip_bad, workers, handle, bar)
    finally:
        summary.seconds += time.perf_counter() - t_start
        writer.add_problems(summary.problems)
    return summary


def _loop(todo: list[FrameJob], config: PrepConfig, skip_bad: bool, workers: int, handle, bar) -> None:
    """Sequential or process-pool computation; ``handle(slot, record, error)`` runs in this process."""
    if workers <= 1:
        scan_cache: dict = {}
        for job in todo:
            try:
                rec = compute_frame(job, config, skip_bad, scan_cache)
            except KittiFormatError as exc:
                handle(job.slot, None, exc)
            else:
                handle(job.slot, rec, None)
            if bar is not None:
                bar.update(1)
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=die_with_parent) as pool:
        queue = list(reversed(todo))
        running = set()
        while queue or running:
            while queue and len(running) < 2 * workers:
                running.add(pool.submit(_worker_run, queue.pop(), config, skip_bad))
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                handle(*fut.result())
                if bar is not None:
                    bar.update(1)


# ---- raw drives ------------------------------------------------------------------------------------------------
def parse_frames(spec: str | None, n: int) -> range:
    """``A:B`` (Python slice semantics, either end optional) over a drive's n frames -> positions."""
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


def parse_shard(spec: str | None) -> tuple[int, int]:
    """``I/N`` -> (I, N) with 0 <= I < N."""
    if spec is None:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise ValueError(f"--shard must be I/N (e.g. 0/4), got {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard I/N needs 0 <= I < N, got {spec!r}")
    return i, n


def drive_poses(drive: RawDrive, source: str, timestamp_fallback: str = "none") -> tuple[np.ndarray, list[str]]:
    """T_world<-imu (N, 4, 4) of every scan from ``source``, and the problems met on the way."""
    if source == "groundtruth":
        gt = drive.groundtruth
        if gt is None:
            raise PipelineError(
                drive.path / "groundtruth" / "poses_imu.txt",
                "no ground-truth poses (pose source 'groundtruth' is for synthetic drives)",
            )
        return gt.poses_imu, []
    from adi_prep.navigation.poses import drive_inputs, estimate_scan_poses

    inp = drive_inputs(drive, timestamp_fallback=timestamp_fallback)
    res = estimate_scan_poses(
        inp.t_oxts,
        inp.records,
        inp.t_scans,
        source=source,
        scan_records=inp.scan_records if source == "oxts" else None,
        source_name=inp.source_name,
        t0_ns=inp.t0_ns,
    )
    return res.T_world_imu, list(inp.problems) + list(res.problems)


def _drive_calib(drive: RawDrive) -> dict:
    c = drive.calib
    return {
        "P2": c.P_rect_20,
        "R0_rect": c.R_rect_00,
        "Tr_velo_to_cam": c.T_cam0_velo_unrect,
        "T_velo_imu": c.T_velo_imu,
    }


def drive_frame_jobs(
    drive: RawDrive,
    positions: Iterable[int],
    poses: np.ndarray | None,
    config: PrepConfig,
    calib: dict | None = None,
    slots: Iterable[int] | None = None,
    frame_ids=None,
    labels: bool = True,
) -> list[FrameJob]:
    """Jobs of the given frame positions of a raw drive (channels per the start-of-drive rule)."""
    calib = calib or _drive_calib(drive)
    ids = drive.frame_ids
    stamps = scan_times(drive, config.timestamp_fallback).ns
    if len(stamps) != len(ids):
        raise PipelineError(drive.timestamps_path("velodyne"), f"{len(stamps)} scan times for {len(ids)} frames")
    gt = drive.groundtruth if labels else None
    jobs = []
    positions = list(positions)
    slots = list(range(len(positions))) if slots is None else list(slots)
    for slot, k in zip(slots, positions, strict=True):
        prev = previous_scan_indices(k, LAGS, first=0)
        channels = []
        for s0 in [k, *prev]:
            cands = []
            for s in range(s0, k + 1):
                T = np.eye(4) if s == k else relative_velo_transform(poses[k], poses[s], calib["T_velo_imu"])
                cands.append((drive.velodyne_path(int(ids[s])), T))
            channels.append(cands)
        label_kind, label_path = "none", None
        if gt is not None and gt.has_road_masks():
            label_kind, label_path = "mask", gt.road_mask_path(int(ids[k]))
        jobs.append(
            FrameJob(
                slot=slot,
                frame_id=f"{int(ids[k]):010d}" if frame_ids is None else frame_ids[slot],
                source=str(drive.path),
                category="",
                image_path=drive.image_path(int(ids[k])),
                channels=channels,
                P2=calib["P2"],
                R0_rect=calib["R0_rect"],
                Tr_velo_to_cam=calib["Tr_velo_to_cam"],
                Tr_cam_to_road=calib.get("Tr_cam_to_road"),
                label_kind=label_kind,
                label_path=label_path,
                pose=None if poses is None else poses[k],
                timestamp_ns=int(stamps[k]),
            )
        )
    return jobs


def run_kitti(
    drive_path: str | Path,
    out: str | Path,
    config: PrepConfig,
    frames: str | None = None,
    shard: str | None = None,
    workers: int = 1,
    skip_bad: bool = False,
    overwrite: bool = False,
    progress=None,
    compression: str = "lzf",
) -> RunSummary:
    """`adi-prep kitti`: one raw drive -> one cache."""
    try:
        drive = RawDrive(drive_path)
        n = len(drive)
    except KittiFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    if n == 0:
        raise PipelineError(drive.path, "the drive has no frames")
    positions = list(parse_frames(frames, n))
    si, sn = parse_shard(shard)
    positions = [p for p in positions if p % sn == si]  # frame k (drive position) belongs to shard k mod N
    if not positions:
        raise PipelineError(drive.path, f"no frames selected (frames {frames!r}, shard {shard!r})")
    first_image = drive.image_path(int(drive.frame_ids[positions[0]]))
    try:
        H, W = _png_size(first_image)  # the header only: a bad first frame is handled like the others
    except FileNotFoundError:
        raise PipelineError(first_image, "image not found") from None
    except OSError as exc:
        raise PipelineError(first_image, f"cannot read the image ({exc})") from None
    problems: list[str] = []
    # poses are needed in every ADI mode: the depth/normal targets aggregate t, t-1, t-2 in frame t
    try:
        poses, problems = drive_poses(drive, config.pose_source, config.timestamp_fallback)
        st = scan_times(drive, config.timestamp_fallback)
    except KittiFormatError as exc:
        raise PipelineError(exc.path, exc.problem) from None
    for p in st.problems:
        if p not in problems:
            problems.append(p)
    if len(poses) != n:
        raise PipelineError(drive.path, f"{len(poses)} poses from source {config.pose_source!r} for {n} scans")
    jobs = drive_frame_jobs(drive, positions, poses, config)
    params = config.to_dict() | {
        "scan_time_source": st.source,
        "timestamp_fallback": config.timestamp_fallback,
        "drive": str(Path(drive_path).resolve()),
        "frames": frames or ":",
        "shard": f"{si}/{sn}",
        "compression": compression or "none",
    }
    writer = CacheWriter(
        out,
        [j.frame_id for j in jobs],
        [j.source for j in jobs],
        ["" for _ in jobs],
        H,
        W,
        params,
        {"drive": str(Path(drive_path).resolve())},
        overwrite=overwrite,
        compression=compression,
    )
    summary = RunSummary(
        out=Path(out), total=len(jobs), resumed=writer.resumed, problems=list(problems), up_to_date=writer.up_to_date
    )
    summary.notes += writer.notes
    if writer.retrying:
        summary.notes.append(
            f"{len(writer.retrying)} frame(s) left out by an earlier --skip-bad run are tried again "
            f"({', '.join(writer.retrying[:5])}{' ...' if len(writer.retrying) > 5 else ''})"
        )
    if writer.up_to_date:
        return summary
    try:
        run_jobs(jobs, writer, config, skip_bad=skip_bad, workers=workers, progress=progress, summary=summary)
        writer.finalize()
    finally:
        writer.close()
    summary.total = len(jobs) - len(summary.skipped)
    return summary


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


def _png_size(path: Path) -> tuple[int, int]:
    """(H, W) from a PNG header (no decoding); falls back to decoding for other files."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n":
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    img = read_image(path)
    return img.shape[0], img.shape[1]


def run_road(
    road_root: str | Path,
    out: str | Path,
    split: str,
    config: PrepConfig,
    raw_root: str | Path | None = None,
    mapping: str | Path | None = None,
    shard: str | None = None,
    workers: int = 1,
    skip_bad: bool = False,
    overwrite: bool = False,
    allow_missing_scans: bool = False,
    progress=None,
    compression: str = "lzf",
) -> RunSummary:
    """`adi-prep road`: one split of the road benchmark -> one cache."""
    if split not in ROAD_SPLITS:
        raise ValueError(f"split must be one of {ROAD_SPLITS}, got {split!r}")
    if (raw_root is None) != (mapping is None):
        raise PipelineError(Path(mapping or raw_root), "--raw-root and --mapping go together")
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
    sizes = []
    for f in frames:
        try:
            sizes.append(_png_size(f.image_path))
        except OSError as exc:
            raise PipelineError(f.image_path, f"cannot read the image ({exc})") from None
    H, W = max(s[0] for s in sizes), max(s[1] for s in sizes)
    drives: dict[str, tuple[RawDrive, np.ndarray]] = {}
    jobs: list[FrameJob] = []
    n_temporal = 0
    for slot, f in enumerate(frames):
        try:
            c = f.calib
        except KittiFormatError as exc:
            if not skip_bad:
                raise PipelineError(exc.path, exc.problem) from None
            problems.append(f"left out {f.name}: {exc}")
            continue
        calib = {
            "P2": c.P2,
            "R0_rect": c.R0_rect_4x4,
            "Tr_velo_to_cam": c.Tr_velo_to_cam_4x4,
            "Tr_cam_to_road": c.Tr_cam_to_road_4x4,
            "T_velo_imu": c.Tr_imu_to_velo_4x4,
        }
        label_kind = "road_gt" if f.has_ground_truth else "none"
        entry = mapping_d.get((kitti_split, f.name))
        job = None
        if entry is not None:
            rel, index = entry
            key = str(Path(raw_root) / rel)
            try:
                if key not in drives:
                    drive = RawDrive(key)
                    poses, probs = drive_poses(drive, config.pose_source, config.timestamp_fallback)
                    problems += [p for p in probs if p not in problems]
                    drives[key] = (drive, poses)
                drive, poses = drives[key]
                pos = int(np.flatnonzero(drive.frame_ids == index)[0]) if np.any(drive.frame_ids == index) else -1
                if pos < 0:
                    raise PipelineError(drive.path, f"frame {index} (mapped from {f.name}) not in the drive")
            except KittiFormatError as exc:
                raise PipelineError(exc.path, exc.problem) from None
            job = drive_frame_jobs(
                drive, [pos], poses, config, calib=calib, slots=[slot], frame_ids={slot: f.name}, labels=False
            )[0]
            job.source, job.category = str(dataset.split_dir), f.category
            job.image_path = f.image_path
            job.label_kind, job.label_path = label_kind, f.gt_path
            n_temporal += 1
        if job is None:
            vp = f.velodyne_path
            channels = [[(vp, np.eye(4))]] if vp is not None else []
            job = FrameJob(
                slot=slot,
                frame_id=f.name,
                source=str(dataset.split_dir),
                category=f.category,
                image_path=f.image_path,
                channels=channels,
                P2=calib["P2"],
                R0_rect=calib["R0_rect"],
                Tr_velo_to_cam=calib["Tr_velo_to_cam"],
                Tr_cam_to_road=calib["Tr_cam_to_road"],
                label_kind=label_kind,
                label_path=f.gt_path,
                standard=True,
                allow_missing_scans=allow_missing_scans,
            )
            if vp is None and not allow_missing_scans and not skip_bad:
                raise PipelineError(
                    f.velodyne_candidates[0],
                    f"velodyne scan of {f.name} not found (nor {f.velodyne_candidates[1]}); pass "
                    "--allow-missing-scans to write the frame with empty LiDAR channels, or "
                    "--skip-bad to leave it out",
                )
        jobs.append(job)
    params = config.to_dict() | {
        "road_root": str(Path(road_root).resolve()),
        "split": split,
        "split_rule": f"train: index <= {TRAIN_MAX_INDEX} per category (first "
        f"{TRAIN_FRACTION:.0%} where no index > {TRAIN_MAX_INDEX}), "
        "val: the rest, test: data_road/testing",
        "raw_root": str(Path(raw_root).resolve()) if raw_root else None,
        "mapping": str(Path(mapping).resolve()) if mapping else None,
        "shard": f"{si}/{sn}",
        "allow_missing_scans": allow_missing_scans,
        "compression": compression or "none",
    }
    writer = CacheWriter(
        out,
        [f.name for f in frames],
        [str(dataset.split_dir)] * len(frames),
        [f.category for f in frames],
        H,
        W,
        params,
        {"road_root": str(Path(road_root).resolve()), "raw_drives": sorted(drives)},
        overwrite=overwrite,
        compression=compression,
    )
    summary = RunSummary(
        out=Path(out), total=len(frames), resumed=writer.resumed, problems=problems, up_to_date=writer.up_to_date
    )
    summary.notes += writer.notes
    if writer.retrying:
        summary.notes.append(
            f"{len(writer.retrying)} frame(s) left out by an earlier --skip-bad run are tried again "
            f"({', '.join(writer.retrying[:5])}{' ...' if len(writer.retrying) > 5 else ''})"
        )
    if n_temporal and config.adi_mode == "temporal":
        summary.notes.append(
            f"{n_temporal} of {len(frames)} frames with 3-channel ADIs through the mapping, the rest standard ADIs"
        )
    if writer.up_to_date:
        return summary
    try:
        run_jobs(jobs, writer, config, skip_bad=skip_bad, workers=workers, progress=progress, summary=summary)
        writer.finalize()
    finally:
        writer.close()
    summary.total = len(frames) - len(summary.skipped) - (len(frames) - len(jobs))
    return summary
