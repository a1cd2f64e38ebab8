"""A ROS bag as a source (ROS 1 ``.bag``, ROS 2 sqlite3 or MCAP; readers.rosbag): the LiDAR topic's point
clouds are the frames, each paired with the camera image nearest in time within a tolerance.

- topics: chosen by name, or found by message type where the bag holds one of that type (readers.rosbag);
- camera: sensor_msgs/CameraInfo -> K, distortion (plumb_bob / rational_polynomial / equidistant), R, P; the
  images are undistorted and rectified with that model (OpenCV's initUndistortRectifyMap, as ROS image_proc
  does) before projection, so the record's pinhole is P with R as its rectifying rotation;
- extrinsics: /tf_static (T_cam_lidar between the CameraInfo's and the cloud's frame ids, T_lidar_imu to the
  Imu's frame, the GNSS antenna's lever arm), or a rig calibration (``calib``: readers.rig_calib) where the bag
  has none;
- navigation: Imu + NavSatFix -> ImuGnss (the loosely coupled filter and smoother); nav_msgs/Odometry -> the
  given poses, pose source 'given' (the pose of its child frame, moved to the IMU's frame through /tf_static).

Frame ids are the clouds' positions on the LiDAR topic (%010d); the reader's keys are '<role>:<position>'.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.ros_messages import (
    CameraModel,
    StaticTransform,
    decode_compressed_image,
    decode_image,
    decode_point_cloud,
    pose_matrix,
)
from adi_prep.readers.rosbag import (
    BagTopic,
    TopicCursor,
    bag_topics,
    describe_bag,
    is_bag,
    pick_topic,
    read_camera_info,
    read_gnss,
    read_imu,
    read_odometry,
    read_stamps,
    read_tf_static,
    read_topic,
)
from adi_prep.sources.record import CameraRecord, FrameRef, GivenPoses, ImuGnss, NavigationRecords
from adi_prep.sources.registry import SourceKind

#: a camera image is paired with a scan when their stamps differ by at most this (ms): half a 10 Hz sweep
PAIR_TOLERANCE_MS = 50.0
#: the options of ``open_source(path, 'bag', options)`` (and of `adi-prep bag`)
BAG_OPTIONS = (
    "lidar_topic",
    "camera_topic",
    "camera_info_topic",
    "imu_topic",
    "gnss_topic",
    "odometry_topic",
    "calib",
    "pair_tolerance_ms",
    "vehicle_frame",
)
#: the vehicle's frame in /tf_static (REP 105); the IMU's mounting rotation is read against it where present
VEHICLE_FRAME = "base_link"
#: CameraInfo distortion models the images are undistorted with (others: an error naming the topic)
UNDISTORT_MODELS = ("", "none", "plumb_bob", "rational_polynomial", "equidistant")


@dataclass(frozen=True)
class Pairing:
    """Scans paired with camera images by time: (scan position, image position) pairs, the worst |offset|, the
    scans left out (no image within the tolerance) and the images no scan took."""

    pairs: list[tuple[int, int]]
    worst_offset_ns: int
    unpaired_scans: list[int]
    unused_images: int
    tolerance_ns: int

    def text(self) -> str:
        """One line: how many paired, the worst offset, what was left out."""
        n = len(self.pairs) + len(self.unpaired_scans)
        s = (
            f"{len(self.pairs)} of {n} scans paired with an image within {self.tolerance_ns / 1e6:g} ms "
            f"(worst offset {self.worst_offset_ns / 1e6:.3f} ms); {self.unused_images} images unused"
        )
        if self.unpaired_scans:
            shown = ", ".join(str(k) for k in self.unpaired_scans[:10])
            s += f"; scans left out (no image): {shown}{' ...' if len(self.unpaired_scans) > 10 else ''}"
        return s


def pair_by_time(t_scans: np.ndarray, t_images: np.ndarray, tolerance_ns: int) -> Pairing:
    """Each scan with the image nearest in time (ties: the earlier image) if within the tolerance."""
    ts, ti = np.asarray(t_scans, np.int64), np.asarray(t_images, np.int64)
    pairs: list[tuple[int, int]] = []
    left: list[int] = []
    worst = 0
    if len(ti) == 0:
        return Pairing([], 0, list(range(len(ts))), 0, tolerance_ns)
    right = np.clip(np.searchsorted(ti, ts), 0, len(ti) - 1)
    before = np.clip(right - 1, 0, len(ti) - 1)
    for k, (a, b) in enumerate(zip(before, right, strict=True)):
        j = int(a) if abs(int(ti[a]) - int(ts[k])) <= abs(int(ti[b]) - int(ts[k])) else int(b)
        off = abs(int(ti[j]) - int(ts[k]))
        if off <= tolerance_ns:
            pairs.append((k, j))
            worst = max(worst, off)
        else:
            left.append(k)
    used = len({j for _, j in pairs})
    return Pairing(pairs, worst, left, len(ti) - used, tolerance_ns)


def transform_between(transforms: list[StaticTransform], target: str, source: str) -> np.ndarray | None:
    """T_target_source through the tree of static transforms (either direction along each edge); None when the
    two frames are not connected."""
    if target == source:
        return np.eye(4)
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for t in transforms:  # T_parent_child maps child coordinates into the parent's
        edges.setdefault(t.child, []).append((t.parent, t.T_parent_child))
        edges.setdefault(t.parent, []).append((t.child, np.linalg.inv(t.T_parent_child)))
    # breadth-first from the source frame, composing T_frame_source along the way
    seen = {source: np.eye(4)}
    queue = [source]
    while queue:
        frame = queue.pop(0)
        for nxt, T_nxt_frame in edges.get(frame, []):
            if nxt not in seen:
                seen[nxt] = T_nxt_frame @ seen[frame]
                if nxt == target:
                    return seen[nxt]
                queue.append(nxt)
    return None


@dataclass(frozen=True)
class Rectifier:
    """The CameraInfo model as the images are undistorted and rectified by (module docstring)."""

    K: tuple[float, ...]  # 3x3, row-major
    D: tuple[float, ...]
    model: str
    R: tuple[float, ...]  # 3x3
    P: tuple[float, ...]  # 3x4
    size: tuple[int, int]  # (H, W)

    @property
    def identity(self) -> bool:
        """Whether the images are rectified already (no distortion, R = I, P's pinhole = K): no resampling."""
        K, P = np.reshape(self.K, (3, 3)), np.reshape(self.P, (3, 4))
        return (
            not np.any(self.D) and np.array_equal(np.reshape(self.R, (3, 3)), np.eye(3)) and np.array_equal(K, P[:, :3])
        )

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's remap tables (float32 x and y source pixel per output pixel)."""
        import cv2

        K, D = np.reshape(self.K, (3, 3)), np.asarray(self.D, float)
        R, P = np.reshape(self.R, (3, 3)), np.reshape(self.P, (3, 4))[:, :3]
        H, W = self.size
        if self.model == "equidistant":
            return cv2.fisheye.initUndistortRectifyMap(K, D[:4], R, P, (W, H), cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(K, D, R, P, (W, H), cv2.CV_32FC1)


class BagFiles:
    """The reader of a bag's frames (keys 'lidar:<k>' / 'camera:<k>': positions on the topics); picklable and
    small: the open bag, its cursors and the remap tables live only in the process that reads."""

    def __init__(self, path: str, topics: dict[str, str], rectifier: Rectifier) -> None:
        self.path, self.topics, self.rectifier = path, dict(topics), rectifier
        self._cursors: dict[str, TopicCursor] = {}
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "topics": self.topics, "rectifier": self.rectifier}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["topics"], state["rectifier"])  # type: ignore[misc]

    def _message(self, key: str) -> tuple[Any, str]:
        """The message of a key and 'bag topic T' for the errors."""
        role, _, pos = key.partition(":")
        if role not in self.topics or not pos.isdigit():
            raise InputFormatError(self.path, f"no frame key {key!r} in this bag")
        topic = self.topics[role]
        if role not in self._cursors:
            self._cursors[role] = TopicCursor(self.path, topic)
        return self._cursors[role].message(int(pos)), f"{self.path} topic {topic}"

    @property
    def rewinds(self) -> int:
        """How often a cursor had to reopen its topic (0 for a forward run)."""
        return sum(c.rewinds for c in self._cursors.values())

    def read_scan(self, key: str) -> np.ndarray:
        """(N, 4) float32 x, y, z, intensity of a PointCloud2 (non-finite points dropped)."""
        msg, where = self._message(key)
        return decode_point_cloud(msg, where).points

    def read_point_times(self, key: str) -> np.ndarray | None:
        """Each point's time from the cloud's stamp (s) where the driver wrote a time field (readers.ros_messages)."""
        msg, where = self._message(key)
        times = decode_point_cloud(msg, where).point_times
        return None if times is None else np.asarray(times, np.float64)

    def read_image(self, key: str) -> np.ndarray:
        """The image as RGB, undistorted and rectified with the CameraInfo model."""
        msg, where = self._message(key)
        img = decode_compressed_image(msg, where) if hasattr(msg, "format") else decode_image(msg, where)
        if img.shape[:2] != tuple(self.rectifier.size):
            H, W = self.rectifier.size
            raise InputFormatError(where, f"image {key} is {img.shape[1]}x{img.shape[0]}, the CameraInfo {W}x{H}")
        if self.rectifier.identity:
            return img
        import cv2

        if self._maps is None:
            self._maps = self.rectifier.maps()
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) of the CameraInfo (every image is checked against it when read)."""
        return self.rectifier.size

    def read_label(self, key: str, H: int, W: int) -> np.ndarray:
        """Bags carry no road labels (their frames have none)."""
        raise InputFormatError(self.path, f"a bag has no road labels (key {key!r})")


def _pick_all(topics: list[BagTopic], requested: Mapping[str, str | None], path: Path) -> dict[str, str | None]:
    """The topic of every role (readers.rosbag.pick_topic); the LiDAR and the camera are required."""
    roles = ("lidar", "camera", "camera_info", "imu", "gnss", "odometry")
    used = {r: pick_topic(topics, r, requested.get(f"{r}_topic"), path) for r in roles}
    for role, what in (("lidar", "PointCloud2"), ("camera", "Image or CompressedImage")):
        if used[role] is None:
            raise InputFormatError(path, f"no {what} topic: a bag source needs a LiDAR and a camera")
    return used


class BagSource:
    """A ROS bag (module docstring); options as BAG_OPTIONS."""

    kind = "bag"

    def __init__(
        self,
        path: str | Path,
        lidar_topic: str | None = None,
        camera_topic: str | None = None,
        camera_info_topic: str | None = None,
        imu_topic: str | None = None,
        gnss_topic: str | None = None,
        odometry_topic: str | None = None,
        calib: str | Path | None = None,
        pair_tolerance_ms: float | str = PAIR_TOLERANCE_MS,
        vehicle_frame: str = VEHICLE_FRAME,
    ) -> None:
        self.path = Path(path)
        self.vehicle_frame = vehicle_frame
        self.location = str(self.path.resolve())
        try:  # a number, or its text (`adi-prep cache --option pair_tolerance_ms=20`)
            tol = float(pair_tolerance_ms)
        except ValueError:
            raise ValueError(f"pair tolerance must be a number of ms, got {pair_tolerance_ms!r}") from None
        if not tol > 0:
            raise ValueError(f"pair tolerance must be positive, got {pair_tolerance_ms} ms")
        self.tolerance_ns = int(round(tol * 1e6))
        self.calib_path = None if calib is None else Path(calib)
        requested = {
            "lidar_topic": lidar_topic,
            "camera_topic": camera_topic,
            "camera_info_topic": camera_info_topic,
            "imu_topic": imu_topic,
            "gnss_topic": gnss_topic,
            "odometry_topic": odometry_topic,
        }
        self.used = _pick_all(bag_topics(self.path, spans=False), requested, self.path)

    def _topic(self, role: str) -> str:
        t = self.used[role]
        assert t is not None
        return t

    @cached_property
    def rig(self) -> Any:
        """The rig calibration given with ``calib`` (None without)."""
        if self.calib_path is None:
            return None
        from adi_prep.readers.rig_calib import read_rig

        return read_rig(self.calib_path)

    @cached_property
    def camera_model(self) -> CameraModel:
        """The CameraInfo model, or the rig's camera where the bag has no CameraInfo topic."""
        info = self.used["camera_info"]
        if info is not None:
            model = read_camera_info(self.path, info)
        elif self.rig is not None:
            r = self.rig
            K = np.asarray(r.K, float)
            P = np.hstack([K, np.zeros((3, 1))])
            model = CameraModel(r.width, r.height, K, r.distortion_model, np.asarray(r.D, float), np.eye(3), P, "")
        else:
            raise InputFormatError(
                self.path,
                f"no CameraInfo topic for camera topic {self.used['camera']}: the images cannot be projected "
                "(record the camera's CameraInfo, or pass --calib rig.yaml)",
            )
        if model.distortion_model.lower() not in UNDISTORT_MODELS:
            raise InputFormatError(
                f"{self.path} topic {info}",
                f"distortion model {model.distortion_model!r} is not one of {UNDISTORT_MODELS}",
            )
        return model

    @cached_property
    def rectifier(self) -> Rectifier:
        """How the images are undistorted (module docstring); a CameraInfo without P takes P = [K | 0]."""
        m = self.camera_model
        P = m.P if np.any(m.P) else np.hstack([m.K, np.zeros((3, 1))])
        R = m.R if np.any(m.R) else np.eye(3)
        flat = (tuple(float(x) for x in np.ravel(a)) for a in (m.K, m.D, R, P))
        K, D, Rf, Pf = flat
        return Rectifier(K, D, m.distortion_model.lower(), Rf, Pf, (int(m.height), int(m.width)))

    @cached_property
    def transforms(self) -> list[StaticTransform]:
        """The bag's /tf_static."""
        return read_tf_static(self.path)

    def _frame_of(self, role: str) -> str:
        """The frame id of a topic's first message ('' when the topic is absent)."""
        topic = self.used[role]
        if topic is None:
            return ""
        first = next(read_topic(self.path, topic, lambda m, w: str(m.header.frame_id), lambda x: 0, slice(0, 1)), "")
        return first.lstrip("/")

    @cached_property
    def frame_ids(self) -> dict[str, str]:
        """The frame id of every role's messages (the camera's from its CameraInfo)."""
        out = {r: self._frame_of(r) for r in ("lidar", "imu", "gnss")}
        out["camera"] = self.camera_model.frame_id.lstrip("/") if self.used["camera_info"] else ""
        return out

    def _extrinsic(self, target: str, source: str, rig_name: str) -> np.ndarray | None:
        """T_target_source from /tf_static, else from the rig calibration."""
        T = transform_between(self.transforms, target, source) if target and source else None
        if T is None and self.rig is not None:
            T = getattr(self.rig, rig_name)
        return None if T is None else np.asarray(T, float)

    @cached_property
    def scan_stamps(self) -> np.ndarray:
        """Header stamps of the clouds (strictly increasing, else an error naming the topic)."""
        return read_stamps(self.path, self._topic("lidar"))

    @cached_property
    def pairing(self) -> Pairing:
        """The clouds paired with the images (module docstring)."""
        return pair_by_time(self.scan_stamps, read_stamps(self.path, self._topic("camera")), self.tolerance_ns)

    def frames(self) -> list[FrameRef]:
        """One frame per cloud with an image within the tolerance."""
        t = self.scan_stamps
        return [FrameRef(f"{k:010d}", int(t[k]), f"lidar:{k}", f"camera:{j}") for k, j in self.pairing.pairs]

    def camera(self) -> CameraRecord:
        """P, R of the CameraInfo (images undistorted and rectified with it), extrinsics from /tf_static."""
        f, r = self.frame_ids, self.rectifier
        T_cam_lidar = self._extrinsic(f["camera"], f["lidar"], "T_cam_lidar")
        if T_cam_lidar is None:
            raise InputFormatError(
                self.path,
                f"no transform between the camera frame {f['camera']!r} and the LiDAR frame {f['lidar']!r} in "
                "/tf_static: pass --calib rig.yaml with T_cam_lidar",
            )
        R = np.eye(4)
        R[:3, :3] = np.reshape(r.R, (3, 3))
        m = self.camera_model
        return CameraRecord(
            P_rect=np.reshape(r.P, (3, 4)),
            R_rect=R,
            T_cam_lidar=T_cam_lidar,
            T_lidar_imu=self._extrinsic(f["lidar"], self._imu_frame(), "T_lidar_imu"),
            image_size=r.size,
            K=np.asarray(m.K, float),
            distortion_model=r.model or "none",
            distortion=r.D,
        )

    def _imu_frame(self) -> str:
        """The navigation body frame: the Imu's frame, else the odometry's child frame."""
        if self.frame_ids["imu"]:
            return self.frame_ids["imu"]
        return self._odometry[0].child_frame_id.lstrip("/") if self._odometry else ""

    @cached_property
    def _odometry(self) -> list:
        topic = self.used["odometry"]
        return [] if topic is None else read_odometry(self.path, topic)

    def navigation(self) -> NavigationRecords:
        """Odometry as the given poses ('given'); Imu + NavSatFix as a raw IMU and GNSS."""
        nav = NavigationRecords()
        if self._odometry:
            nav.given["given"] = self._odometry_poses()
        if self.used["imu"] is not None and self.used["gnss"] is not None:
            nav.imu_gnss = self._imu_gnss()
        return nav

    def _odometry_poses(self) -> GivenPoses:
        """T_world<-imu of every Odometry message (the child frame's pose moved to the IMU's frame)."""
        odo = self._odometry
        imu = self._imu_frame()
        child = odo[0].child_frame_id.lstrip("/")
        T_child_imu = transform_between(self.transforms, child, imu) if imu and child else np.eye(4)
        if T_child_imu is None:
            raise InputFormatError(
                f"{self.path} topic {self.used['odometry']}",
                f"no transform between its child frame {child!r} and the IMU frame {imu!r} in /tf_static",
            )
        T = np.stack([pose_matrix(o.position, o.orientation) for o in odo]) @ T_child_imu
        return GivenPoses(np.array([o.t_ns for o in odo], np.int64), T, "given")

    def _imu_gnss(self) -> ImuGnss:
        """The Imu and NavSatFix topics, the antenna's lever arm (IMU axes) from /tf_static (zero without), and the
        IMU's mounting rotation against the vehicle frame where /tf_static has one (the IMU's axes otherwise)."""
        imu, gnss = read_imu(self.path, self._topic("imu")), read_gnss(self.path, self._topic("gnss"))
        T = transform_between(self.transforms, self.frame_ids["imu"], self.frame_ids["gnss"])
        lever = (0.0, 0.0, 0.0) if T is None else (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]))
        imu_frame = self.frame_ids["imu"]
        T_vi = None
        if imu_frame and imu_frame != self.vehicle_frame:
            T_vi = transform_between(self.transforms, self.vehicle_frame, imu_frame)
        return ImuGnss(
            t_imu_ns=imu.t_ns,
            gyro=imu.gyro,
            accel=imu.accel,
            t_fix_ns=gnss.t_ns,
            lat_deg=gnss.lat_deg,
            lon_deg=gnss.lon_deg,
            alt_m=gnss.alt_m,
            cov_enu=gnss.cov_enu,
            status=gnss.status,
            lever_arm_m=lever,
            R_vehicle_imu=None if T_vi is None else T_vi[:3, :3],
            name=f"{self.path} {self.used['imu']} + {self.used['gnss']}",
        )

    def reader(self) -> BagFiles:
        """Positions on the LiDAR and camera topics as keys."""
        return BagFiles(self.location, {"lidar": self._topic("lidar"), "camera": self._topic("camera")}, self.rectifier)

    def problems(self) -> list[str]:
        """Scans left out for want of an image."""
        p = self.pairing
        return [f"{self.path}: {p.text()}"] if p.unpaired_scans else []

    def cache_params(self) -> dict:
        """The bag, its topics and the pairing."""
        return {
            "bag": self.location,
            "topics": {k: v for k, v in self.used.items() if v is not None},
            "pairing": self.pairing.text(),
            "pair_tolerance_ms": self.tolerance_ns / 1e6,
            "calib": None if self.calib_path is None else str(self.calib_path.resolve()),
        }

    def cache_attrs(self) -> dict:
        """``bag``: the bag's absolute path."""
        return {"bag": self.location}

    def describe(self) -> tuple[str, list[str]]:
        """readers.rosbag's description, the pairing of the clouds with the images and where the extrinsics
        come from."""
        text, problems = describe_bag(self.path)
        lines = []
        try:
            lines.append(f"pairing: {self.pairing.text()}")
            cam = self.camera()
            where = "/tf_static" if self.transforms else f"--calib {self.calib_path}"
            imu = "found" if cam.T_lidar_imu is not None else "missing"
            lines.append(f"extrinsics from {where}: T_cam_lidar, T_lidar_imu {imu}")
            if not self.rectifier.identity:
                lines.append(f"images undistorted and rectified with the CameraInfo model ({self.rectifier.model})")
        except InputFormatError as exc:
            problems.append(str(exc))
            lines.append(f"unusable as a source: {exc}")
        return text + "\n\n" + "\n".join(lines), problems


def describe_bag_input(path: str | Path) -> tuple[str, list[str]]:
    """`adi-prep inspect BAG`: the topics, and for a bag with a LiDAR and a camera what `adi-prep bag` would use."""
    try:
        source = BagSource(path)
    except InputFormatError as exc:
        text, problems = describe_bag(path)
        return text + f"\n\nnot usable by `adi-prep bag`: {exc.problem}", problems
    return source.describe()


def _open(path: Path, options: Mapping[str, Any]) -> BagSource:
    return BagSource(path, **options)


KIND = SourceKind(
    name="bag",
    summary="a ROS 1 .bag, a ROS 2 bag folder (sqlite3 or MCAP) or an .mcap file: PointCloud2, Image + "
    "CameraInfo, /tf_static, Imu + NavSatFix or Odometry",
    detect=is_bag,
    open=_open,
    options=BAG_OPTIONS,
)
