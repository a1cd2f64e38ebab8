"""Write a synthetic KITTI raw drive (synced 10 Hz + the 100 Hz _extract OXTS) with ground truth.

``synth_drive(out_root, DriveConfig(...))`` writes, under ``out_root/<date>/``:

- ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``, ``calib_imu_to_velo.txt``: the REAL 2011_09_26 values (read
  with the readers from the shared samples); for ``size='small'`` the S_xx, K_xx, S_rect_xx and P_rect_xx of every
  camera are scaled to the small image (P' = diag(sx, sy, 1) P with sx = W'/W, sy = H'/H), so that the readers
  return the P_rect_02 that matches the small images.  An existing date folder with other calibration values is an
  error (one date folder holds one image size).
- ``<date>_drive_<NNNN>_sync/``: oxts/ (the 100 Hz records nearest each scan and their stamps), velodyne_points/
  (data/*.bin, timestamps.txt = scan times, timestamps_start/_end.txt = scan time -/+ half a revolution: the
  revolution behind the car to behind the car, facing forward at the scan time as on the real drives, whose
  timestamps.txt is the midpoint of the two; each scan is cast with the rolling shutter of synth.lidar, every
  column from the true pose at its own instant, points uncompensated), image_02/ (data/*.png, timestamps.txt =
  scan times: the camera is triggered when the LiDAR faces forward),
  groundtruth/ (docs/architecture.md: poses_imu.txt, poses_imu_100hz.txt, timestamps_100hz.txt, imu_biases.txt,
  road_mask/*.png; in addition velodyne_material/*.bin: one uint8 material id (scene.MAT_*) per point of the
  matching scan, and synth.json: the generator's parameters).
- ``<date>_drive_<NNNN>_extract/oxts``: every 100 Hz OXTS record.

The drive is assembled in a hidden ``.partial_<drive>`` folder and moved into place when complete, so an
interrupted run never leaves a drive that looks finished (the next run removes the leftover).  Same
configuration and seed, same bytes.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adi_prep.base.atomic import atomic_path, replace_dir
from adi_prep.base.png import write_png
from adi_prep.base.timer import StageTimer
from adi_prep.readers.calib import RAW_CALIB_FILES, load_raw_calib, read_calib_file, write_calib_file
from adi_prep.readers.oxts import write_oxts_dir
from adi_prep.readers.poses import write_poses_txt
from adi_prep.readers.timestamps import write_timestamps
from adi_prep.readers.velodyne import write_velodyne_bin
from adi_prep.synth.camera import CameraModel, RenderConfig, render
from adi_prep.synth.layout import LayoutConfig, RoadLayout, make_layout
from adi_prep.synth.lidar import LidarConfig, LidarScan, LidarSweep, column_times_ns, simulate_scan
from adi_prep.synth.motion import MotionResult, simulate_motion
from adi_prep.synth.motion_config import MotionConfig
from adi_prep.synth.scene import build_scene
from adi_prep.synth.scene_model import Scene, SceneConfig

KITTI_SIZE = (375, 1242)  # H, W of the rectified KITTI images


def default_calib_dir() -> Path:
    """The real KITTI 2011_09_26 calibration files shipped with the package (copied from a real raw date folder)."""
    return Path(__file__).resolve().parent / "data" / "2011_09_26"


class SynthError(RuntimeError):
    """A synthetic drive cannot be written (bad option, conflicting folder, missing calibration)."""


@dataclass(frozen=True)
class DriveConfig:
    """What to synthesise: frames, seed, size, drive number, road cross-section and sensor settings."""

    frames: int = 100
    seed: int = 0
    size: str = "kitti"  # 'kitti' (375 x 1242, 0.18 deg LiDAR steps) or 'small'
    drive_number: int = 9001
    date: str = "2011_09_26"
    n_lanes: int = 2
    marked: bool = True
    small_scale: float = 0.25
    small_azimuth_step_deg: float = 0.72
    kitti_azimuth_step_deg: float = 0.18
    s_start: float = 40.0  # the drive starts this far along the road, so that there are buildings behind it
    calib_dir: str | None = None  # folder with the real calib_*.txt (default: the shared samples)
    overwrite: bool = False
    threads: bool = True  # LiDAR in a worker thread beside the camera (same bytes either way)
    rolling_shutter: bool = True  # each LiDAR column from the pose at its own instant (False: instantaneous scans)
    scene: SceneConfig = field(default_factory=SceneConfig)


@dataclass
class FrameContext:
    """What a frame hook sees: index, time, scene, camera, sensor pose, the camera's pixel hits, and the LiDAR scan
    with the sensor pose at each of its columns' instants (None without the rolling shutter)."""

    index: int
    t: float
    scene: Scene
    camera: CameraModel
    T_layout_velo: np.ndarray
    hits: Any  # raycast.Hits
    image: np.ndarray
    mask: np.ndarray
    scan: LidarScan | None = None
    sweep: LidarSweep | None = None


