"""Write ROS 1 bags and ROS 2 bags (sqlite3, MCAP) with rosbags' writers: the synthetic world's sensors as
sensor_msgs PointCloud2 / Imu / NavSatFix / CameraInfo / Image, nav_msgs Odometry and tf2_msgs TFMessage
(/tf_static), so the bag reader and the bag source are tested on the three storage formats with known contents.

Messages are built from numpy arrays by one function per type; ``write_bag`` serialises them for the storage
(ROS 1 wire format or CDR) with the typestore of that ROS generation.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: storage formats write_bag can produce
BAG_KINDS = ("ros1", "sqlite3", "mcap")


#: tf2_msgs/TFMessage as ROS defines it (rosbags' Noetic store lacks it; its Humble store has the same)
TF_MESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms"


def typestore_for(kind: str) -> Any:
    """The rosbags typestore of a storage kind's ROS generation (Noetic for ROS 1, Humble for ROS 2), with
    tf2_msgs/msg/TFMessage registered where the store lacks it."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg(TF_MESSAGE_DEF, "tf2_msgs/msg/TFMessage"))
    return ts


@dataclass(frozen=True)
class BagMessage:
    """One message to write: topic, ROS 2 type name, bag time (ns) and the typestore message object."""

    topic: str
    msgtype: str
    t_ns: int
    msg: Any


def header(ts: Any, t_ns: int, frame_id: str) -> Any:
    """A std_msgs/Header stamped t_ns (ns)."""
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
    if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:  # ROS 1's header carries a sequence number
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def point_cloud2(
    ts: Any,
    t_ns: int,
    frame_id: str,
    points: np.ndarray,
    point_times: np.ndarray | None = None,
    time_field: str = "time",
) -> Any:
    """An unorganised PointCloud2 of (N, 4) x, y, z, intensity (float32), with per-point times (float32 s
    from the stamp, velodyne_pointcloud's 'time' field) when given."""
    T = ts.types
    names = ["x", "y", "z", "intensity"] + ([time_field] if point_times is not None else [])
    rec = np.zeros(len(points), dtype=[(n, "<f4") for n in names])
    for i, n in enumerate(names[:4]):
        rec[n] = points[:, i]
    if point_times is not None:
        rec[time_field] = point_times
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(names)]
    step = 4 * len(names)
    return T["sensor_msgs/msg/PointCloud2"](
        header=header(ts, t_ns, frame_id),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=step,
        row_step=step * len(points),
        data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=True,
    )


def _vector3(ts: Any, v: np.ndarray) -> Any:
    """A geometry_msgs/Vector3."""
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def imu(
    ts: Any, t_ns: int, frame_id: str, gyro: np.ndarray, accel: np.ndarray, orientation: np.ndarray | None = None
) -> Any:
    """A sensor_msgs/Imu (rates rad/s, specific force m/s^2); no orientation: covariance[0] = -1 (REP 145)."""
    T = ts.types
    q = orientation if orientation is not None else np.array([0.0, 0.0, 0.0, 1.0])
    ocov = np.zeros(9)
    if orientation is None:
        ocov[0] = -1.0
    return T["sensor_msgs/msg/Imu"](
        header=header(ts, t_ns, frame_id),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        orientation_covariance=ocov,
        angular_velocity=_vector3(ts, gyro),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vector3(ts, accel),
        linear_acceleration_covariance=np.zeros(9),
    )


