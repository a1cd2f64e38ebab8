"""The ROS bag source (adi_prep.sources.bag), `adi-prep bag` and `roadseg predict --bag`.

The synthetic drive is written once as a KITTI raw drive and as a ROS 1 bag, a ROS 2 sqlite3 bag and an MCAP
bag (synth.drive_bag); the caches through the KITTI source and through each bag must agree: bit-identical where
the bag carries the same numbers (the float32 points, the RGB bytes, the stamps), and within the formats' own
quantisation where it does not (QUANTISED below; docs/own_data_bag.md lists them with their measured sizes).
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from adi_prep.cache.jobs import PrepConfig
from adi_prep.cache.source_run import run_input
from adi_prep.readers.errors import InputFormatError
from adi_prep.readers.ros_messages import StaticTransform, stamp_ns
from adi_prep.readers.rosbag import TopicCursor
from adi_prep.sources.bag import BagSource, Rectifier, pair_by_time, transform_between
from adi_prep.sources.registry import open_source
from adi_prep.synth import ros_bag as W
from adi_prep.synth.drive import DriveConfig, synth_drive
from adi_prep.synth.drive_bag import BagLayout, write_drive_bag
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main as adi_prep

N_FRAMES = 4
KINDS = ("ros1", "sqlite3", "mcap")
#: the datasets a bag cache may hold differently from the KITTI drive's, and why (docs/own_data_bag.md)
QUANTISED = {
    "calib/R0_rect": "the bag's camera is one rectified pinhole (CameraInfo R = I)",
    "calib/Tr_velo_to_cam": "R_rect_00 folded into T_cam_lidar, whose rotation /tf_static carries as a quaternion",
    "poses": "Odometry carries the rotation as a quaternion",
    "adi": "projection and registration through those quaternions: points on a pixel border change pixel",
    "depth": "the same",
    "normals": "the same",
    "label": "a bag carries no road labels: all 255 (unknown)",
    "sources": "the input's path",
}


def _bag_path(root: Path, kind: str) -> Path:
    return root / (f"drive_{kind}.bag" if kind == "ros1" else f"drive_{kind}")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The synthetic drive, its three bags and the KITTI source's cache."""
    root = tmp_path_factory.mktemp("bagworld")
    sync = synth_drive(root / "raw", DriveConfig(frames=N_FRAMES, size="small"))
    bags = {k: write_drive_bag(sync, _bag_path(root, k), k) for k in KINDS}
    ref = root / "kitti.h5"
    run_input(str(sync), str(ref), PrepConfig(pose_source="groundtruth"), kind="kitti")
    caches = {}
    for k in KINDS:  # `adi-prep bag` itself runs in the tests of bad bags and of --calib
        caches[k] = root / f"{k}.h5"
        run_input(str(bags[k]), str(caches[k]), PrepConfig(pose_source="given"), kind="bag")
    return {"root": root, "sync": sync, "bags": bags, "ref": ref, "caches": caches}


def _datasets(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path) as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_a_bag_of_the_synthetic_drive_gives_the_kitti_drives_cache(world: dict, kind: str) -> None:
    out = world["caches"][kind]
    a, b = _datasets(world["ref"]), _datasets(out)
    assert set(a) == set(b)
    differ = {
        n for n in a if a[n].shape != b[n].shape or not np.array_equal(a[n], b[n], equal_nan=a[n].dtype.kind == "f")
    }
    assert differ <= set(QUANTISED), differ - set(QUANTISED)
    assert {"rgb", "frame_ids", "timestamps_ns", "adi_valid"} <= set(
        a
    ) - differ  # the numbers the bag carries as they are
    # the projection through the calibration agrees to rounding
    for k in range(N_FRAMES):
        Pa = a["calib/P2"][k] @ a["calib/R0_rect"][k] @ a["calib/Tr_velo_to_cam"][k]
        Pb = b["calib/P2"][k] @ b["calib/R0_rect"][k] @ b["calib/Tr_velo_to_cam"][k]
        np.testing.assert_allclose(Pb, Pa, rtol=0, atol=1e-6 * np.abs(Pa).max())  # the cache stores float32
    np.testing.assert_allclose(b["poses"], a["poses"], rtol=0, atol=1e-12)
    assert (b["label"] == 255).all()
    # a handful of pixels move: at most one float16 step of the ADI in 0.5 % of its values, depth in 0.1 %
    dadi = np.abs(a["adi"].astype(float) - b["adi"].astype(float))
    assert np.nanmax(dadi) <= 1e-3 and (dadi > 0).mean() < 5e-3
    both = np.isfinite(a["depth"]) & np.isfinite(b["depth"])
    assert (a["depth"][both] != b["depth"][both]).mean() < 1e-3
    assert np.nanmax(np.abs(a["normals"].astype(float) - b["normals"].astype(float))) < 1e-2