def drive_name(cfg: DriveConfig, kind: str = "sync") -> str:
    """KITTI drive folder name, e.g. 2011_09_26_drive_9001_sync."""
    return f"{cfg.date}_drive_{cfg.drive_number:04d}_{kind}"


def image_size(cfg: DriveConfig) -> tuple[int, int]:
    """(H, W) of the drive's images."""
    if cfg.size == "kitti":
        return KITTI_SIZE
    if cfg.size == "small":
        return int(round(KITTI_SIZE[0] * cfg.small_scale)), int(round(KITTI_SIZE[1] * cfg.small_scale))
    raise SynthError(f"size must be 'kitti' or 'small', got {cfg.size!r}")


def lidar_config(cfg: DriveConfig, scan_rate_hz: float = 10.0) -> LidarConfig:
    """The LiDAR of this drive size, one revolution per scan."""
    step = cfg.kitti_azimuth_step_deg if cfg.size == "kitti" else cfg.small_azimuth_step_deg
    return LidarConfig(azimuth_step_deg=step, period_s=1.0 / scan_rate_hz, rolling_shutter=cfg.rolling_shutter)


def calibration_values(cfg: DriveConfig) -> dict[str, dict[str, np.ndarray | str]]:
    """The three calibration files' key -> values, real values with the image keys scaled for 'small'."""
    src = Path(cfg.calib_dir) if cfg.calib_dir else default_calib_dir()
    if not all((src / f).is_file() for f in RAW_CALIB_FILES):
        raise SynthError(
            f"{src}: the real calibration files {', '.join(RAW_CALIB_FILES)} are needed "
            "(pass --calib-dir with a KITTI date folder holding calib_*.txt)"
        )
    load_raw_calib(src)  # validates
    files = {name: read_calib_file(src / name) for name in RAW_CALIB_FILES}
    h, w = image_size(cfg)
    if (h, w) != KITTI_SIZE:
        sx, sy = w / KITTI_SIZE[1], h / KITTI_SIZE[0]
        cam = dict(files[RAW_CALIB_FILES[0]])
        scale = np.diag([sx, sy, 1.0])
        for c in range(4):
            for key in (f"S_0{c}", f"S_rect_0{c}"):
                if key in cam:
                    v = cam[key].reshape(2)
                    cam[key] = np.array([round(v[0] * sx), round(v[1] * sy)], dtype=np.float64)
            cam[f"S_rect_0{c}"] = np.array([w, h], dtype=np.float64)
            if f"K_0{c}" in cam:
                cam[f"K_0{c}"] = (scale @ cam[f"K_0{c}"].reshape(3, 3)).ravel()
            cam[f"P_rect_0{c}"] = (scale @ cam[f"P_rect_0{c}"].reshape(3, 4)).ravel()
        files[RAW_CALIB_FILES[0]] = cam
    out: dict[str, dict[str, np.ndarray | str]] = {}
    for name, values in files.items():
        text = (src / name).read_text().splitlines()
        header = {}
        for line in text:  # keep the non-numeric lines (calib_time) verbatim
            key, _, rest = line.partition(":")
            if key.strip() and key.strip() not in values:
                header[key.strip()] = rest.strip()
        out[name] = {**header, **values}
    return out


