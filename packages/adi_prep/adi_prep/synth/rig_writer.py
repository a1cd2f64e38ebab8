"""The synthetic drive as a rig folder (sources.rig, docs/own_data_rig.md): the same scans, images and road masks as
its KITTI raw drive, rig.yaml with KITTI's rectification (so the projection keeps KITTI's exact numbers), the true
poses (poses.txt, full precision), and a raw 100 Hz IMU (the drive's OXTS accelerations and angular rates, the
motion's IMU grade) with GNSS fixes of an antenna on a lever arm (imu.csv, gnss.csv; rig.yaml's gnss_lever_arm).

Scans are written as .bin (copied), .pcd or .ply (binary float32: the same numbers); file names are the stamps
of the KITTI drive's velodyne_points and image_02 timestamps.txt.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adi_prep.base.atomic import replace_dir
from adi_prep.navigation.gnss_ins import ned_offset
from adi_prep.readers.images import png_size
from adi_prep.readers.raw import RawDrive
from adi_prep.readers.rig_calib import CameraRig, Rectification, write_rig_yaml
from adi_prep.readers.rig_files import SCAN_SUFFIXES, read_scan_file, write_scan_file
from adi_prep.readers.timestamps import read_timestamps
from adi_prep.synth.motion import MotionResult

#: the synthetic receiver: fix rate (Hz) and independent north / east / up errors (m), as the bench gnss section
GNSS_RATE_HZ = 5.0
GNSS_SIGMA_NEU = (0.3, 0.3, 0.6)
#: the antenna 0.4 m ahead of and 1.2 m above the IMU (the bench gnss section's lever arm)
GNSS_LEVER_ARM_M = (0.4, 0.0, 1.2)


@dataclass(frozen=True)
class RigWriteConfig:
    """How the rig folder is written: scan format, GNSS rate and errors, the random stream's seed."""

    scan_format: str = ".bin"
    gnss_rate_hz: float = GNSS_RATE_HZ
    gnss_sigma_neu: tuple[float, float, float] = GNSS_SIGMA_NEU
    gnss_lever_arm_m: tuple[float, float, float] = GNSS_LEVER_ARM_M  # IMU -> antenna, IMU axes (x fwd, y left, z up)
    seed: int = 0


