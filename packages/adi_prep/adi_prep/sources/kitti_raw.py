"""KITTI raw drives as a source: ``<date>/<date>_drive_<NNNN>_sync`` (readers.raw), OXTS as the INS solution.

Frames are the drive's scans (id = the scan's number, %010d) with their Velodyne stamps (readers.scan_times:
the synced OXTS stamps in their place where the file is missing, or bad under ``timestamp_fallback='oxts'``);
images of camera 2 (rectified by KITTI); labels from the synthetic world's road masks where the drive has them;
navigation: the 100 Hz extract OXTS when the drive has one, else its 10 Hz synced packets, and the ground-truth
poses of a synthetic drive.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from adi_prep.adi.targets import label_from_ground_truth, label_from_road_mask
from adi_prep.readers.calib import RawCalib
from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.images import png_size, read_image
from adi_prep.readers.raw import RawDrive, is_raw_drive
from adi_prep.readers.road import decode_road_gt
from adi_prep.readers.scan_times import TIMESTAMP_FALLBACKS, ScanTimes, scan_times
from adi_prep.readers.velodyne import read_velodyne_bin
from adi_prep.sources.record import CameraRecord, FrameRef, GivenPoses, InsSolution, NavigationRecords
from adi_prep.sources.registry import SourceKind

LABEL_KINDS = ("mask", "road_gt")


@dataclass(frozen=True)
class KittiFiles:
    """The reader of KITTI files: keys are paths (scans .bin, images .png; labels a road mask or, for
    ``label_kind='road_gt'``, the road benchmark's ground-truth PNG)."""

    label_kind: str = "mask"

    def read_scan(self, key: str) -> np.ndarray:
        """The points of a velodyne .bin file."""
        return read_velodyne_bin(key)

    def read_point_times(self, key: str) -> None:
        """KITTI's .bin scans have no point times (deskew takes them from the azimuth)."""
        return None

    def read_image(self, key: str) -> np.ndarray:
        """An image file as RGB."""
        return read_image(key)

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) from the file's header."""
        return png_size(key)

    def read_label(self, key: str, H: int, W: int) -> np.ndarray:
        """The training label of a road mask (0 / 255 PNG) or of a road benchmark ground truth."""
        image = read_image(key)
        if self.label_kind == "road_gt":
            road, valid = decode_road_gt(image)
            if road.shape != (H, W):
                raise InputFormatError(key, f"ground truth {road.shape} does not match the image {H}x{W}")
            return label_from_ground_truth(road, valid)
        if image.shape[:2] != (H, W):
            raise InputFormatError(key, f"road mask {image.shape} does not match the image {H}x{W}")
        return label_from_road_mask(image)


class KittiRawSource:
    """A KITTI raw drive (module docstring); ``timestamp_fallback`` as in readers.scan_times."""

    kind = "kitti"

    def __init__(self, path: str | Path, timestamp_fallback: str = "none") -> None:
        if timestamp_fallback not in TIMESTAMP_FALLBACKS:
            raise ValueError(f"timestamp fallback must be one of {TIMESTAMP_FALLBACKS}, got {timestamp_fallback!r}")
        self.drive = RawDrive(path)
        self.location = str(self.drive.path)
        self.timestamp_fallback = timestamp_fallback

    @cached_property
    def times(self) -> ScanTimes:
        """The scans' times (read once)."""
        return scan_times(self.drive, self.timestamp_fallback)

    def frames(self) -> list[FrameRef]:
        """One frame per scan."""
        d = self.drive
        ids = d.frame_ids
        stamps = self.times.ns
        if len(stamps) != len(ids):
            raise InputFormatError(d.timestamps_path("velodyne"), f"{len(stamps)} scan times for {len(ids)} frames")
        gt = d.groundtruth
        masks = gt is not None and gt.has_road_masks()
        out = []
        for k, i in enumerate(int(x) for x in ids):
            label = str(gt.road_mask_path(i)) if masks and gt is not None else None
            out.append(FrameRef(f"{i:010d}", int(stamps[k]), str(d.velodyne_path(i)), str(d.image_path(i)), label))
        return out

    def camera(self) -> CameraRecord:
        """Camera 2 of the drive's calibration."""
        return self.camera_of(self.drive.calib)

    @staticmethod
    def camera_of(c: RawCalib) -> CameraRecord:
        """Camera 2 of a raw calibration: P_rect_02, R_rect_00, velodyne -> camera 0, IMU -> velodyne."""
        return CameraRecord(
            P_rect=c.P_rect_20, R_rect=c.R_rect_00, T_cam_lidar=c.T_cam0_velo_unrect, T_lidar_imu=c.T_velo_imu
        )

    def navigation(self) -> NavigationRecords:
        """The OXTS packets as the INS solution (extract preferred), and the ground truth of a synthetic drive."""
        d = self.drive
        nav = NavigationRecords()
        gt = d.groundtruth
        if gt is not None:
            nav.given["groundtruth"] = GivenPoses(self.times.ns, gt.poses_imu, "groundtruth")
        synced = d.oxts
        ext = d.extract_oxts()
        series = ext if ext is not None and len(ext) >= 2 else synced
        nav.ins = InsSolution(series.timestamps_ns, series.records, synced.records, str(series.source))
        nav.problems = list(series.problems) + list(self.times.problems)
        if len(self.times.ns) != len(synced):
            nav.problems.append(f"{d.path}: {len(self.times.ns)} scan stamps for {len(synced)} synced OXTS records")
        return nav

    def reader(self) -> KittiFiles:
        """Paths as keys; labels are road masks."""
        return KittiFiles("mask")

    def problems(self) -> list[str]:
        """The scan times' problems (e.g. OXTS stamps in place of the Velodyne's)."""
        return list(self.times.problems)

    def cache_params(self) -> dict:
        """Where the scan times came from, the fallback and the drive's absolute path."""
        return {
            "scan_time_source": self.times.source,
            "timestamp_fallback": self.timestamp_fallback,
            "drive": str(Path(self.location).resolve()),
        }

    def cache_attrs(self) -> dict:
        """``drive``: the drive's absolute path."""
        return {"drive": str(Path(self.location).resolve())}

    def describe(self) -> tuple[str, list[str]]:
        """readers.summary's description of the drive and the problems it found."""
        from adi_prep.readers.summary import describe_raw_drive

        return describe_raw_drive(self.drive)


def _open(path: Path, options: Mapping[str, Any]) -> KittiRawSource:
    return KittiRawSource(path, **options)


KIND = SourceKind(
    name="kitti",
    summary="a KITTI raw drive folder (<date>_drive_<NNNN>_sync): OXTS, velodyne_points, image_02, calibration",
    detect=is_raw_drive,
    open=_open,
    options=("timestamp_fallback",),
)