def write_calibration(date_dir: Path, cfg: DriveConfig) -> None:
    """Write the three calibration files into a date folder, or check that the ones there match."""
    values = calibration_values(cfg)
    date_dir.mkdir(parents=True, exist_ok=True)
    for name, content in values.items():
        path = date_dir / name
        if path.exists():
            have = read_calib_file(path)
            want = {k: v for k, v in content.items() if not isinstance(v, str)}
            same = set(have) == set(want) and all(np.allclose(have[k], want[k], rtol=1e-12, atol=0) for k in want)
            if not same:
                raise SynthError(
                    f"{path}: holds other calibration values than a '{cfg.size}' drive needs "
                    "(a date folder holds drives of one image size; use another --out)"
                )
            continue
        with atomic_path(path) as tmp:
            write_calib_file(tmp, content)


def camera_model(date_dir: Path) -> tuple[CameraModel, np.ndarray]:
    """Camera 2 model and T_velo<-imu from a date folder's calibration (through the readers)."""
    calib = load_raw_calib(date_dir)
    h, w = calib.image_size(2)
    return CameraModel(w, h, calib.P_rect_20, calib.T_cam0_velo), calib.T_velo_imu


def _layout_length(cfg: DriveConfig, motion_cfg: MotionConfig) -> float:
    duration = cfg.frames / motion_cfg.scan_rate_hz + motion_cfg.timing.lead_s + motion_cfg.timing.tail_s + 1.0
    return max(300.0, cfg.s_start + motion_cfg.speed.v_max * duration + 140.0)


def _layout_and_motion(cfg: DriveConfig) -> tuple[RoadLayout, MotionConfig, MotionResult]:
    """The drive's road layout, motion configuration and true motion (deterministic in the configuration)."""
    motion_cfg = MotionConfig(s_start=cfg.s_start)
    lc = LayoutConfig(length_m=_layout_length(cfg, motion_cfg), n_lanes=cfg.n_lanes)
    layout = make_layout(lc, seed=cfg.seed)
    return layout, motion_cfg, simulate_motion(layout, cfg.frames, cfg.seed, motion_cfg)


def drive_motion(cfg: DriveConfig) -> MotionResult:
    """The true motion and sensor records of the drive ``cfg`` describes (the same as synth_drive's)."""
    return _layout_and_motion(cfg)[2]


@dataclass
class _World:
    """One drive's world: camera, T_imu<-velo, true motion and OXTS records, the scene and the LiDAR."""

    cam: CameraModel
    T_imu_velo: np.ndarray
    motion_cfg: MotionConfig
    motion: MotionResult
    scene: Scene
    lidar_cfg: LidarConfig


def _build_world(date_dir: Path, cfg: DriveConfig) -> _World:
    """Write (or check) the calibration, then make the layout, the motion along it and the scene around it."""
    write_calibration(date_dir, cfg)
    cam, T_velo_imu = camera_model(date_dir)
    T_imu_velo = np.linalg.inv(T_velo_imu)
    layout, motion_cfg, motion = _layout_and_motion(cfg)
    ego_xy = (motion.T_layout_world @ motion.T_world_imu_100hz)[:, :2, 3]
    scene_cfg = cfg.scene if cfg.marked == cfg.scene.marked else _with(cfg.scene, marked=cfg.marked)
    scene = build_scene(layout, cfg.seed, scene_cfg, ego_xy=ego_xy)
    return _World(cam, T_imu_velo, motion_cfg, motion, scene, lidar_config(cfg, motion_cfg.scan_rate_hz))


