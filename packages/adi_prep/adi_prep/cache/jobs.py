"""Preprocessing configuration and records: PrepConfig (the cache's params), RunOptions (how a run goes),
FrameCalib, FrameJob, RunSummary; parse_shard, which every cache command shares."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Literal

import numpy as np

from adi_prep.adi.formula import AdiParams
from adi_prep.adi.multi import ADI_MODES
from adi_prep.adi.plard import PlardParams
from adi_prep.adi.targets import (
    NormalParams,
)
from adi_prep.base.progress import Progress
from adi_prep.cache.writer import CacheError
from adi_prep.readers.scan_times import TIMESTAMP_FALLBACKS
from adi_prep.sources.protocol import FrameReader
from adi_prep.sources.record import CameraRecord

#: smoother / filter: the INS/GNSS filter (RTS-smoothed or forward); oxts: an INS solution itself; groundtruth:
#: the synthetic world's true poses; given: poses the input carries (a rig's poses.txt, a bag's odometry);
#: none: no poses (an input without navigation records): every frame from its own scan alone, the standard or
#: PLARD ADI and single-scan depth / normal targets
POSE_SOURCES = ("smoother", "filter", "oxts", "groundtruth", "given", "none")
LAGS = (1, 2)


class PipelineError(CacheError):
    """Bad input for a preprocessing run; the message starts with the offending path."""


@dataclass(frozen=True)
class PrepConfig:
    """Every parameter that changes the cache's content (stored as the cache's ``params``)."""

    adi_mode: Literal["temporal", "standard", "plard"] = "temporal"
    pose_source: Literal["smoother", "filter", "oxts", "groundtruth", "given", "none"] = "smoother"
    # scan times when velodyne_points/timestamps.txt is bad: 'none' stops, 'oxts' takes the synced OXTS stamps
    # (readers.scan_times; a missing file always falls back to them, reported)
    timestamp_fallback: Literal["none", "oxts"] = "none"
    # motion-compensate every scan to its reference time with the drive's poses (geometry.deskew): off by
    # default, the alignment check on real 2011_09_26_0052 shows no gain at its 2.5 m/s (docs/alignment.md)
    deskew: bool = False
    adi: AdiParams = field(default_factory=AdiParams)
    normals: NormalParams = field(default_factory=NormalParams)
    plard: PlardParams = field(default_factory=PlardParams)

    def __post_init__(self) -> None:
        if self.adi_mode not in ADI_MODES:
            raise ValueError(f"adi mode must be one of {ADI_MODES}, got {self.adi_mode!r}")
        if self.pose_source not in POSE_SOURCES:
            raise ValueError(f"pose source must be one of {POSE_SOURCES}, got {self.pose_source!r}")
        if self.pose_source == "none" and self.deskew:
            raise ValueError("pose source 'none' has no motion to deskew the scans with (--deskew needs poses)")
        if self.pose_source == "none" and self.adi_mode == "temporal":
            raise ValueError(
                "pose source 'none' registers no earlier scans: the temporal ADI needs poses (--adi standard or "
                "plard take each frame's own scan alone)"
            )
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
            "deskew": self.deskew,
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
            deskew=bool(params.get("deskew", False)),
            adi=sub("adi_", AdiParams),
            normals=sub("normals_", NormalParams),
            plard=sub("plard_", PlardParams),
        )
    except TypeError as exc:
        raise ValueError(f"preprocessing parameters do not fit this version: {exc}") from None


@dataclass(frozen=True)
class RunOptions:
    """How a cache command runs, the same for kitti, road and cityscapes (none of it changes a frame's content)."""

    shard: str | None = None  # 'I/N': every N-th frame from the I-th (parse_shard); recorded in the params
    workers: int = 1  # worker processes computing frames (1: in this process)
    skip_bad: bool = False  # an unreadable frame is reported and left out instead of stopping the run
    overwrite: bool = False  # replace a cache (or partial) written with other parameters or frames
    compression: str = "lzf"  # the frames' HDF5 filter: lzf, gzip or '' (none)
    progress: Progress | None = None  # base.progress: progress('frames', n) -> a bar with update(1)


@dataclass(frozen=True)
class FrameCalib:
    """The calibration of one frame: what the cache stores as ``calib/*`` and the IMU -> Velodyne transform."""

    P2: np.ndarray  # 3x4 rectified camera 2 projection
    R0_rect: np.ndarray  # 4x4 rectifying rotation
    Tr_velo_to_cam: np.ndarray  # 4x4 Velodyne -> (unrectified) camera 0
    Tr_cam_to_road: np.ndarray | None = None  # 4x4 rectified camera -> road plane (road benchmark frames only)
    T_velo_imu: np.ndarray | None = None  # 4x4 IMU -> Velodyne, for the transforms between scans (not stored)

    @classmethod
    def from_camera(cls, c: CameraRecord) -> FrameCalib:
        """A source's camera record."""
        return cls(
            P2=c.P_rect,
            R0_rect=c.R_rect,
            Tr_velo_to_cam=c.T_cam_lidar,
            Tr_cam_to_road=c.T_road_cam,
            T_velo_imu=c.T_lidar_imu,
        )


@dataclass
class FrameJob:
    """One frame to compute: everything a worker needs, small and picklable."""

    slot: int
    frame_id: str
    source: str
    category: str
    image: str  # the reader's key of the image
    # channel k (0 = t): candidate (scan key, T_lidar(t)<-lidar(s)) in order of preference; [] = no scan
    channels: list[list[tuple[str, np.ndarray]]]
    calib: FrameCalib
    reader: FrameReader  # reads the keys (adi_prep.sources: the source's reader)
    label: str | None = None  # the reader's key of the label (None: unlabelled)
    pose: np.ndarray | None = None
    timestamp_ns: int = 0
    standard: bool = False  # no temporal channels available (road frame without mapping): standard ADI
    allow_missing_scans: bool = False
    missing_scan: str = ""  # where the frame's scan was looked for (the error of a frame without one)
    drive_image_size: tuple[int, int] | None = None  # sequences: (H, W) every image of the sequence must have
    # --deskew: scan key -> the scanner's (vx, vy, vz, wx, wy, wz) over its rotation (geometry.deskew)
    twists: dict[str, tuple[float, ...]] | None = None
    scan_period_s: float = 0.1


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
