"""A rig folder as a source (docs/own_data_rig.md): the data of a user's own car without ROS.

    rig.yaml        camera (size, K, distortion), extrinsics T_cam_lidar and T_lidar_imu (readers.rig_calib),
                    optionally a rectification (P_rect, R_rect) and poses_frame (imu or lidar)
    scans/          <t_ns>.bin | .pcd | .ply, the stamp in the name is the scan's reference time
    images/         <t_ns>.png | .jpg, the stamp is the exposure time
    labels/         <image stem>.png road masks (0 / 255), optional
    poses.txt       optional: KITTI form (12 numbers a line, one per scan) or TUM form (t x y z qx qy qz qw)
    imu.csv, gnss.csv   optional: a raw IMU and GNSS fixes with covariances (readers.rig_files)

Every scan is paired with the image nearest in time; a scan without an image within the tolerance is an error.
Images with distortion are undistorted with the rig's model (OpenCV plumb_bob / rational_polynomial, fisheye
equidistant) into the pinhole camera of the same K, so P_rect = [K | 0] and R_rect = I, unless rig.yaml gives a
rectification (images already rectified, e.g. a KITTI drive written as a rig folder).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adi_prep.adi.targets import label_from_road_mask
from adi_prep.readers.errors import InputFormatError, KittiMissingError
from adi_prep.readers.images import png_size, read_image
from adi_prep.readers.rig_calib import (
    CameraRig,
    Rectification,
    read_gnss_lever_arm,
    read_poses_frame,
    read_rectification,
    read_rig_yaml,
)
from adi_prep.readers.rig_files import (
    IMAGE_SUFFIXES,
    SCAN_SUFFIXES,
    read_gnss_csv,
    read_imu_csv,
    read_point_time_field,
    read_rig_poses,
    read_scan_file,
    stamped_files,
)
from adi_prep.sources.record import CameraRecord, FrameRef, GivenPoses, ImuGnss, NavigationRecords
from adi_prep.sources.registry import SourceKind

RIG_YAML = "rig.yaml"
#: a scan and an image further apart than this are not one frame (ms; the `rig --pair-tolerance` default): at
#: 15 m/s the car moves 0.3 m in 20 ms, more than the ADI's 3-D closeness threshold
DEFAULT_PAIR_TOLERANCE_MS = 20.0


@dataclass(frozen=True)
class RigFiles:
    """The reader of a rig folder's files: keys are paths; images and labels are undistorted with the rig's
    model into the pinhole camera of the same K, and must have rig.yaml's size."""

    height: int
    width: int
    K: tuple[float, ...] = ()  # row-major 3x3 of the raw images (empty: no distortion)
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()

    def read_scan(self, key: str) -> np.ndarray:
        """The points of a .bin, .pcd or .ply scan."""
        return read_scan_file(key)

    def read_point_times(self, key: str) -> np.ndarray | None:
        """A .pcd / .ply scan's per-point ``time`` field (s from the scan's stamp); None for .bin or without it."""
        return read_point_time_field(key)

    def _check_size(self, key: str, shape: tuple[int, ...], what: str) -> None:
        if tuple(shape[:2]) != (self.height, self.width):
            raise InputFormatError(
                key, f"{what} is {shape[1]}x{shape[0]}, rig.yaml's camera is {self.width}x{self.height}"
            )

    def _undistort(self, image: np.ndarray, interpolation: int, border: int) -> np.ndarray:
        """The image in the pinhole camera of the same K (cv2 undistortion maps of the rig's model)."""
        if self.distortion_model == "none":
            return image
        K = np.array(self.K, dtype=np.float64).reshape(3, 3)
        D = np.array(self.distortion, dtype=np.float64)
        size = (self.width, self.height)
        if self.distortion_model == "equidistant":
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, size, cv2.CV_32FC1)
        else:
            m1, m2 = cv2.initUndistortRectifyMap(K, D, np.eye(3), K, size, cv2.CV_32FC1)
        return cv2.remap(image, m1, m2, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    def read_image(self, key: str) -> np.ndarray:
        """An image file as RGB (grey images as three equal channels), undistorted."""
        image = read_image(key)
        self._check_size(key, image.shape, "the image")
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return self._undistort(image, cv2.INTER_LINEAR, 0)

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) from the file (a PNG's header), checked against rig.yaml."""
        if not Path(key).is_file():
            raise KittiMissingError(key, "image not found")
        size = png_size(key)
        self._check_size(key, size, "the image")
        return size

    def read_label(self, key: str, H: int, W: int) -> np.ndarray:
        """A road mask (0 / 255) as the training label, undistorted (outside the raw image: 255, unknown)."""
        mask = read_image(key)
        self._check_size(key, mask.shape, "the road mask")
        label = label_from_road_mask(mask)
        return self._undistort(label, cv2.INTER_NEAREST, 255)


def _pair(scan_t: np.ndarray, image_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every scan the index of the image nearest in time and |dt| (ns)."""
    j = np.clip(np.searchsorted(image_t, scan_t), 1, len(image_t) - 1) if len(image_t) > 1 else np.zeros_like(scan_t)
    if len(image_t) > 1:
        earlier = np.abs(scan_t - image_t[j - 1]) <= np.abs(image_t[j] - scan_t)
        j = np.where(earlier, j - 1, j)
    return j, np.abs(image_t[j] - scan_t)


class RigSource:
    """A rig folder (module docstring); ``pair_tolerance_ms``: the largest scan-to-image time difference."""

    kind = "rig"

    def __init__(self, path: str | Path, pair_tolerance_ms: float = DEFAULT_PAIR_TOLERANCE_MS) -> None:
        root = Path(path)
        if not root.is_dir():
            raise InputFormatError(root, "not a folder (a rig folder holds rig.yaml, scans/ and images/)")
        if not (root / RIG_YAML).is_file():
            raise KittiMissingError(root / RIG_YAML, "no rig.yaml: the rig folder's calibration is required")
        for sub in ("scans", "images"):
            if not (root / sub).is_dir():
                raise KittiMissingError(root / sub, f"no {sub}/ folder in the rig folder")
        if not pair_tolerance_ms > 0:
            raise ValueError(f"pair tolerance must be > 0 ms, got {pair_tolerance_ms}")
        self.root = root
        self.location = str(root.resolve())
        self.tolerance_ns = int(round(pair_tolerance_ms * 1e6))
        self.rig: CameraRig = read_rig_yaml(root / RIG_YAML)
        self.rectification: Rectification | None = read_rectification(root / RIG_YAML)
        if self.rig.T_cam_lidar is None:
            raise InputFormatError(root / RIG_YAML, "no T_cam_lidar (or T_cam_imu with T_lidar_imu): cannot project")

    @cached_property
    def _pairing(self) -> tuple[list[FrameRef], np.ndarray]:
        """The frames and each one's scan-to-image |dt| (ns)."""
        scan_t, scans = stamped_files(self.root / "scans", SCAN_SUFFIXES, "scan")
        image_t, images = stamped_files(self.root / "images", IMAGE_SUFFIXES, "image")
        if not len(scans):
            raise InputFormatError(self.root / "scans", "no scans")
        if not len(images):
            raise InputFormatError(self.root / "images", "no images")
        j, dt = _pair(scan_t, image_t)
        far = np.flatnonzero(dt > self.tolerance_ns)
        if len(far):
            k = int(far[0])
            raise InputFormatError(
                scans[k],
                f"no image within {self.tolerance_ns / 1e6:g} ms (nearest {images[j[k]].name}, "
                f"{dt[k] / 1e6:.3f} ms away; {len(far)} scan(s) without an image): raise the pair tolerance or "
                "remove the scan",
            )
        labels = self.root / "labels"
        frames = []
        for k, (t, scan) in enumerate(zip(scan_t, scans, strict=True)):
            image = images[j[k]]
            label = labels / f"{image.stem}.png"
            frames.append(FrameRef(f"{k:010d}", int(t), str(scan), str(image), str(label) if label.is_file() else None))
        return frames, dt

    def frames(self) -> list[FrameRef]:
        """One frame per scan, with the image nearest in time (id: the scan's position, %010d)."""
        return list(self._pairing[0])

    def camera(self) -> CameraRecord:
        """The pinhole camera of the undistorted images (or the rig's rectification) and the extrinsics."""
        rig = self.rig
        R_rect = np.eye(4)
        if self.rectification is not None:
            P, R_rect[:3, :3] = self.rectification.P_rect, self.rectification.R_rect
        else:
            P = np.hstack([rig.K, np.zeros((3, 1))])
        assert rig.T_cam_lidar is not None  # checked on opening
        return CameraRecord(
            P_rect=P,
            R_rect=R_rect,
            T_cam_lidar=rig.T_cam_lidar,
            T_lidar_imu=rig.T_lidar_imu,
            image_size=(rig.height, rig.width),
            K=rig.K,
            distortion_model=rig.distortion_model,
            distortion=tuple(float(x) for x in rig.D),
        )

    def reader(self) -> RigFiles:
        """Paths as keys; the rig's distortion for undistorting the images."""
        rig = self.rig
        K = tuple(float(x) for x in rig.K.reshape(-1)) if rig.distortion_model != "none" else ()
        return RigFiles(rig.height, rig.width, K, rig.distortion_model, tuple(float(x) for x in rig.D))

    def _given(self) -> GivenPoses:
        """poses.txt as T_world<-imu: one per scan (KITTI form) or at its own stamps (TUM form)."""
        path = self.root / "poses.txt"
        stamps, T = read_rig_poses(path)
        frames = self.frames()
        if stamps is None:
            if len(T) != len(frames):
                raise InputFormatError(path, f"{len(T)} poses for {len(frames)} scans (KITTI form: one per scan)")
            stamps = np.array([f.t_ns for f in frames], dtype=np.int64)
        if read_poses_frame(self.root / RIG_YAML) == "lidar":
            if self.rig.T_lidar_imu is None:
                raise InputFormatError(self.root / RIG_YAML, "poses_frame lidar needs T_lidar_imu")
            T = T @ self.rig.T_lidar_imu
        return GivenPoses(stamps, T, "given")

    def _imu_gnss(self) -> ImuGnss:
        """imu.csv and gnss.csv as a raw IMU and GNSS fixes."""
        t_imu, gyro, accel = read_imu_csv(self.root / "imu.csv")
        g = read_gnss_csv(self.root / "gnss.csv")
        return ImuGnss(t_imu, gyro, accel, g["t_ns"], g["lat_deg"], g["lon_deg"], g["alt_m"], g["cov_enu"],
                       g["status"], lever_arm_m=read_gnss_lever_arm(self.root / RIG_YAML),
                       name=f"{self.root}: imu.csv + gnss.csv")  # fmt: skip

    def navigation(self) -> NavigationRecords:
        """poses.txt as the 'given' poses, imu.csv + gnss.csv as a raw IMU and GNSS receiver (each optional)."""
        nav = NavigationRecords()
        if (self.root / "poses.txt").is_file():
            nav.given["given"] = self._given()
        has = [(self.root / f).is_file() for f in ("imu.csv", "gnss.csv")]
        if all(has):
            nav.imu_gnss = self._imu_gnss()
        elif any(has):
            one, other = ("imu.csv", "gnss.csv") if has[0] else ("gnss.csv", "imu.csv")
            nav.problems.append(f"{self.root / one}: not used without {other}")
        return nav

    def problems(self) -> list[str]:
        """Images paired with more than one scan."""
        frames = self.frames()
        reused = len(frames) - len({f.image for f in frames})
        return [f"{self.root / 'images'}: {reused} image(s) paired with two or more scans"] if reused else []

    def pairing(self) -> dict[str, float]:
        """The camera-LiDAR pairing: tolerance, largest and mean |dt| (ms)."""
        dt = self._pairing[1]
        return {"pair_tolerance_ms": self.tolerance_ns / 1e6, "pair_max_dt_ms": float(dt.max()) / 1e6,
                "pair_mean_dt_ms": float(dt.mean()) / 1e6}  # fmt: skip

    def cache_params(self) -> dict:
        """The rig folder's path, the pairing and the undistortion applied."""
        return {"rig": self.location, "undistorted": self.rig.distortion_model, **self.pairing()}

    def cache_attrs(self) -> dict:
        """``drive``: the rig folder's absolute path (the input's path, as for every source)."""
        return {"drive": self.location}

    def describe(self) -> tuple[str, list[str]]:
        """What the folder holds and what `adi-prep rig` would use."""
        from adi_prep.sources.rig_summary import describe_rig

        return describe_rig(self)


def is_rig_folder(path: Path) -> bool:
    """A folder with a rig.yaml and a scans/ folder."""
    return path.is_dir() and (path / RIG_YAML).is_file() and (path / "scans").is_dir()


def _open(path: Path, options: Mapping[str, Any]) -> RigSource:
    return RigSource(path, **options)


KIND = SourceKind(
    name="rig",
    summary="a rig folder: rig.yaml, scans/ (.bin/.pcd/.ply), images/, poses.txt or imu.csv + gnss.csv",
    detect=is_rig_folder,
    open=_open,
    options=("pair_tolerance_ms",),
)
