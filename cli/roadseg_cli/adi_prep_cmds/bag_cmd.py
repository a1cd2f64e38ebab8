"""`adi-prep bag`: a ROS 1 / ROS 2 / MCAP bag -> an HDF5 cache, through the bag source (adi_prep.sources.bag)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from roadseg_cli.adi_prep_cmds.kitti_cmd import adi_options, run_sequence_cache, sequence_cache_options
from roadseg_cli.options import POSITIVE

#: the topic options (role -> flag), in --help order
TOPIC_ROLES = ("lidar", "camera", "camera_info", "imu", "gnss", "odometry")


def bag_source_options(f: Callable) -> Callable:
    """--lidar-topic ... --odometry-topic, --calib and --pair-tolerance-ms (shared with `roadseg predict --bag`)."""
    what = {
        "lidar": "PointCloud2 topic of the LiDAR (the frames)",
        "camera": "Image or CompressedImage topic",
        "camera_info": "CameraInfo topic of the camera",
        "imu": "Imu topic (raw IMU for the filter / smoother)",
        "gnss": "NavSatFix topic (GNSS fixes for the filter / smoother)",
        "odometry": "Odometry topic (pose source 'given')",
    }
    opts = [
        click.option(
            f"--{r.replace('_', '-')}-topic", f"{r}_topic", default=None, help=f"{what[r]}; default: the only one."
        )
        for r in TOPIC_ROLES
    ]
    opts += [
        click.option(
            "--calib",
            type=click.Path(exists=True, path_type=Path),
            default=None,
            help="Extrinsics (and intrinsics where the bag has no CameraInfo) for a bag without /tf_static: a "
            "rig.yaml, KITTI calibration folder, ROS CameraInfo YAML or Kalibr camchain (readers.rig_calib).",
        ),
        click.option(
            "--pair-tolerance-ms",
            type=POSITIVE,
            default=None,
            help="A scan takes the camera image nearest in time if within this (default 50 ms); scans without "
            "one are left out (reported).",
        ),
    ]
    for opt in reversed(opts):
        f = opt(f)
    return f


def bag_options_of(opts: dict[str, Any]) -> dict[str, Any]:
    """The bag source's options (sources.bag.BAG_OPTIONS) from the command's, removed from ``opts``."""
    keys = [f"{r}_topic" for r in TOPIC_ROLES] + ["calib", "pair_tolerance_ms"]
    out = {k: opts.pop(k) for k in keys}
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in out.items() if v is not None}


@click.command("bag")
@click.option(
    "--bag",
    "bag_path",
    type=click.Path(exists=True, path_type=Path),
    required=True,
    help="A ROS 1 .bag, a ROS 2 bag folder (sqlite3 or MCAP) or an .mcap file.",
)
@sequence_cache_options(
    "Motion-compensate every scan to its stamp with the bag's poses (the clouds' own point times where they have "
    "them; recorded in the cache's params)."
)
@bag_source_options
@adi_options
def bag(bag_path: Path, out: Path, frames: str | None, deskew: bool, **opts: Any) -> None:
    """Preprocess a ROS bag into an HDF5 cache: RGB, 3-channel ADI, depth, normals, poses (no labels).

    Frames are the LiDAR topic's clouds, each with the camera image nearest in time (`adi-prep inspect BAG`
    shows the topics and the pairing). Poses: --pose-source smoother / filter from the Imu and NavSatFix
    topics, or given from an Odometry topic. --timestamp-fallback does not apply to bags.
    """
    source_options = bag_options_of(opts)
    run_sequence_cache(bag_path, "bag", out, frames, deskew, opts, source_options)
