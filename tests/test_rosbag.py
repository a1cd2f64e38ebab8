"""ROS bag reading (readers.rosbag, readers.ros_messages): the two real ROS 1 bags of ../shared/ros_bags, bags of
known contents written in the three storage formats (ROS 1, ROS 2 sqlite3, MCAP), and bad bags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from adi_prep.readers.errors import InputFormatError, KittiFormatError
from adi_prep.readers.ros_messages import decode_image
from adi_prep.readers.rosbag import (
    bag_topics,
    pick_topic,
    read_camera_info,
    read_gnss,
    read_imu,
    read_point_clouds,
    read_topic,
)
from adi_prep.synth import ros_bag as W


@pytest.fixture(scope="module")
def husky(shared_dir: Path) -> Path:
    """The real Husky bag: Imu, NavSatFix, Odometry (shared/README.md)."""
    return shared_dir / "ros_bags" / "husky_imu_gnss_odom.bag"


@pytest.fixture(scope="module")
def luminar(shared_dir: Path) -> Path:
    """The real Luminar bag: five PointCloud2 with per-point times."""
    return shared_dir / "ros_bags" / "luminar_pointcloud2.bag"


def test_real_husky_bag_topics_and_rates(husky: Path) -> None:
    """The shared README's counts: Imu 11,865 at 30 Hz, NavSatFix 989 at 2.5 Hz, Odometry 3,952; 395 s."""
    topics = {t.topic: t for t in bag_topics(husky)}
    assert topics["/imu/data"].msgtype == "sensor_msgs/msg/Imu" and topics["/imu/data"].count == 11865
    assert topics["/fix"].count == 989 and topics["/husky_velocity_controller/odom"].count == 3952
    assert topics["/imu/data"].rate_hz == pytest.approx(30.0, abs=0.1)
    assert topics["/fix"].rate_hz == pytest.approx(2.5, abs=0.05)
    span = (topics["/imu/data"].end_ns - topics["/imu/data"].start_ns) / 1e9
    assert span == pytest.approx(395.3, abs=1.0)


def test_real_husky_imu_and_fixes_are_physical(husky: Path) -> None:
    """A ground robot's IMU: mean specific force of gravity's size (9.80 m/s^2 at 42 deg N, Groves eq. 2.134),
    small mean rates; fixes at the bag's site with their own ENU covariance."""
    topics = bag_topics(husky)
    imu = read_imu(husky, pick_topic(topics, "imu", None, husky))
    assert len(imu.t_ns) == 11865 and np.all(np.diff(imu.t_ns) > 0)
    assert np.linalg.norm(imu.accel, axis=1).mean() == pytest.approx(9.80, abs=0.1)
    assert np.abs(imu.gyro.mean(0)).max() < 0.05
    assert np.allclose(np.linalg.norm(imu.orientation, axis=1), 1.0, atol=1e-6)  # unit quaternions
    gnss = read_gnss(husky, pick_topic(topics, "gnss", None, husky))
    assert len(gnss.t_ns) == 989
    assert 42.0 < np.median(gnss.lat_deg) < 43.0 and -72.0 < np.median(gnss.lon_deg) < -71.0
    assert np.all(gnss.cov_enu[:, 0, 0] > 0) and np.all(gnss.cov_enu[:, 2, 2] >= gnss.cov_enu[:, 0, 0])


def test_real_luminar_clouds_with_per_point_times(luminar: Path) -> None:
    """Five PointCloud2 of ~36k points; the time_sec/time_nsec fields give each point's time within one sweep:
    a span below the 11 Hz period (90 ms) and above 80 % of it, ending at the stamp."""
    topic = pick_topic(bag_topics(luminar), "lidar", None, luminar)
    clouds = list(read_point_clouds(luminar, topic))
    assert len(clouds) == 5
    for c in clouds:
        assert 30_000 < len(c.points) < 40_000 and c.points.dtype == np.float32
        assert c.time_field == "time_sec+time_nsec" and c.point_times is not None
        span = c.point_times.max() - c.point_times.min()
        assert 0.8 * 0.090 < span < 0.090 and abs(c.point_times.max()) < 1e-3
    assert np.median(np.linalg.norm(clouds[0].points[:, :3], axis=1)) > 5.0  # metres, not millimetres