def synth_drive(
    out_root: str | Path,
    cfg: DriveConfig,
    progress: Callable[[int], None] | None = None,
    frame_hook: Callable[[FrameContext], None] | None = None,
    timer: StageTimer | None = None,
) -> Path:
    """Write one synthetic drive (module doc) and return the path of its _sync folder.

    ``timer``, when given, receives the seconds spent per part: 'setup' (layout, motion, scene) once, 'sensors'
    (or 'lidar' and 'camera' without threads), 'write' (and 'hook') per frame, 'finish' once.
    """
    clock = timer if timer is not None else StageTimer()
    if cfg.frames < 1:
        raise SynthError(f"frames must be >= 1, got {cfg.frames}")
    if not 0 <= cfg.drive_number <= 9999:
        raise SynthError(f"drive number must be 0..9999, got {cfg.drive_number}")
    out_root = Path(out_root)
    date_dir = out_root / cfg.date
    sync_dir = date_dir / drive_name(cfg, "sync")
    extract_dir = date_dir / drive_name(cfg, "extract")
    if (sync_dir.exists() or extract_dir.exists()) and not cfg.overwrite:
        raise SynthError(f"{sync_dir}: already exists (use --overwrite to replace it)")
    world = _build_world(date_dir, cfg)
    clock.lap("setup")

    partial = date_dir / f".partial_{drive_name(cfg, 'sync')}"
    if partial.exists():
        shutil.rmtree(partial)
    p_sync = partial / sync_dir.name
    p_extract = partial / extract_dir.name
    _write_frames(world, cfg, p_sync, clock, progress, frame_hook)
    _write_records(world, cfg, p_sync, p_extract)
    for target, built in ((sync_dir, p_sync), (extract_dir, p_extract)):
        replace_dir(built, target)
    shutil.rmtree(partial)
    clock.lap("finish")
    return sync_dir


def _write_frames(
    world: _World,
    cfg: DriveConfig,
    p_sync: Path,
    clock: StageTimer,
    progress: Callable[[int], None] | None,
    frame_hook: Callable[[FrameContext], None] | None,
) -> None:
    """Simulate and write every frame: scan, image, road mask and per-point materials (then the hook)."""
    velo_dir = p_sync / "velodyne_points" / "data"
    img_dir = p_sync / "image_02" / "data"
    gt_dir = p_sync / "groundtruth"
    for d in (velo_dir, img_dir, gt_dir / "road_mask", gt_dir / "velodyne_material"):
        d.mkdir(parents=True, exist_ok=True)
    motion, scene, cam, lidar_cfg = world.motion, world.scene, world.cam, world.lidar_cfg
    T_lw = motion.T_layout_world
    scan_ns = motion.scan_times_ns
    t_rel = (scan_ns - scan_ns[0]) * 1e-9
    render_cfg = RenderConfig()
    pool = ThreadPoolExecutor(max_workers=1) if cfg.threads else None
    try:
        for k in range(cfg.frames):
            T_layout_velo = T_lw @ motion.T_world_imu_scan[k] @ world.T_imu_velo
            boxes = scene.boxes_at(float(t_rel[k]))
            sweep = _sweep(world, int(scan_ns[k]), float(t_rel[k]))
            # Separate random streams per sensor and frame: the LiDAR runs in a worker thread beside the camera
            # (numpy releases the GIL), and the bytes do not depend on the scheduling.
            rng_lidar = np.random.default_rng([cfg.seed, 1009, k, 0])
            rng_cam = np.random.default_rng([cfg.seed, 1009, k, 1])
            if pool is not None:
                job = pool.submit(simulate_scan, scene, lidar_cfg, T_layout_velo, boxes, rng_lidar, sweep)
                img, mask, hits = render(scene, cam, T_layout_velo, boxes, rng_cam, render_cfg)
                scan = job.result()
                clock.lap("sensors")
            else:
                scan = simulate_scan(scene, lidar_cfg, T_layout_velo, boxes, rng_lidar, sweep)
                clock.lap("lidar")
                img, mask, hits = render(scene, cam, T_layout_velo, boxes, rng_cam, render_cfg)
                clock.lap("camera")
            name = f"{k:010d}"
            write_velodyne_bin(velo_dir / f"{name}.bin", scan.points)
            (gt_dir / "velodyne_material" / f"{name}.bin").write_bytes(scan.material.astype(np.uint8).tobytes())
            write_png(img_dir / f"{name}.png", img)
            write_png(gt_dir / "road_mask" / f"{name}.png", mask)
            clock.lap("write")
            if frame_hook is not None:
                frame_hook(FrameContext(k, float(t_rel[k]), scene, cam, T_layout_velo, hits, img, mask, scan, sweep))
                clock.lap("hook")
            if progress is not None:
                progress(1)
    finally:
        if pool is not None:
            pool.shutdown()