def test_the_three_storages_give_the_same_cache(world: dict) -> None:
    a = _datasets(world["caches"]["ros1"])
    for kind in KINDS[1:]:
        b = _datasets(world["caches"][kind])
        assert set(a) == set(b)
        differ = {n for n in a if not np.array_equal(a[n], b[n], equal_nan=a[n].dtype.kind == "f")}
        assert differ == {"sources"}, (kind, differ)


def test_the_bag_source_reports_topics_pairing_and_camera(world: dict) -> None:
    src = open_source(world["bags"]["mcap"])
    lay = BagLayout()
    assert src.kind == "bag"
    assert src.used["lidar"] == lay.lidar and src.used["camera"] == lay.camera and src.used["odometry"] == lay.odometry
    assert src.pairing.text().startswith(f"{N_FRAMES} of {N_FRAMES} scans paired")
    kitti = open_source(world["sync"], "kitti").camera()
    cam = src.camera()
    np.testing.assert_array_equal(cam.P_rect, kitti.P_rect)  # CameraInfo carries P as float64 exactly
    # a quaternion carries a rotation only: KITTI's 7-digit rotation matrices are orthonormal to ~4e-8
    np.testing.assert_allclose(cam.T_lidar_imu, kitti.T_lidar_imu, rtol=0, atol=1e-7)
    np.testing.assert_allclose(cam.T_cam_lidar, kitti.R_rect @ kitti.T_cam_lidar, rtol=0, atol=1e-7)
    nav = src.navigation()
    assert nav.imu_gnss is not None and len(nav.imu_gnss.t_imu_ns) > 10 * N_FRAMES  # 100 Hz beside 10 Hz scans
    np.testing.assert_allclose(nav.imu_gnss.lever_arm_m, lay.gnss_lever_arm_m, atol=1e-12)
    r = CliRunner().invoke(adi_prep, ["inspect", str(world["bags"]["ros1"])])
    assert r.exit_code == 0, r.output
    assert "pairing: 4 of 4 scans paired" in r.output and "extrinsics from /tf_static" in r.output


def test_the_reader_is_small_picklable_and_reads_forward(world: dict) -> None:
    src = open_source(world["bags"]["ros1"])
    reader = src.reader()
    blob = pickle.dumps(reader)
    assert len(blob) < 2000
    kitti = open_source(world["sync"], "kitti")
    kr = kitti.reader()
    frames, kframes = src.frames(), kitti.frames()
    # the order a forward cache run reads: each frame's scan t after t-1 and t-2
    for k in range(N_FRAMES):
        for s in (max(k - 2, 0), max(k - 1, 0), k):
            np.testing.assert_array_equal(reader.read_scan(frames[s].scan), kr.read_scan(kframes[s].scan))
        np.testing.assert_array_equal(reader.read_image(frames[k].image), kr.read_image(kframes[k].image))
    assert reader.rewinds == 0
    copy = pickle.loads(blob)
    np.testing.assert_array_equal(copy.read_scan(frames[2].scan), kr.read_scan(kframes[2].scan))
    cursor = TopicCursor(world["bags"]["ros1"], src.used["lidar"], keep=2)
    for k in range(N_FRAMES):
        cursor.message(k)
    assert cursor.rewinds == 0
    assert stamp_ns(cursor.message(0).header) == frames[0].t_ns  # behind the last two kept: the topic is reopened
    assert cursor.rewinds == 1


