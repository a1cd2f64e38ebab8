"""The neutral records every input source gives (docs/own_data.md): frames, one camera, navigation records.

Naming scheme (the same for every source, docs/architecture.md): ``T_a_b`` maps coordinates in frame b into
frame a; ``lidar`` is the scanner's frame (KITTI: the Velodyne), ``cam`` the camera's (unrectified) optical frame
(x right, y down, z forward), ``imu`` the navigation body frame whose poses ``T_world_imu`` the navigation stage
estimates; images are given for the rectified pinhole camera ``P_rect @ R_rect`` (a source whose camera has
distortion undistorts its images before giving them, and says so in ``distortion``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from adi_prep.sources.protocol import FrameReader, Source


@dataclass(frozen=True)
class CameraRecord:
    """The camera a source's images come from, and where it sits relative to the LiDAR and the IMU."""

    P_rect: np.ndarray  # (3, 4) rectified projection (pixels <- rectified camera frame)
    R_rect: np.ndarray  # (4, 4) rectifying rotation (rectified camera <- camera); identity for one camera
    T_cam_lidar: np.ndarray  # (4, 4) camera <- LiDAR
    T_lidar_imu: np.ndarray | None = None  # (4, 4) LiDAR <- IMU (needed to move earlier scans into scan t)
    image_size: tuple[int, int] | None = None  # (H, W) of every image; None: taken from the first image
    K: np.ndarray | None = None  # (3, 3) intrinsics of the raw (distorted) images, when they differ from P_rect
    distortion_model: str = "none"  # of the raw images: 'none', 'plumb_bob' (OpenCV k1 k2 p1 p2 k3), 'equidistant'
    distortion: tuple[float, ...] = ()  # the model's coefficients (the images given are already undistorted)
    T_road_cam: np.ndarray | None = None  # (4, 4) road plane <- rectified camera (KITTI road's Tr_cam_to_road; BEV)


@dataclass(frozen=True)
class FrameRef:
    """One frame of a source: its id in the cache, its scan time and the keys its reader reads it by."""

    frame_id: str
    t_ns: int  # the scan's reference time (ns); the frame's timestamp in the cache
    scan: str | None  # the reader's key of the scan (None: a frame without a scan)
    image: str  # the reader's key of the image
    label: str | None = None  # the reader's key of the road label (None: unlabelled, all 255 in the cache)


@dataclass(frozen=True)
class GivenPoses:
    """Poses a source carries (ground truth, a poses.txt, an odometry topic): T_world<-imu at times t_ns."""

    t_ns: np.ndarray  # (M,) int64, increasing
    T_world_imu: np.ndarray  # (M, 4, 4)
    name: str = "given"  # the pose source that selects them ('groundtruth' for the synthetic world's truth)


@dataclass(frozen=True)
class ImuGnss:
    """A raw IMU and a GNSS receiver (navigation.gnss_ins): the loosely coupled filter and smoother run on them."""

    t_imu_ns: np.ndarray  # (K,) int64
    gyro: np.ndarray  # (K, 3) rad/s, IMU axes x forward, y left, z up (REP 103)
    accel: np.ndarray  # (K, 3) m/s^2, specific force, same axes
    t_fix_ns: np.ndarray  # (F,) int64
    lat_deg: np.ndarray  # (F,)
    lon_deg: np.ndarray  # (F,)
    alt_m: np.ndarray  # (F,) ellipsoidal height
    cov_enu: np.ndarray  # (F, 3, 3) m^2, NaN where the receiver gives none
    status: np.ndarray  # (F,) int, < 0: no fix (NavSatStatus)
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # IMU -> antenna in the IMU axes (x fwd, y left, z up)
    # the IMU's mounting: vehicle (x forward, y left, z up) <- IMU axes (3x3); None: the IMU's axes are the vehicle's
    R_vehicle_imu: np.ndarray | None = None
    name: str = "IMU + GNSS"  # where the records come from, for the reports


@dataclass(frozen=True)
class InsSolution:
    """An INS/GNSS unit's own solution with its IMU, as OXTS packets (readers.oxts.OXTS_DTYPE; the filter takes
    the IMU as its input and the solution as aiding, navigation.ins_gnss)."""

    t_ns: np.ndarray  # (M,) int64 stamps of ``records``
    records: np.ndarray  # (M,) OXTS_DTYPE packets (e.g. KITTI's 100 Hz extract, or its 10 Hz synced packets)
    records_at_scans: np.ndarray | None = None  # (N,) one packet per frame when the unit was synced to the scans
    name: str = "INS"  # where the packets come from, for the reports


@dataclass
class NavigationRecords:
    """What a source gives the navigation stage; each part optional (a pose source names the part it uses)."""

    given: dict[str, GivenPoses] = field(default_factory=dict)  # pose source name -> poses
    ins: InsSolution | None = None
    imu_gnss: ImuGnss | None = None
    problems: list[str] = field(default_factory=list)  # found while reading them


@dataclass(frozen=True)
class SequenceContext:
    """Where a frame of a set was taken in a sequence: its earlier scans come from there (temporal ADI)."""

    source: Source  # the sequence's source
    frames: list[FrameRef]  # the sequence's frames
    poses: np.ndarray  # (N, 4, 4) T_world<-imu of the sequence's frames
    position: int  # the frame's position in the sequence


@dataclass(frozen=True)
class SetFrame:
    """One frame of a set of independent frames (a benchmark split): its own camera, its scan (or none) and,
    where known, the sequence it was taken from."""

    slot: int  # its row in the cache
    ref: FrameRef
    camera: CameraRecord
    category: str = ""
    context: SequenceContext | None = None  # None: its own scan only (standard ADI)
    scan_hint: str = ""  # where its scan was looked for (the error of a frame without one)


@dataclass(frozen=True)
class FrameSetRun:
    """What reading a set depends on: the ADI mode, the poses of the sequences, bad frames, the shard."""

    adi_mode: str = "temporal"
    pose_source: str = "smoother"
    timestamp_fallback: str = "none"
    skip_bad: bool = False  # a frame that cannot be read is left out and reported instead of an error
    shard: tuple[int, int] = (0, 1)  # (I, N): every N-th frame of the set from the I-th


@dataclass
class FrameSet:
    """A set of independent frames as the cache runner takes it: every row's name and category (rows left out
    while reading stay empty), the frames that can be computed, their reader and what the cache records."""

    location: str
    names: list[str]
    categories: list[str]
    frames: list[SetFrame]
    reader: FrameReader  # the reader of the frames
    image_size: tuple[int, int]  # (H, W) of the cache: the largest image of the set
    params: dict  # the cache's params beyond the preprocessing's own, in order
    attrs: dict  # root attributes: where the frames came from
    allow_missing_scans: bool = False  # a frame without a scan is written with empty LiDAR channels
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