def _sweep(world: _World, t_ref_ns: int, t_rel: float) -> LidarSweep | None:
    """The true sensor pose at each LiDAR column's instant and the boxes' velocities (None: no rolling shutter)."""
    if not world.lidar_cfg.rolling_shutter:
        return None
    T_world_imu = world.motion.poses_at(column_times_ns(world.lidar_cfg, t_ref_ns))
    poses = world.motion.T_layout_world @ T_world_imu @ world.T_imu_velo
    return LidarSweep(poses, world.scene.box_velocities_at(t_rel))


def _write_records(world: _World, cfg: DriveConfig, p_sync: Path, p_extract: Path) -> None:
    """Write the stamps, the synced and 100 Hz OXTS records, the true poses and biases, and synth.json."""
    motion, scene = world.motion, world.scene
    gt_dir = p_sync / "groundtruth"
    scan_ns = motion.scan_times_ns
    half = int(round(0.5e9 / world.motion_cfg.scan_rate_hz))
    write_timestamps(p_sync / "velodyne_points" / "timestamps.txt", scan_ns)
    write_timestamps(p_sync / "velodyne_points" / "timestamps_start.txt", scan_ns - half)
    write_timestamps(p_sync / "velodyne_points" / "timestamps_end.txt", scan_ns + half)
    write_timestamps(p_sync / "image_02" / "timestamps.txt", scan_ns)
    write_oxts_dir(p_sync / "oxts", motion.oxts_scan, motion.times_100hz_ns[motion.scan_oxts_index])
    write_oxts_dir(p_extract / "oxts", motion.oxts_100hz, motion.times_100hz_ns)
    write_poses_txt(gt_dir / "poses_imu.txt", motion.T_world_imu_scan)
    write_poses_txt(gt_dir / "poses_imu_100hz.txt", motion.T_world_imu_100hz)
    write_timestamps(gt_dir / "timestamps_100hz.txt", motion.times_100hz_ns)
    write_calib_file(gt_dir / "imu_biases.txt", {"accel_bias": motion.accel_bias, "gyro_bias": motion.gyro_bias})
    content_cfg = {k: v for k, v in asdict(cfg).items() if k not in ("threads", "overwrite")}  # not in the bytes
    params = {
        "generator": "adi_prep.synth",
        "config": _jsonable(content_cfg),
        "lidar": asdict(world.lidar_cfg),
        "image_size": list(image_size(cfg)),
        "sun_direction_layout": scene.sun.tolist(),
        "sun_intensity": scene.sun_intensity,
        "ambient": scene.ambient,
        "canopies_s": scene.canopies.tolist(),
        "asphalt_sidewalk_s": scene.asphalt_sidewalk.tolist(),
        "materials": dict(enumerate(_material_names())),
        "world": "local ENU at the first scan's IMU position",
    }
    (gt_dir / "synth.json").write_text(json.dumps(params, indent=1, sort_keys=True) + "\n")


def _material_names() -> tuple[str, ...]:
    from adi_prep.synth.materials import MATERIAL_NAMES

    return MATERIAL_NAMES


def _jsonable(value: object) -> object:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _with(cfg: SceneConfig, **changes: Any) -> SceneConfig:
    from dataclasses import replace

    return replace(cfg, **changes)
