"""ROS message contents as numpy arrays: sensor_msgs PointCloud2, Imu, NavSatFix, CameraInfo, Image,
CompressedImage and nav_msgs Odometry, decoded from the message objects that ``rosbags`` deserialises.

Pure functions of one message each (no bag access): ``where`` names the bag and topic for the error messages.
Frames and units are ROS's (REP 103 / REP 105): body axes x forward, y left, z up; NavSatFix covariances in
m^2 in the ENU frame of the fix (REP 145); stamps are the header's, in integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from adi_prep.readers.errors import InputFormatError

#: sensor_msgs/PointField datatype codes -> numpy dtypes (PointField.msg: INT8=1 ... FLOAT64=8)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

#: per-point time fields as drivers write them: name -> (unit in seconds, whether absolute)
#: velodyne_pointcloud 'time' (float32 s from the scan stamp), ouster 't' (uint32 ns from the scan stamp),
#: livox 'offset_time' (uint32 ns), hesai 'timestamp' (float64 absolute s); the pair time_sec/time_nsec
#: (absolute, e.g. Luminar) is handled apart.
TIME_FIELDS = {"time": (1.0, False), "t": (1e-9, False), "offset_time": (1e-9, False), "timestamp": (1.0, True)}

#: a per-point time this far from the stamp (s) is read as absolute even when the driver's name says relative
ABSOLUTE_TIME_S = 1e6


def stamp_ns(header: Any) -> int:
    """A std_msgs/Header's stamp as integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass(frozen=True)
class CloudPoints:
    """One PointCloud2: (N, 4) float32 x, y, z, intensity (0 where the cloud has none) in the cloud's frame,
    per-point times in seconds from ``t_ns`` (None when the driver writes none) and which field gave them."""

    t_ns: int
    frame_id: str
    points: np.ndarray
    point_times: np.ndarray | None
    time_field: str | None


def cloud_dtype(msg: Any, where: str) -> np.dtype:
    """The numpy record type of a PointCloud2's points (its fields at their offsets, point_step wide)."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in POINTFIELD_DTYPES:
            raise InputFormatError(where, f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        count = max(int(f.count), 1)
        base = order + POINTFIELD_DTYPES[int(f.datatype)]
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    except ValueError as exc:
        raise InputFormatError(where, f"PointCloud2 fields do not fit point_step {msg.point_step}: {exc}") from None


def decode_point_cloud(msg: Any, where: str) -> CloudPoints:
    """x, y, z, intensity and per-point times of a sensor_msgs/PointCloud2 (organised or not); non-finite
    points (a driver's NaN for no return) are dropped."""
    names = {f.name for f in msg.fields}
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise InputFormatError(where, f"PointCloud2 has no {'/'.join(missing)} field (fields: {sorted(names)})")
    dt = cloud_dtype(msg, where)
    n = int(msg.height) * int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    rows = _cloud_rows(data, msg, n, where)
    rec = np.frombuffer(rows, dtype=dt, count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], -1).astype(np.float32)
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else np.zeros(n, np.float32)
    t_ns = stamp_ns(msg.header)
    times, field = point_times(rec, names, t_ns)
    keep = np.isfinite(xyz).all(-1)
    pts = np.concatenate([xyz, inten[:, None]], -1)[keep]
    return CloudPoints(t_ns, str(msg.header.frame_id), pts, None if times is None else times[keep], field)


def _cloud_rows(data: np.ndarray, msg: Any, n: int, where: str) -> bytes:
    """The point bytes without row padding (row_step may exceed width * point_step)."""
    step, width, height, row = int(msg.point_step), int(msg.width), int(msg.height), int(msg.row_step)
    if row < width * step or data.size < height * row - (row - width * step):
        raise InputFormatError(
            where, f"PointCloud2 holds {data.size} bytes, too few for {height} x {width} points of {step} bytes"
        )
    if row == width * step:
        return data[: n * step].tobytes()
    return b"".join(data[r * row : r * row + width * step].tobytes() for r in range(height))