def nav_sat_fix(
    ts: Any,
    t_ns: int,
    frame_id: str,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    cov_enu: np.ndarray,
    status: int = 0,
) -> Any:
    """A sensor_msgs/NavSatFix with a known ENU covariance (COVARIANCE_TYPE_KNOWN)."""
    T = ts.types
    st = T["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1)
    return T["sensor_msgs/msg/NavSatFix"](
        header=header(ts, t_ns, frame_id),
        status=st,
        latitude=float(lat_deg),
        longitude=float(lon_deg),
        altitude=float(alt_m),
        position_covariance=np.asarray(cov_enu, float).reshape(9),
        position_covariance_type=3,
    )


def camera_info(
    ts: Any, t_ns: int, frame_id: str, size: tuple[int, int], K: np.ndarray, D: np.ndarray, model: str = "plumb_bob"
) -> Any:
    """A sensor_msgs/CameraInfo of an (H, W) camera with intrinsics K and distortion D (R = I, P = [K | 0])."""
    P = np.hstack([np.asarray(K, float), np.zeros((3, 1))])
    fields = {"height": int(size[0]), "width": int(size[1]), "distortion_model": model}
    arrays = {"d": np.asarray(D, float), "k": np.asarray(K, float).reshape(9), "r": np.eye(3).reshape(9)}
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    names = ts.types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
    if "D" in names:  # ROS 1 spells the matrices in capitals
        arrays = {k.upper(): v for k, v in arrays.items()}
    p_key = "P" if "D" in names else "p"
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=header(ts, t_ns, frame_id),
        **fields,
        **arrays,
        **{p_key: P.reshape(12)},
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def camera_info_full(
    ts: Any,
    t_ns: int,
    frame_id: str,
    size: tuple[int, int],
    model: tuple[np.ndarray, str, np.ndarray, np.ndarray, np.ndarray],
) -> Any:
    """A sensor_msgs/CameraInfo of an (H, W) camera from (K, distortion model, D, R, P) as ROS defines them."""
    K, dist, D, R, P = model
    msg = camera_info(ts, t_ns, frame_id, size, K, D, dist)
    upper = hasattr(msg, "R")
    setattr(msg, "R" if upper else "r", np.asarray(R, float).reshape(9))
    setattr(msg, "P" if upper else "p", np.asarray(P, float).reshape(12))
    return msg


def _quaternion(ts: Any, q: np.ndarray) -> Any:
    """A geometry_msgs/Quaternion of (x, y, z, w)."""
    return ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion of a rotation matrix (scipy's, w >= 0), as ROS messages carry rotations."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return q if q[3] >= 0 else -q


def tf_static(ts: Any, t_ns: int, transforms: list[tuple[str, str, np.ndarray]]) -> Any:
    """A tf2_msgs/TFMessage of (parent, child, T_parent_child 4x4): the pose of each child frame in its parent."""
    T = ts.types
    out = []
    for parent, child, M in transforms:
        M = np.asarray(M, float)
        tr = T["geometry_msgs/msg/Transform"](
            translation=_vector3(ts, M[:3, 3]), rotation=_quaternion(ts, quaternion_xyzw(M[:3, :3]))
        )
        out.append(
            T["geometry_msgs/msg/TransformStamped"](header=header(ts, t_ns, parent), child_frame_id=child, transform=tr)
        )
    return T["tf2_msgs/msg/TFMessage"](transforms=out)


def odometry(ts: Any, t_ns: int, frame_id: str, child_frame_id: str, T_frame_child: np.ndarray) -> Any:
    """A nav_msgs/Odometry: the pose of child_frame_id in frame_id (zero covariance and twist)."""
    T = ts.types
    M = np.asarray(T_frame_child, float)
    p = M[:3, 3]
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=_quaternion(ts, quaternion_xyzw(M[:3, :3])),
    )
    twist = T["geometry_msgs/msg/Twist"](linear=_vector3(ts, np.zeros(3)), angular=_vector3(ts, np.zeros(3)))
    return T["nav_msgs/msg/Odometry"](
        header=header(ts, t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def image(ts: Any, t_ns: int, frame_id: str, rgb: np.ndarray) -> Any:
    """A sensor_msgs/Image of an (H, W, 3) uint8 RGB array (encoding rgb8)."""
    h, w = rgb.shape[:2]
    return ts.types["sensor_msgs/msg/Image"](
        header=header(ts, t_ns, frame_id),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=3 * w,
        data=np.ascontiguousarray(rgb, np.uint8).reshape(-1),
    )


def write_bag(path: str | Path, kind: str, messages: Iterable[BagMessage]) -> Path:
    """Write the messages, in the order given, to a bag of ``kind`` (ros1: a .bag file; sqlite3 / mcap: a
    ROS 2 bag folder) and return its path."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    if kind not in BAG_KINDS:
        raise ValueError(f"kind must be one of {BAG_KINDS}, got {kind!r}")
    path = Path(path)
    ts = typestore_for(kind)
    if kind == "ros1":
        writer: Any = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    connections: dict[str, Any] = {}
    with writer:
        for m in messages:
            if m.topic not in connections:
                connections[m.topic] = writer.add_connection(m.topic, m.msgtype, typestore=ts)
            writer.write(connections[m.topic], int(m.t_ns), serialize(m.msg, m.msgtype))
    return path
