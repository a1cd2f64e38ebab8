"""ROS 1 bags, ROS 2 bags (sqlite3 and MCAP) through ``rosbags`` (pure Python, no ROS install): the topics a
bag holds and their messages, decoded by readers.ros_messages.

A bag is a file (ROS 1 ``.bag``, ``.mcap``) or a ROS 2 bag folder (``metadata.yaml`` + storage files).
Topics are chosen by name, or found by message type when the bag holds exactly one of that type. Every
problem is an InputFormatError naming the bag and the topic: a file that is no bag or is cut short, a missing
or ambiguous topic, stamps that go backwards or repeat.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from adi_prep.readers.errors import InputFormatError, KittiMissingError
from adi_prep.readers.ros_messages import (
    CameraModel,
    CloudPoints,
    GnssFix,
    ImuSample,
    OdometrySample,
    StaticTransform,
    decode_camera_info,
    decode_fix,
    decode_imu,
    decode_odometry,
    decode_point_cloud,
    decode_tf_message,
    stamp_ns,
)

#: what each sensor role reads, by ROS message type (ROS 2 names; rosbags reports ROS 1 types the same way)
ROLE_TYPES = {
    "lidar": ("sensor_msgs/msg/PointCloud2",),
    "camera": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "imu": ("sensor_msgs/msg/Imu",),
    "gnss": ("sensor_msgs/msg/NavSatFix",),
    "odometry": ("nav_msgs/msg/Odometry",),
}
#: the topic static transforms are published on (tf2_ros's static broadcaster)
TF_STATIC_TOPIC = "/tf_static"

T = TypeVar("T")


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag: message type, count and the span of its bag record times (ns)."""

    topic: str
    msgtype: str
    count: int
    start_ns: int
    end_ns: int

    @property
    def rate_hz(self) -> float:
        """Mean message rate over the topic's span (0 for fewer than two messages)."""
        span = (self.end_ns - self.start_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """A rosbags AnyReader over one bag; a missing path, a file that is no bag or a damaged one raise
    InputFormatError naming it."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise KittiMissingError(path, "bag not found")
    try:
        # ROS 2 bags written without their message definitions are read with the standard ROS 2 types
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise InputFormatError(path, f"not a readable ROS 1 / ROS 2 / MCAP bag ({exc})") from None
    try:
        yield reader
    finally:
        reader.close()


def bag_topics(path: str | Path, spans: bool = True) -> list[BagTopic]:
    """Every topic of a bag with its type and message count, in topic order; with ``spans`` the time span of its
    records too (that reads every message; without it start_ns = end_ns = 0, enough to choose topics)."""
    with open_bag(path) as reader:
        out = []
        for conn in sorted(reader.connections, key=lambda c: c.topic):
            if not spans:
                out.append(BagTopic(conn.topic, conn.msgtype, int(conn.msgcount), 0, 0))
                continue
            stamps = [t for _, t, _ in _messages(reader, path, [conn])]
            start, end = (min(stamps), max(stamps)) if stamps else (0, 0)
            out.append(BagTopic(conn.topic, conn.msgtype, len(stamps), start, end))
        return out


def pick_topic(topics: list[BagTopic], role: str, requested: str | None, path: str | Path) -> str | None:
    """The topic to read for a sensor role: the requested one (checked for its type), else the only topic of
    the role's types; None when the bag has none and none was requested; an error when several could be meant."""
    types = ROLE_TYPES[role]
    if requested is not None:
        match = [t for t in topics if t.topic == requested]
        if not match:
            raise InputFormatError(path, f"no topic {requested!r} (topics: {[t.topic for t in topics]})")
        if match[0].msgtype not in types:
            raise InputFormatError(path, f"topic {requested!r} is {match[0].msgtype}, not {' or '.join(types)}")
        return requested
    found = [t.topic for t in topics if t.msgtype in types]
    if len(found) > 1:
        raise InputFormatError(path, f"several {role} topics {found}: choose one with --{role.replace('_', '-')}-topic")
    return found[0] if found else None


def _messages(reader: Any, path: str | Path, connections: list) -> Iterator[tuple[Any, int, bytes]]:
    """(connection, bag time ns, raw bytes) of the connections' messages; a cut-short bag is an error."""
    try:
        yield from reader.messages(connections=connections)
    except Exception as exc:  # rosbags raises its own reader errors, struct and lz4 errors on damaged chunks
        raise InputFormatError(path, f"cannot read its messages, the bag is damaged or cut short ({exc})") from None


def read_topic(
    path: str | Path,
    topic: str,
    decode: Callable[[Any, str], T],
    stamp: Callable[[T], int],
    frames: slice | None = None,
) -> Iterator[T]:
    """Decoded messages of one topic in bag order (optionally only positions ``frames``), their stamps checked
    to increase strictly."""
    where = f"{path} topic {topic}"
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise InputFormatError(path, f"no topic {topic!r}")
        wanted = range(sum(c.msgcount for c in conns))[frames] if frames is not None else None
        if wanted is not None and not len(wanted):
            return
        last = None
        for i, (conn, _, raw) in enumerate(_messages(reader, path, conns)):
            if wanted is not None and i not in wanted:
                continue
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # rosbags' deserialiser raises plain errors on truncated messages
                raise InputFormatError(where, f"message {i} does not deserialise as {conn.msgtype} ({exc})") from None
            item = decode(msg, where)
            t = stamp(item)
            if last is not None and t <= last:
                raise InputFormatError(where, f"message {i}: stamp {t} ns is not after the previous one ({last} ns)")
            last = t
            yield item
            if wanted is not None and i >= wanted[-1]:  # the rest of the topic is not asked for
                return


def read_point_clouds(path: str | Path, topic: str, frames: slice | None = None) -> Iterator[CloudPoints]:
    """The point clouds of a PointCloud2 topic, one at a time."""
    return read_topic(path, topic, decode_point_cloud, lambda c: c.t_ns, frames)


@dataclass(frozen=True)
class ImuSeries:
    """An Imu topic as arrays: stamps (ns), angular rates (N, 3) rad/s, specific forces (N, 3) m/s^2,
    orientations (N, 4) x, y, z, w (NaN where none), in the IMU's frame ``frame_id``."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    orientation: np.ndarray
    frame_id: str


def _all_messages(path: str | Path, topic: str, decode: Callable[[Any], T], what: str) -> list[T]:
    """Every message of a topic decoded (stamps checked by read_topic); an empty topic is an error."""
    out: list[T] = list(read_topic(path, topic, lambda m, w: decode(m), lambda x: x.t_ns))  # type: ignore[attr-defined]
    if not out:
        raise InputFormatError(path, f"topic {topic!r} holds no {what} messages")
    return out


def read_imu(path: str | Path, topic: str) -> ImuSeries:
    """All samples of an Imu topic."""
    s: list[ImuSample] = _all_messages(path, topic, decode_imu, "Imu")
    return ImuSeries(
        np.array([x.t_ns for x in s], np.int64),
        np.stack([x.gyro for x in s]),
        np.stack([x.accel for x in s]),
        np.stack([x.orientation for x in s]),
        s[0].frame_id,
    )


@dataclass(frozen=True)
class GnssSeries:
    """A NavSatFix topic as arrays: stamps (ns), latitude / longitude (deg), altitude (m), ENU covariances
    (N, 3, 3) m^2 (NaN where unknown), status (-1 = no fix)."""

    t_ns: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    cov_enu: np.ndarray
    status: np.ndarray
    frame_id: str


def read_gnss(path: str | Path, topic: str) -> GnssSeries:
    """All fixes of a NavSatFix topic (no-fix messages included, flagged by status)."""
    s: list[GnssFix] = _all_messages(path, topic, decode_fix, "NavSatFix")
    lat, lon, alt = (np.array([getattr(x, k) for x in s]) for k in ("lat_deg", "lon_deg", "alt_m"))
    status = np.array([x.status for x in s], np.int8)
    return GnssSeries(
        np.array([x.t_ns for x in s], np.int64), lat, lon, alt, np.stack([x.cov_enu for x in s]), status, s[0].frame_id
    )


def read_odometry(path: str | Path, topic: str) -> list[OdometrySample]:
    """All messages of an Odometry topic."""
    return list(read_topic(path, topic, lambda m, w: decode_odometry(m), lambda x: x.t_ns))


def read_camera_info(path: str | Path, topic: str) -> CameraModel:
    """The camera model of a CameraInfo topic (its first message; later ones must agree)."""
    models = read_topic(path, topic, _camera_info_with_stamp, lambda x: x[0])
    first = next(models, None)
    if first is None:
        raise InputFormatError(path, f"topic {topic!r} holds no CameraInfo messages")
    for _, m in models:
        if not (np.allclose(m.K, first[1].K) and np.allclose(m.D, first[1].D)):
            raise InputFormatError(path, f"topic {topic!r}: the camera model changes within the bag")
    return first[1]


def _camera_info_with_stamp(msg: Any, where: str) -> tuple[int, CameraModel]:
    """(stamp ns, model) of one CameraInfo message."""
    return stamp_ns(msg.header), decode_camera_info(msg, where)


def read_stamps(path: str | Path, topic: str) -> np.ndarray:
    """The header stamps (ns) of every message of a topic, checked to increase strictly (read_topic)."""
    return np.array(list(read_topic(path, topic, lambda m, w: stamp_ns(m.header), lambda t: t)), dtype=np.int64)


def read_tf_static(path: str | Path, topic: str = TF_STATIC_TOPIC) -> list[StaticTransform]:
    """Every static transform of the bag (none when it has no such topic); latched copies of one transform
    repeat it, the last one counts."""
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:  # (rosbags reads every topic for an empty connection list)
            return []
        out: dict[tuple[str, str], StaticTransform] = {}
        for i, (conn, _, raw) in enumerate(_messages(reader, path, conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # rosbags' deserialiser raises plain errors on truncated messages
                raise InputFormatError(f"{path} topic {topic}", f"message {i} does not deserialise ({exc})") from None
            for t in decode_tf_message(msg, f"{path} topic {topic}"):
                out[(t.parent, t.child)] = t
        return list(out.values())


class TopicCursor:
    """Messages of one topic by position, in one process: reads forward through the bag (never the whole bag per
    message) and keeps the last ``keep`` raw messages, so that the frames t, t-1, t-2 of a forward run are read
    once; a position behind those reopens the topic (counted in ``rewinds``)."""

    def __init__(self, path: str | Path, topic: str, keep: int = 4) -> None:
        self.path, self.topic, self.keep = str(path), topic, keep
        self.rewinds = 0
        self._reader: Any = None
        self._it: Iterator[tuple[Any, int, bytes]] | None = None
        self._next = 0  # position of the message the iterator yields next
        self._recent: dict[int, tuple[Any, bytes]] = {}

    def _open(self) -> None:
        self.close()
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            self._reader = AnyReader([Path(self.path)], default_typestore=get_typestore(Stores.LATEST))
            self._reader.open()
        except Exception as exc:  # the bag changed or vanished since it was opened for its frames
            raise InputFormatError(self.path, f"cannot reopen the bag ({exc})") from None
        conns = [c for c in self._reader.connections if c.topic == self.topic]
        if not conns:
            raise InputFormatError(self.path, f"no topic {self.topic!r}")
        self._it = _messages(self._reader, self.path, conns)
        self._next = 0

    def message(self, position: int) -> Any:
        """The deserialised message at a position of the topic."""
        if position not in self._recent:
            if self._it is None or position < self._next:
                if self._it is not None:
                    self.rewinds += 1
                self._open()
            assert self._it is not None
            while self._next <= position:
                got = next(self._it, None)
                if got is None:
                    raise InputFormatError(f"{self.path} topic {self.topic}", f"no message {position}: the bag changed")
                self._recent[self._next] = (got[0], got[2])
                self._next += 1
                for old in [k for k in self._recent if k <= self._next - 1 - self.keep]:
                    del self._recent[old]
        conn, raw = self._recent[position]
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # rosbags' deserialiser raises plain errors on truncated messages
            raise InputFormatError(
                f"{self.path} topic {self.topic}", f"message {position} does not deserialise ({exc})"
            ) from None

    def close(self) -> None:
        """Close the bag (a later message reopens it)."""
        if self._reader is not None:
            self._reader.close()
        self._reader, self._it, self._recent = None, None, {}


def is_bag(path: str | Path) -> bool:
    """Whether a path looks like a bag: a .bag or .mcap file, or a ROS 2 bag folder (metadata.yaml)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in (".bag", ".mcap")


def roles_used(topics: list[BagTopic], path: str | Path) -> tuple[dict[str, str | None], list[str]]:
    """The topic each sensor role would read (None: absent) and the problems found choosing them."""
    used: dict[str, str | None] = {}
    problems: list[str] = []
    for role in ROLE_TYPES:
        try:
            used[role] = pick_topic(topics, role, None, path)
        except InputFormatError as exc:
            used[role] = None
            problems.append(exc.problem)
    if used["camera"] and not used["camera_info"]:
        problems.append(f"camera topic {used['camera']} has no CameraInfo topic: images cannot be projected")
    return used, problems


def describe_bag(path: str | Path) -> tuple[str, list[str]]:
    """(text, problems): every topic with type, count, rate and time span, and what each sensor role would use."""
    topics = bag_topics(path)
    lines = [f"ROS bag {path}", "", "| topic | type | messages | rate (Hz) | span (s) |", "|---|---|---|---|---|"]
    for t in topics:
        span = (t.end_ns - t.start_ns) / 1e9
        lines.append(f"| {t.topic} | {t.msgtype} | {t.count} | {t.rate_hz:.2f} | {span:.1f} |")
    starts = [t.start_ns for t in topics if t.count]
    if starts:
        span = (max(t.end_ns for t in topics) - min(starts)) / 1e9
        lines += ["", f"time span: {span:.1f} s from {min(starts)} ns"]
    used, problems = roles_used(topics, path)
    lines += ["", "would use:"] + [f"  {role}: {topic or '-'}" for role, topic in used.items()]
    lines += _first_messages(path, used, problems)
    if problems:
        lines += ["", "problems:"] + [f"  - {p}" for p in problems]
    return "\n".join(lines), problems


def _first_messages(path: str | Path, used: dict[str, str | None], problems: list[str]) -> list[str]:
    """What the first point cloud and the camera model of the topics in use hold (problems appended)."""
    lines: list[str] = []
    try:
        if used["lidar"]:
            cloud = next(read_point_clouds(path, used["lidar"], slice(0, 1)))
            times = f"per-point times from '{cloud.time_field}'" if cloud.time_field else "no per-point times"
            lines.append(f"  first cloud: {len(cloud.points)} points in '{cloud.frame_id}', {times}")
        if used["camera_info"]:
            cam = read_camera_info(path, used["camera_info"])
            lines.append(
                f"  camera: {cam.width}x{cam.height}, {cam.distortion_model or 'no'} distortion, fx {cam.K[0, 0]:.1f}"
            )
    except InputFormatError as exc:
        problems.append(str(exc))
        lines.append(f"  unreadable: {exc}")
    return lines