def test_pairing_by_time_hand_values() -> None:
    ms = 1_000_000
    p = pair_by_time(np.array([0, 100, 200, 300]) * ms, np.array([3, 96, 260, 299, 302]) * ms, 20 * ms)
    assert p.pairs == [(0, 0), (1, 1), (3, 3)]  # scan 200 ms: nearest image 260 ms is 60 ms away
    assert p.unpaired_scans == [2] and p.worst_offset_ns == 4 * ms and p.unused_images == 2
    assert "3 of 4 scans paired" in p.text() and "scans left out (no image): 2" in p.text()


def test_transform_between_walks_the_static_tree_both_ways() -> None:
    def T(x: float, yaw: float) -> np.ndarray:
        M = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        M[:2, :2] = [[c, -s], [s, c]]
        M[0, 3] = x
        return M

    tree = [StaticTransform("base", "lidar", T(1.0, 0.5)), StaticTransform("base", "cam", T(2.0, -0.25))]
    # T_cam_lidar = T_cam_base T_base_lidar: a point at the lidar origin is at base (1, 0), cam (-1, 0) rotated
    got = transform_between(tree, "cam", "lidar")
    assert got is not None
    np.testing.assert_allclose(got, np.linalg.inv(T(2.0, -0.25)) @ T(1.0, 0.5), atol=1e-15)
    np.testing.assert_allclose(transform_between(tree, "lidar", "lidar"), np.eye(4))
    assert transform_between(tree, "cam", "imu") is None


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_undistortion_maps_each_output_pixel_to_where_the_model_images_it(model: str) -> None:
    K = np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]])
    D = np.array([-0.3, 0.1, 0.001, -0.002, 0.0]) if model == "plumb_bob" else np.array([0.05, -0.01, 0.002, 0.0])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    P = np.hstack([K * [[0.8], [0.8], [1]], np.zeros((3, 1))])
    rect = Rectifier(
        *(tuple(map(float, np.ravel(a))) for a in (K, D)), model, tuple(np.ravel(R)), tuple(np.ravel(P)), (240, 320)
    )
    mx, my = rect.maps()
    for u, v in [(10, 20), (160, 120), (300, 230)]:
        # the rectified pixel's ray, back in the raw camera frame, imaged through K and D (OpenCV's own model)
        ray = R.T @ np.linalg.solve(P[:, :3], [u, v, 1.0])
        pts = ray[None, None, :] / ray[2]
        proj = cv2.fisheye.projectPoints if model == "equidistant" else cv2.projectPoints
        args = (pts, np.zeros(3), np.zeros(3), K, D[:4] if model == "equidistant" else D)
        xy = (proj(*args) if model == "equidistant" else proj(pts, np.zeros(3), np.zeros(3), K, D))[0].ravel()
        np.testing.assert_allclose([mx[v, u], my[v, u]], xy, atol=1e-2)
    assert not rect.identity
    ident = Rectifier(
        tuple(np.ravel(K)),
        (0.0,) * 5,
        "plumb_bob",
        tuple(np.ravel(np.eye(3))),
        tuple(np.ravel(np.hstack([K, np.zeros((3, 1))]))),
        (240, 320),
    )
    assert ident.identity