def _known_messages(kind: str, n: int = 3) -> tuple[list, dict]:
    """Messages of known contents for every sensor role, and the arrays they were made from."""
    ts = W.typestore_for(kind)
    rng = np.random.default_rng(1)
    truth: dict = {"points": [], "times": [], "gyro": [], "accel": [], "fix": []}
    out = []
    for i in range(n):
        t = 1_700_000_000_000_000_000 + i * 100_000_000
        pts = rng.normal(0, 10, (50, 4)).astype(np.float32)
        dt = np.linspace(-0.1, 0, 50).astype(np.float32)
        truth["points"].append(pts), truth["times"].append(dt)
        out.append(
            W.BagMessage("/velodyne_points", "sensor_msgs/msg/PointCloud2", t, W.point_cloud2(ts, t, "velo", pts, dt))
        )
        g, a = rng.normal(0, 0.1, 3), rng.normal(0, 1, 3) + (0, 0, 9.81)
        truth["gyro"].append(g), truth["accel"].append(a)
        out.append(W.BagMessage("/imu", "sensor_msgs/msg/Imu", t + 1, W.imu(ts, t + 1, "imu", g, a)))
        fix = (48.0 + i * 1e-5, 11.0, 500.0 + i)
        truth["fix"].append(fix)
        cov = np.diag([0.25, 0.25, 1.0])
        out.append(W.BagMessage("/fix", "sensor_msgs/msg/NavSatFix", t + 2, W.nav_sat_fix(ts, t + 2, "gps", *fix, cov)))
    K = np.array([[700.0, 0, 620], [0, 700.0, 187], [0, 0, 1]])
    D = np.array([-0.3, 0.1, 0.001, -0.002, 0.0])
    out.append(
        W.BagMessage("/cam/info", "sensor_msgs/msg/CameraInfo", 5, W.camera_info(ts, 5, "cam", (375, 1242), K, D))
    )
    rgb = rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    out.append(W.BagMessage("/cam/image", "sensor_msgs/msg/Image", 6, W.image(ts, 6, "cam", rgb)))
    truth.update(K=K, D=D, rgb=rgb)
    return out, truth


@pytest.mark.parametrize("kind", W.BAG_KINDS)
def test_bag_round_trip_in_every_storage_format(tmp_path: Path, kind: str) -> None:
    """What was written is read back: points and per-point times bit for bit, rates, fixes, camera model."""
    messages, truth = _known_messages(kind)
    bag = W.write_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind, messages)
    topics = bag_topics(bag)
    assert {t.topic for t in topics} == {"/velodyne_points", "/imu", "/fix", "/cam/info", "/cam/image"}
    clouds = list(read_point_clouds(bag, pick_topic(topics, "lidar", None, bag)))
    assert len(clouds) == 3
    for c, p, dt in zip(clouds, truth["points"], truth["times"], strict=True):
        np.testing.assert_array_equal(c.points, p)
        np.testing.assert_array_equal(c.point_times, dt.astype(np.float64))
        assert c.time_field == "time" and c.frame_id == "velo"
    imu = read_imu(bag, "/imu")
    np.testing.assert_allclose(imu.gyro, np.stack(truth["gyro"]), rtol=0, atol=0)
    assert np.isnan(imu.orientation).all()  # written without orientation
    gnss = read_gnss(bag, "/fix")
    np.testing.assert_array_equal(gnss.lat_deg, [f[0] for f in truth["fix"]])
    assert gnss.cov_enu[0, 2, 2] == 1.0
    cam = read_camera_info(bag, pick_topic(topics, "camera_info", None, bag))
    np.testing.assert_array_equal(cam.K, truth["K"])
    np.testing.assert_array_equal(cam.D, truth["D"])
    assert (cam.height, cam.width, cam.distortion_model) == (375, 1242, "plumb_bob")
    rgb = next(read_topic(bag, "/cam/image", decode_image, lambda _: 0))
    np.testing.assert_array_equal(rgb, truth["rgb"])


def test_point_cloud_padding_big_endian_and_relative_ns_times() -> None:
    """A cloud with padded points, big-endian floats, an organised 2 x 2 layout with row padding and Ouster's
    uint32 't' field in ns: decoded by hand-built bytes."""
    from types import SimpleNamespace as NS

    from adi_prep.readers.ros_messages import decode_point_cloud

    pts = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [np.nan, 0, 0]], ">f4")
    t_ns = np.array([0, 25_000_000, 50_000_000, 75_000_000], ">u4")
    step, row = 20, 48  # 12 bytes xyz + 4 t + 4 padding; row: 2 points + 8 padding bytes
    data = bytearray(row * 2)
    for i in range(4):
        r, c = divmod(i, 2)
        o = r * row + c * step
        data[o : o + 12] = pts[i].tobytes()
        data[o + 12 : o + 16] = t_ns[i : i + 1].tobytes()
    fields = [
        NS(name=n, offset=o, datatype=d, count=1) for n, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("t", 12, 6))
    ]
    msg = NS(
        header=NS(stamp=NS(sec=10, nanosec=0), frame_id="os"),
        height=2,
        width=2,
        fields=fields,
        is_bigendian=True,
        point_step=step,
        row_step=row,
        data=np.frombuffer(bytes(data), np.uint8),
    )
    c = decode_point_cloud(msg, "x.bag topic /os")
    np.testing.assert_array_equal(c.points[:, :3], pts[:3].astype(np.float32))  # the NaN point dropped
    np.testing.assert_array_equal(c.points[:, 3], 0)
    np.testing.assert_allclose(c.point_times, [0.0, 0.025, 0.05])
    assert c.time_field == "t"