def antenna_fixes(
    pos: np.ndarray,
    C_b_n: np.ndarray,
    lever_arm_b: np.ndarray,
    sigma_neu: tuple[float, float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """(F, 3) lat, lon (rad), h (m) of the antenna at C_b_n · lever arm (FRD) from the IMU positions ``pos`` (rad,
    rad, m), with independent N(0, sigma^2) north / east / up errors."""
    noise = rng.standard_normal((len(pos), 3)) * np.asarray(sigma_neu)
    lever = np.asarray(lever_arm_b, dtype=float)
    return np.stack(
        [ned_offset(p, C @ lever + np.array([n[0], n[1], -n[2]])) for p, C, n in zip(pos, C_b_n, noise, strict=True)]
    )


def _imu_csv(motion: MotionResult) -> tuple[str, np.ndarray]:
    """imu.csv of the drive's 100 Hz records (one row per epoch) and the row indices into the 100 Hz arrays."""
    t_ns, first = np.unique(motion.times_100hz_ns, return_index=True)
    rec = motion.oxts_100hz[first]
    cols = [rec[k] for k in ("wx", "wy", "wz", "ax", "ay", "az")]
    rows = [f"{t},{','.join(repr(float(c[i])) for c in cols)}" for i, t in enumerate(t_ns)]
    return "t_ns,gx,gy,gz,ax,ay,az\n" + "\n".join(rows) + "\n", first


def _gnss_csv(motion: MotionResult, first: np.ndarray, cfg: RigWriteConfig) -> str:
    """gnss.csv: fixes of the antenna every 1/gnss_rate_hz s with the configured errors and variances."""
    step = max(int(round(100.0 / cfg.gnss_rate_hz)), 1)
    idx = first[np.arange(step, len(first), step)]
    lla = motion.true_lla_100hz[idx]
    pos = np.stack([np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2]], -1)
    rng = np.random.default_rng([cfg.seed, 17])
    x, y, z = cfg.gnss_lever_arm_m
    lever_frd = np.array([x, -y, -z])  # forward-left-up -> the navigation body's forward-right-down
    fix = antenna_fixes(pos, motion.true_C_b_n_100hz[idx], lever_frd, cfg.gnss_sigma_neu, rng)
    var_n, var_e, var_u = (s * s for s in cfg.gnss_sigma_neu)
    rows = [
        f"{int(t)},{float(np.degrees(f[0]))!r},{float(np.degrees(f[1]))!r},{float(f[2])!r},{var_e!r},{var_n!r},{var_u!r},0"
        for t, f in zip(motion.times_100hz_ns[idx], fix, strict=True)
    ]
    return "t_ns,lat_deg,lon_deg,alt_m,var_e,var_n,var_u,status\n" + "\n".join(rows) + "\n"


def _rig_yaml(drive: RawDrive, path: Path, lever_arm_m: tuple[float, float, float]) -> None:
    """rig.yaml of camera 2: K = P_rect_02[:, :3], KITTI's rectification, T_cam_lidar = T_cam0<-velo
    (unrectified), T_lidar_imu = T_velo<-imu (reference.md §1)."""
    c = drive.calib
    h, w = png_size(drive.image_path(int(drive.frame_ids[0])))
    P = np.asarray(c.P_rect_20, dtype=float)
    rig = CameraRig(w, h, P[:, :3].copy(), T_cam_lidar=c.T_cam0_velo_unrect, T_lidar_imu=c.T_velo_imu,
                    name="kitti_cam2")  # fmt: skip
    write_rig_yaml(rig, path, Rectification(P, np.asarray(c.R_rect_00, dtype=float)[:3, :3]), lever_arm_m)


def _copy_frames(drive: RawDrive, out: Path, scan_format: str) -> None:
    """Scans, images and road masks under their stamps."""
    scan_ns = read_timestamps(drive.timestamps_path("velodyne"))
    image_ns = read_timestamps(drive.path / "image_02" / "timestamps.txt")
    gt = drive.groundtruth
    for sub in ("scans", "images", "labels"):
        (out / sub).mkdir(parents=True)
    for k, i in enumerate(int(x) for x in drive.frame_ids):
        scan = out / "scans" / f"{scan_ns[k]}{scan_format}"
        if scan_format == ".bin":
            shutil.copyfile(drive.velodyne_path(i), scan)
        else:
            write_scan_file(scan, read_scan_file(drive.velodyne_path(i)))
        shutil.copyfile(drive.image_path(i), out / "images" / f"{image_ns[k]}.png")
        if gt is not None and gt.has_road_masks():
            shutil.copyfile(gt.road_mask_path(i), out / "labels" / f"{image_ns[k]}.png")


def write_rig_folder(sync_dir: str | Path, out: str | Path, motion: MotionResult, cfg: RigWriteConfig) -> Path:
    """Write the synthetic KITTI drive at ``sync_dir`` (with its true ``motion``) as a rig folder ``out``
    (assembled beside it and moved into place when complete)."""
    if cfg.scan_format not in SCAN_SUFFIXES:
        raise ValueError(f"scan format must be one of {SCAN_SUFFIXES}, got {cfg.scan_format!r}")
    drive = RawDrive(sync_dir)
    out = Path(out)
    partial = out.parent / f".partial_{out.name}"
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    _rig_yaml(drive, partial / "rig.yaml", cfg.gnss_lever_arm_m)
    _copy_frames(drive, partial, cfg.scan_format)
    gt = drive.path / "groundtruth" / "poses_imu.txt"
    if gt.is_file():
        shutil.copyfile(gt, partial / "poses.txt")
    imu, first = _imu_csv(motion)
    (partial / "imu.csv").write_text(imu)
    (partial / "gnss.csv").write_text(_gnss_csv(motion, first, cfg))
    replace_dir(partial, out)
    return out