def _small_bag(path: Path, kind: str, *, clouds=None, info: bool = True, tf: bool = True, stamps=None) -> Path:
    """A 3-frame bag: clouds (x, y, z, intensity), 8x12 images, CameraInfo, /tf_static."""
    ts = W.typestore_for(kind)
    rng = np.random.default_rng(0)
    stamps = [1_000_000_000 + k * 100_000_000 for k in range(3)] if stamps is None else stamps
    K = np.array([[10.0, 0, 6], [0, 10, 4], [0, 0, 1]])
    msgs = []
    if tf:
        msgs.append(
            W.BagMessage(
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                stamps[0],
                W.tf_static(ts, stamps[0], [("cam", "lidar", np.eye(4)), ("lidar", "imu", np.eye(4))]),
            )
        )
    for k, t in enumerate(stamps):
        tb = 1_000_000_000 + k * 100_000_000  # the bag's record times increase; the header stamps are ``stamps``
        pts = (rng.random((200, 4)) * [4, 4, 4, 1] + [-2, -2, 2, 0]).astype(np.float32)
        cloud = W.point_cloud2(ts, t, "lidar", pts) if clouds is None else clouds(ts, t)
        msgs.append(W.BagMessage("/points", "sensor_msgs/msg/PointCloud2", tb, cloud))
        msgs.append(
            W.BagMessage(
                "/image", "sensor_msgs/msg/Image", tb, W.image(ts, t, "cam", np.full((8, 12, 3), 40 * k, np.uint8))
            )
        )
        odo = W.odometry(ts, t, "odom", "imu", np.eye(4) + np.pad([[0, 0, 0, 0.5 * k]], ((0, 3), (0, 0))))
        msgs.append(W.BagMessage("/odom", "nav_msgs/msg/Odometry", tb, odo))
        if info:
            msgs.append(
                W.BagMessage(
                    "/camera_info",
                    "sensor_msgs/msg/CameraInfo",
                    tb,
                    W.camera_info(ts, t, "cam", (8, 12), K, np.zeros(5)),
                )
            )
    return W.write_bag(path, kind, msgs)


def _bag_cmd(bag: Path, out: Path, *more: str):
    return CliRunner().invoke(adi_prep, ["bag", "--bag", str(bag), "--out", str(out), "--pose-source", "given", *more])


def test_bad_bags_give_an_error_naming_the_bag_or_topic(tmp_path: Path) -> None:
    out = tmp_path / "c.h5"
    good = _small_bag(tmp_path / "good.bag", "ros1")
    r = _bag_cmd(good, out)
    assert r.exit_code == 0, r.output
    # missing topics
    r = _bag_cmd(good, tmp_path / "x.h5", "--camera-topic", "/nope")
    assert r.exit_code == 1 and "no topic '/nope'" in r.output and "good.bag" in r.output
    # no CameraInfo
    r = _bag_cmd(_small_bag(tmp_path / "noinfo.bag", "ros1", info=False), tmp_path / "x.h5")
    assert r.exit_code == 1 and "no CameraInfo topic for camera topic /image" in r.output
    # no /tf_static and no --calib
    r = _bag_cmd(_small_bag(tmp_path / "notf.bag", "ros1", tf=False), tmp_path / "x.h5")
    assert r.exit_code == 1 and "no transform between the camera frame 'cam' and the LiDAR frame 'lidar'" in r.output
    # duplicate and unsorted stamps
    for name, st in (
        ("dup", [1_000_000_000, 1_000_000_000, 1_200_000_000]),
        ("back", [1_100_000_000, 1_000_000_000, 1_200_000_000]),
    ):
        r = _bag_cmd(_small_bag(tmp_path / f"{name}.bag", "ros1", stamps=st), tmp_path / "x.h5")
        assert r.exit_code == 1 and "topic /points" in r.output and "is not after the previous one" in r.output, (
            r.output
        )
    # a truncated file
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    r = _bag_cmd(cut, tmp_path / "x.h5")
    assert r.exit_code == 1 and "cut.bag" in r.output and "Traceback" not in r.output, r.output

    # a point cloud without x / y / z
    def no_z(ts, t):
        c = W.point_cloud2(ts, t, "lidar", np.zeros((200, 4), np.float32))
        c.fields = [f for f in c.fields if f.name != "z"]
        return c

    r = _bag_cmd(_small_bag(tmp_path / "noz.bag", "ros1", clouds=no_z), tmp_path / "x.h5")
    assert r.exit_code == 1 and "topic /points" in r.output and "PointCloud2 has no z field" in r.output, r.output
    assert not (tmp_path / "x.h5").exists()


