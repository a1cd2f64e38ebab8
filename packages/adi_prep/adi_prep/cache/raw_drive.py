"""Raw drive -> cache: frame selection, poses, the jobs of a drive and `adi-prep kitti` (run_kitti)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from adi_prep.cache.jobs import LAGS, FrameJob, PipelineError, PrepConfig, RunSummary, png_size
from adi_prep.cache.runner import run_jobs
from adi_prep.cache.writer import CacheWriter
from adi_prep.geometry.transforms import previous_scan_indices, relative_velo_transform
from adi_prep.readers import (
    KittiFormatError,
    RawDrive,
)
from adi_prep.readers.scan_times import scan_times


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
        H, W = png_size(first_image)  # the header only: a bad first frame is handled like the others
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
