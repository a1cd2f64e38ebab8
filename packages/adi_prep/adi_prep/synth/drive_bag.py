"""The synthetic drive as a ROS bag (ROS 1 .bag, ROS 2 sqlite3 or MCAP): the same scans, images, stamps and
calibration as its KITTI raw drive, with a raw 100 Hz IMU, GNSS fixes at the antenna, CameraInfo, /tf_static and
the ground-truth poses as nav_msgs/Odometry.

What the bag carries exactly as the KITTI drive does: the scans' float32 points and the RGB bytes (rgb8
Images), every stamp (ns). What it carries in ROS's own form (docs/own_data_bag.md, "Formats' quantisation"):
rotations as quaternions (/tf_static, Odometry), and the camera as one rectified pinhole: CameraInfo K = P's
pinhole = P_rect_02[:, :3], D = 0, R = I, P = P_rect_02, in the frame 'camera_rect' = R_rect_00 · camera 0
(KITTI's images are rectified already; ROS's stereo convention keeps camera 2's baseline in P[0, 3]).

The IMU is the drive's own 100 Hz IMU (the OXTS extract's ax..wz: the motion's IMU grade with its biases); the
fixes come from the re-simulated true motion (synth.drive.drive_motion with the drive's synth.json), made as the
synthetic rig folder's (synth.rig_writer), with the lever arm published as the frame 'gnss_link'.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adi_prep.readers.images import read_image
from adi_prep.readers.timestamps import read_timestamps
from adi_prep.readers.velodyne import read_velodyne_bin
from adi_prep.sources.kitti_raw import KittiRawSource
from adi_prep.synth import ros_bag as W
from adi_prep.synth.drive import DriveConfig, SynthError, drive_motion
from adi_prep.synth.rig_writer import GNSS_LEVER_ARM_M, GNSS_RATE_HZ, GNSS_SIGMA_NEU, antenna_fixes

#: ENU <- NEU axis swap (north and east exchanged) of the receiver's covariances (NavSatFix wants ENU, REP 145)
_NEU_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class BagLayout:
    """Topic and frame names of the synthetic bags (kitti2bag's where it has one)."""

    lidar: str = "/kitti/velo/pointcloud"
    camera: str = "/kitti/camera_color_left/image_raw"
    camera_info: str = "/kitti/camera_color_left/camera_info"
    imu: str = "/kitti/oxts/imu"
    gnss: str = "/kitti/oxts/gps/fix"
    odometry: str = "/groundtruth/odometry"
    tf_static: str = "/tf_static"
    lidar_frame: str = "velo_link"
    camera_frame: str = "camera_rect"
    imu_frame: str = "imu_link"
    gnss_frame: str = "gnss_link"
    world_frame: str = "world"
    gnss_rate_hz: float = GNSS_RATE_HZ  # the receiver as the synthetic rig folder's (synth.rig_writer)
    gnss_sigma_neu: tuple[float, float, float] = GNSS_SIGMA_NEU
    gnss_lever_arm_m: tuple[float, float, float] = GNSS_LEVER_ARM_M  # IMU -> antenna, IMU axes (x fwd, y left, z up)


def _drive_config(sync_dir: Path) -> DriveConfig:
    """The DriveConfig the motion was made with (groundtruth/synth.json)."""
    path = sync_dir / "groundtruth" / "synth.json"
    if not path.is_file():
        raise SynthError(f"{sync_dir}: no groundtruth/synth.json: not a synthetic drive")
    c = json.loads(path.read_text())["config"]
    return DriveConfig(
        frames=int(c["frames"]), seed=int(c["seed"]), s_start=float(c["s_start"]), n_lanes=int(c["n_lanes"])
    )


def _static(layout: BagLayout, src: KittiRawSource) -> list[tuple[str, str, np.ndarray]]:
    """/tf_static: camera_rect -> velo_link -> imu_link -> gnss_link (each T_parent_child as the pipeline uses it)."""
    cam = src.camera()
    T_lever = np.eye(4)
    T_lever[:3, 3] = layout.gnss_lever_arm_m
    return [
        (layout.camera_frame, layout.lidar_frame, cam.R_rect @ cam.T_cam_lidar),
        (layout.lidar_frame, layout.imu_frame, np.asarray(cam.T_lidar_imu)),
        (layout.imu_frame, layout.gnss_frame, T_lever),
    ]


def _sensor_messages(ts, layout: BagLayout, src: KittiRawSource) -> Iterator[W.BagMessage]:
    """The clouds, images and CameraInfos, and the ground-truth Odometry at the scan times."""
    frames = src.frames()
    cam = src.camera()
    t_img = read_timestamps(src.drive.timestamps_path("image_02"))
    P = np.asarray(cam.P_rect, float)
    model = (P[:, :3], "plumb_bob", np.zeros(5), np.eye(3), P)
    truth = src.navigation().given["groundtruth"]
    for k, f in enumerate(frames):
        assert f.scan is not None
        pts = read_velodyne_bin(f.scan)
        yield W.BagMessage(
            layout.lidar, "sensor_msgs/msg/PointCloud2", f.t_ns, W.point_cloud2(ts, f.t_ns, layout.lidar_frame, pts)
        )
        rgb = read_image(f.image)
        ti = int(t_img[k])
        info = W.camera_info_full(ts, ti, layout.camera_frame, rgb.shape[:2], model)
        yield W.BagMessage(layout.camera_info, "sensor_msgs/msg/CameraInfo", ti, info)
        yield W.BagMessage(layout.camera, "sensor_msgs/msg/Image", ti, W.image(ts, ti, layout.camera_frame, rgb))
        odo = W.odometry(ts, int(truth.t_ns[k]), layout.world_frame, layout.imu_frame, truth.T_world_imu[k])
        yield W.BagMessage(layout.odometry, "nav_msgs/msg/Odometry", int(truth.t_ns[k]), odo)


def _navigation_messages(ts, layout: BagLayout, cfg: DriveConfig, src: KittiRawSource) -> Iterator[W.BagMessage]:
    """The 100 Hz IMU (FLU, no orientation) and the receiver's fixes of the re-simulated motion."""
    motion = drive_motion(cfg)
    if not np.array_equal(motion.scan_times_ns, src.times.ns):
        raise SynthError(f"{src.location}: its scan times are not those of its synth.json's motion")
    t_ns, first = np.unique(motion.times_100hz_ns, return_index=True)  # one sample per IMU epoch
    rec = motion.oxts_100hz[first]
    gyro = np.stack([rec["wx"], rec["wy"], rec["wz"]], -1)
    accel = np.stack([rec["ax"], rec["ay"], rec["az"]], -1)
    for k, t in enumerate(t_ns):
        yield W.BagMessage(
            layout.imu, "sensor_msgs/msg/Imu", int(t), W.imu(ts, int(t), layout.imu_frame, gyro[k], accel[k])
        )
    step = max(int(round(motion.config.imu_rate_hz / layout.gnss_rate_hz)), 1)
    idx = first[np.arange(step, len(first), step)]  # as synth.rig_writer's gnss.csv
    lla = motion.true_lla_100hz[idx]
    pos = np.stack([np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]], -1)
    x, y, z = layout.gnss_lever_arm_m
    rng = np.random.default_rng([cfg.seed, 17])
    fix = antenna_fixes(pos, motion.true_C_b_n_100hz[idx], np.array([x, -y, -z]), layout.gnss_sigma_neu, rng)
    cov = _NEU_TO_ENU @ np.diag(np.square(layout.gnss_sigma_neu)) @ _NEU_TO_ENU.T
    for ti, p in zip(motion.times_100hz_ns[idx], fix, strict=True):
        msg = W.nav_sat_fix(ts, int(ti), layout.gnss_frame, np.degrees(p[0]), np.degrees(p[1]), p[2], cov)
        yield W.BagMessage(layout.gnss, "sensor_msgs/msg/NavSatFix", int(ti), msg)


def write_drive_bag(sync_dir: str | Path, out: str | Path, kind: str, layout: BagLayout = BagLayout()) -> Path:
    """Write a synthetic KITTI raw drive (synth.drive.synth_drive's _sync folder) as a bag of ``kind``
    (synth.ros_bag.BAG_KINDS; ros1: the .bag file ``out``, sqlite3 / mcap: the ROS 2 bag folder ``out``)."""
    src = KittiRawSource(sync_dir)
    cfg = _drive_config(Path(sync_dir))
    ts = W.typestore_for(kind)
    msgs = list(_sensor_messages(ts, layout, src)) + list(_navigation_messages(ts, layout, cfg, src))
    t0 = min(m.t_ns for m in msgs)
    tf = W.BagMessage(layout.tf_static, "tf2_msgs/msg/TFMessage", t0, W.tf_static(ts, t0, _static(layout, src)))
    msgs = [tf] + sorted(msgs, key=lambda m: m.t_ns)  # bag order = time order (stable: a frame's messages together)
    return W.write_bag(out, kind, msgs)
