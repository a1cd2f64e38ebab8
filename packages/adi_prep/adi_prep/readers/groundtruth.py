"""Ground truth of a synthetic drive (docs/architecture.md): ``<drive>/groundtruth/`` with poses, biases, masks.

poses_imu.txt (T_world<-imu per scan), poses_imu_100hz.txt + timestamps_100hz.txt (the same at the 100 Hz OXTS
epochs), imu_biases.txt ('accel_bias: 3 numbers' m/s^2, 'gyro_bias: 3 numbers' rad/s, KITTI body axes) and
road_mask/NNNNNNNNNN.png (uint8 0/255, 255 = road).  World = local ENU plane at the first scan's IMU position.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from adi_prep.readers.calib import calib_matrix, read_calib_file
from adi_prep.readers.errors import KittiFormatError, KittiMissingError
from adi_prep.readers.images import decode_image
from adi_prep.readers.poses import read_poses_txt
from adi_prep.readers.timestamps import read_timestamps

GT_DIR = "groundtruth"


@dataclass(eq=False)
class GroundTruth:
    """True poses, biases and road masks of a synthetic drive (fields are None where the file is absent)."""

    root: Path
    poses_imu: np.ndarray  # (N, 4, 4) T_world<-imu per scan
    poses_imu_100hz: np.ndarray | None  # (M, 4, 4)
    timestamps_100hz_ns: np.ndarray | None  # (M,) int64
    accel_bias: np.ndarray | None  # (3,) m/s^2
    gyro_bias: np.ndarray | None  # (3,) rad/s

    def road_mask_path(self, i: int) -> Path:
        """Path of frame ``i``'s road mask PNG."""
        return self.root / "road_mask" / f"{int(i):010d}.png"

    def has_road_masks(self) -> bool:
        """Whether the road_mask folder exists."""
        return (self.root / "road_mask").is_dir()

    def road_mask(self, i: int) -> np.ndarray:
        """Frame ``i``'s true road mask -> (H, W) bool; a file that is not a uint8 0/255 grey PNG raises."""
        path = self.road_mask_path(i)
        if not path.is_file():
            raise KittiMissingError(path, "road mask not found")
        img = decode_image(path, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise KittiFormatError(path, "cannot be decoded as an image")
        if img.ndim != 2 or img.dtype != np.uint8:
            raise KittiFormatError(path, f"road mask must be a uint8 grey image, got {img.dtype} {img.shape}")
        if not np.isin(img, (0, 255)).all():
            raise KittiFormatError(path, "road mask values must be 0 or 255")
        return img == 255


def load_groundtruth(gt_dir: str | Path) -> GroundTruth:
    """Read a drive's groundtruth/ folder; poses_imu.txt is required, the other files are optional."""
    gt_dir = Path(gt_dir)
    poses = read_poses_txt(gt_dir / "poses_imu.txt")
    poses_100 = stamps_100 = None
    p100 = gt_dir / "poses_imu_100hz.txt"
    t100 = gt_dir / "timestamps_100hz.txt"
    if p100.is_file() or t100.is_file():
        poses_100 = read_poses_txt(p100)
        stamps_100 = read_timestamps(t100)
        if stamps_100.size != poses_100.shape[0]:
            raise KittiFormatError(t100, f"{stamps_100.size} timestamp lines but {poses_100.shape[0]} poses in {p100}")
    accel = gyro = None
    biases = gt_dir / "imu_biases.txt"
    if biases.is_file():
        values = read_calib_file(biases, required=("accel_bias", "gyro_bias"))
        accel = calib_matrix(values, "accel_bias", (3,), biases)
        gyro = calib_matrix(values, "gyro_bias", (3,), biases)
    return GroundTruth(
        root=gt_dir,
        poses_imu=poses,
        poses_imu_100hz=poses_100,
        timestamps_100hz_ns=stamps_100,
        accel_bias=accel,
        gyro_bias=gyro,
    )