def point_times(rec: np.ndarray, names: set[str], t_ns: int) -> tuple[np.ndarray | None, str | None]:
    """Per-point times in seconds from the stamp t_ns, from whichever time field the driver wrote."""
    stamp_s = t_ns / 1e9
    if {"time_sec", "time_nsec"} <= names:
        sec = rec["time_sec"].astype(np.int64) - t_ns // 1_000_000_000
        return sec + (rec["time_nsec"].astype(np.int64) - t_ns % 1_000_000_000) * 1e-9, "time_sec+time_nsec"
    for name, (unit, absolute) in TIME_FIELDS.items():
        if name in names:
            v = rec[name].astype(np.float64) * unit
            if absolute or (v.size and np.nanmedian(np.abs(v)) > ABSOLUTE_TIME_S):
                v = v - stamp_s
            return v, name
    return None, None


@dataclass(frozen=True)
class ImuSample:
    """One sensor_msgs/Imu: angular rate (rad/s), specific force (m/s^2), orientation quaternion (x, y, z, w;
    NaN when the driver reports none: orientation_covariance[0] == -1, REP 145)."""

    t_ns: int
    frame_id: str
    gyro: np.ndarray
    accel: np.ndarray
    orientation: np.ndarray


def decode_imu(msg: Any) -> ImuSample:
    """Rates, specific force and orientation of a sensor_msgs/Imu."""
    w, a, q = msg.angular_velocity, msg.linear_acceleration, msg.orientation
    quat = np.array([q.x, q.y, q.z, q.w], float)
    if float(np.asarray(msg.orientation_covariance)[0]) == -1.0:
        quat[:] = np.nan
    return ImuSample(
        stamp_ns(msg.header), str(msg.header.frame_id), np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z]), quat
    )


@dataclass(frozen=True)
class GnssFix:
    """One sensor_msgs/NavSatFix: WGS-84 latitude / longitude (deg), ellipsoidal altitude (m), ENU covariance
    (m^2, NaN where the receiver says UNKNOWN), NavSatStatus.status (-1 = no fix)."""

    t_ns: int
    frame_id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    cov_enu: np.ndarray
    status: int


def decode_fix(msg: Any) -> GnssFix:
    """Position, covariance and status of a sensor_msgs/NavSatFix."""
    cov = np.asarray(msg.position_covariance, float).reshape(3, 3)
    if int(msg.position_covariance_type) == 0:  # COVARIANCE_TYPE_UNKNOWN
        cov = np.full((3, 3), np.nan)
    return GnssFix(
        stamp_ns(msg.header),
        str(msg.header.frame_id),
        float(msg.latitude),
        float(msg.longitude),
        float(msg.altitude),
        cov,
        int(msg.status.status),
    )


@dataclass(frozen=True)
class OdometrySample:
    """One nav_msgs/Odometry: pose of child_frame_id in frame_id (position m, quaternion x, y, z, w), its 6x6
    covariance (x, y, z, rotation about x, y, z), body-frame twist (m/s, rad/s)."""

    t_ns: int
    frame_id: str
    child_frame_id: str
    position: np.ndarray
    orientation: np.ndarray
    pose_cov: np.ndarray
    linear: np.ndarray
    angular: np.ndarray