def test_a_rig_calibration_replaces_a_missing_tf_static(tmp_path: Path) -> None:
    from adi_prep.readers.rig_calib import CameraRig, write_rig_yaml

    bag = _small_bag(tmp_path / "notf", "sqlite3", tf=False)
    K = np.array([[10.0, 0, 6], [0, 10, 4], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.05]
    rig = write_rig_yaml(CameraRig(12, 8, K, T_cam_lidar=T, T_lidar_imu=np.eye(4)), tmp_path / "rig.yaml")
    src = BagSource(bag, calib=rig)
    np.testing.assert_allclose(src.camera().T_cam_lidar, T)
    r = _bag_cmd(bag, tmp_path / "c.h5", "--calib", str(rig))
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "c.h5") as f:
        np.testing.assert_allclose(f["calib/Tr_velo_to_cam"][0], T)


def test_an_imu_gnss_bag_is_no_source_but_gives_poses(tmp_path: Path) -> None:
    ts = W.typestore_for("mcap")
    msgs = [
        W.BagMessage(
            "/imu", "sensor_msgs/msg/Imu", 10 + k, W.imu(ts, 10 + k, "imu", np.zeros(3), np.array([0, 0, 9.8]))
        )
        for k in range(3)
    ]
    bag = W.write_bag(tmp_path / "imu_only", "mcap", msgs)
    with pytest.raises(InputFormatError, match="no PointCloud2 topic"):
        open_source(bag)
    r = CliRunner().invoke(adi_prep, ["inspect", str(bag)])
    assert r.exit_code == 0 and "not usable by `adi-prep bag`: no PointCloud2 topic" in r.output


@pytest.mark.usefixtures("one_torch_thread")
def test_predict_streams_a_bag_and_frames_selects_positions(world: dict, tmp_path: Path) -> None:
    from roadseg_cli.roadseg_main import main as roadseg

    from tests.test_predict_cli import _checkpoint

    ck = _checkpoint(tmp_path, "paper-fusion-s", h=32, w=64)
    out = tmp_path / "pred"
    args = ["predict", "--ckpt", str(ck), "--bag", str(world["bags"]["sqlite3"]), "--out", str(out), "--frames", "1:3"]
    r = CliRunner().invoke(roadseg, [*args, "--pose-source", "given", "--prep-workers", "0"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.glob("*.png")) == ["road_0000000001.png", "road_0000000002.png"]
    outd = tmp_path / "pred_drive"
    args = ["predict", "--ckpt", str(ck), "--drive", str(world["sync"]), "--out", str(outd), "--frames", "2:3"]
    r = CliRunner().invoke(roadseg, [*args, "--pose-source", "groundtruth", "--prep-workers", "0"])
    assert r.exit_code == 0, r.output
    for name in ("road_0000000002.png",):  # the same frame, the same pixels to 1/255
        a = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED).astype(int)
        b = cv2.imread(str(outd / name), cv2.IMREAD_UNCHANGED).astype(int)
        assert np.abs(a - b).max() <= 1, name
    r = CliRunner().invoke(
        roadseg,
        [
            "predict",
            "--ckpt",
            str(ck),
            "--drive",
            str(world["sync"]),
            "--out",
            str(tmp_path / "p2"),
            "--lidar-topic",
            "/x",
        ],
    )
    assert r.exit_code == 1 and "options of --bag only" in r.output
    shutil.rmtree(out)


def test_the_imus_mounting_is_read_against_the_vehicle_frame(world: dict) -> None:
    """With a base_link -> imu_link transform in /tf_static the IMU record carries its rotation (vehicle <- IMU,
    the filter then runs in the vehicle's axes: tests/test_sources.py); without one, none; another vehicle frame
    name through the option."""
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, 0.0, 0.9]
    plain = BagSource(world["bags"]["mcap"])
    assert plain.navigation().imu_gnss.R_vehicle_imu is None
    for frame, options in (("base_link", {}), ("chassis", {"vehicle_frame": "chassis"})):
        src = BagSource(world["bags"]["mcap"], **options)
        imu = src.frame_ids["imu"]
        src.transforms = [*plain.transforms, StaticTransform(frame, imu, T)]  # the cached /tf_static, extended
        np.testing.assert_allclose(src.navigation().imu_gnss.R_vehicle_imu, R, atol=1e-12)