def test_bad_bags_name_the_file_and_topic(tmp_path: Path) -> None:
    """Missing, not a bag, cut short, ambiguous topics, a wrong requested type, stamps going backwards, a cloud
    without x/y/z: each an InputFormatError (still a KittiFormatError) naming the bag and what is wrong."""
    assert InputFormatError is KittiFormatError
    with pytest.raises(InputFormatError, match="bag not found"):
        bag_topics(tmp_path / "none.bag")
    text = tmp_path / "notes.bag"
    text.write_text("not a bag\n")
    with pytest.raises(InputFormatError, match=r"notes\.bag: not a readable"):
        bag_topics(text)
    messages, _ = _known_messages("ros1", n=4)
    bag = W.write_bag(tmp_path / "good.bag", "ros1", messages)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    with pytest.raises(InputFormatError, match=r"cut\.bag"):
        list(read_point_clouds(cut, "/velodyne_points"))
    topics = bag_topics(bag)
    with pytest.raises(InputFormatError, match="is sensor_msgs/msg/Imu, not sensor_msgs/msg/PointCloud2"):
        pick_topic(topics, "lidar", "/imu", bag)
    with pytest.raises(InputFormatError, match="no topic '/points'"):
        pick_topic(topics, "lidar", "/points", bag)
    ts = W.typestore_for("ros1")
    pts = np.zeros((5, 4), np.float32)
    two = [W.BagMessage(tp, "sensor_msgs/msg/PointCloud2", 1, W.point_cloud2(ts, 1, "v", pts)) for tp in ("/a", "/b")]
    amb = W.write_bag(tmp_path / "two.bag", "ros1", two)
    with pytest.raises(InputFormatError, match=r"several lidar topics \['/a', '/b'\]: choose one with --lidar-topic"):
        pick_topic(bag_topics(amb), "lidar", None, amb)
    back = [
        W.BagMessage("/a", "sensor_msgs/msg/PointCloud2", i, W.point_cloud2(ts, s, "v", pts))
        for i, s in enumerate((5, 3))
    ]
    unsorted = W.write_bag(tmp_path / "back.bag", "ros1", back)
    with pytest.raises(InputFormatError, match=r"back\.bag topic /a: message 1: stamp 3 ns is not after"):
        list(read_point_clouds(unsorted, "/a"))
    noxyz = W.point_cloud2(ts, 1, "v", pts)
    noxyz.fields[0].name = "u"
    bad = W.write_bag(tmp_path / "noxyz.bag", "ros1", [W.BagMessage("/a", "sensor_msgs/msg/PointCloud2", 1, noxyz)])
    with pytest.raises(InputFormatError, match=r"noxyz\.bag topic /a: PointCloud2 has no x field"):
        list(read_point_clouds(bad, "/a"))


def test_inspect_describes_a_bag(husky: Path, luminar: Path, tmp_path: Path) -> None:
    """`adi-prep inspect BAG`: the topics with their rates and what each sensor would use; no traceback on a
    file that is no bag."""
    from click.testing import CliRunner
    from roadseg_cli.adi_prep_main import main

    res = CliRunner().invoke(main, ["inspect", str(husky)])
    assert res.exit_code == 0, res.output
    assert "| /imu/data | sensor_msgs/msg/Imu | 11865 | 30.01 |" in res.output
    assert "  gnss: /fix" in res.output and "  lidar: -" in res.output
    res = CliRunner().invoke(main, ["inspect", str(luminar)])
    assert "first cloud: 35707 points in 'luminar_lidar', per-point times from 'time_sec+time_nsec'" in res.output
    (tmp_path / "x.bag").write_text("hello")
    res = CliRunner().invoke(main, ["inspect", str(tmp_path / "x.bag")])
    assert res.exit_code == 1 and "x.bag: not a readable ROS 1 / ROS 2 / MCAP bag" in res.output
    assert "Traceback" not in res.output