def decode_odometry(msg: Any) -> OdometrySample:
    """Pose, covariance and twist of a nav_msgs/Odometry."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometrySample(
        stamp_ns(msg.header),
        str(msg.header.frame_id),
        str(msg.child_frame_id),
        np.array([p.x, p.y, p.z]),
        np.array([q.x, q.y, q.z, q.w]),
        np.asarray(msg.pose.covariance, float).reshape(6, 6),
        np.array([v.x, v.y, v.z]),
        np.array([w.x, w.y, w.z]),
    )


@dataclass(frozen=True)
class CameraModel:
    """A sensor_msgs/CameraInfo: image size, 3x3 intrinsics K, distortion model and coefficients D, the
    rectification rotation R and the 3x4 projection P of the rectified image."""

    width: int
    height: int
    K: np.ndarray
    distortion_model: str
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray
    frame_id: str


def decode_camera_info(msg: Any, where: str) -> CameraModel:
    """The camera model of a sensor_msgs/CameraInfo (ROS 2's k, d, r, p or ROS 1's K, D, R, P); an all-zero K
    (an uncalibrated camera) is an error."""

    def field(name: str) -> np.ndarray:
        return np.asarray(getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper()), float)

    K = field("k").reshape(3, 3)
    if not np.any(K):
        raise InputFormatError(where, "CameraInfo has an all-zero K: the camera is not calibrated")
    return CameraModel(
        int(msg.width),
        int(msg.height),
        K,
        str(msg.distortion_model),
        field("d"),
        field("r").reshape(3, 3),
        field("p").reshape(3, 4),
        str(msg.header.frame_id),
    )


#: sensor_msgs/Image encodings read -> (channels, numpy dtype, channel order to RGB)
IMAGE_ENCODINGS = {
    "rgb8": (3, "u1", (0, 1, 2)),
    "bgr8": (3, "u1", (2, 1, 0)),
    "rgba8": (4, "u1", (0, 1, 2)),
    "bgra8": (4, "u1", (2, 1, 0)),
    "mono8": (1, "u1", (0, 0, 0)),
    "mono16": (1, "u2", (0, 0, 0)),
}


def decode_image(msg: Any, where: str) -> np.ndarray:
    """An (H, W, 3) RGB array of a sensor_msgs/Image (8-bit colour, mono8 / mono16 as grey)."""
    enc = str(msg.encoding).lower()
    if enc not in IMAGE_ENCODINGS:
        raise InputFormatError(where, f"Image encoding {msg.encoding!r} is not read (one of {sorted(IMAGE_ENCODINGS)})")
    ch, dt, order = IMAGE_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dt).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * ch * itemsize or data.size < h * step:
        raise InputFormatError(where, f"Image holds {data.size} bytes, too few for {h} x {w} {enc} rows of {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * ch * itemsize]
    endian = ">" if int(msg.is_bigendian) else "<"
    img = np.frombuffer(rows.tobytes(), dtype=endian + dt).reshape(h, w, ch)
    return np.ascontiguousarray(img[:, :, list(order)])


def decode_compressed_image(msg: Any, where: str) -> np.ndarray:
    """An (H, W, 3) RGB array of a sensor_msgs/CompressedImage (JPEG or PNG)."""
    import cv2

    buf = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise InputFormatError(where, f"CompressedImage ({msg.format!r}) does not decode as JPEG or PNG")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, -1)
    return np.ascontiguousarray(img[:, :, 2::-1])


def pose_matrix(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """The 4x4 T_parent_child of a position (x, y, z) and a quaternion (x, y, z, w) as geometry_msgs carry
    them, the quaternion normalised (scipy's Rotation; the caller rejects a zero one)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, float)).as_matrix()
    T[:3, 3] = np.asarray(position, float)
    return T


@dataclass(frozen=True)
class StaticTransform:
    """One geometry_msgs/TransformStamped of /tf_static: the pose T_parent_child of frame ``child`` in ``parent``."""

    parent: str
    child: str
    T_parent_child: np.ndarray


def decode_tf_message(msg: Any, where: str) -> list[StaticTransform]:
    """The transforms of a tf2_msgs/TFMessage (leading '/' of frame names dropped, as tf2 does)."""
    out = []
    for ts in msg.transforms:
        r, p = ts.transform.rotation, ts.transform.translation
        q = np.array([r.x, r.y, r.z, r.w], float)
        if not np.isfinite(q).all() or not np.any(q):
            raise InputFormatError(where, f"transform {ts.header.frame_id} -> {ts.child_frame_id}: invalid quaternion")
        T = pose_matrix(np.array([p.x, p.y, p.z], float), q)
        out.append(StaticTransform(str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/"), T))
    return out
