"""`adi-prep rig`: a rig folder (rig.yaml, scans/, images/, poses or IMU + GNSS; docs/own_data_rig.md) -> an HDF5
training/inference cache, as `adi-prep kitti` does for a KITTI drive."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

from roadseg_cli.adi_prep_cmds.kitti_cmd import adi_options, run_sequence_cache, sequence_cache_options
from roadseg_cli.options import POSITIVE


def _default_pose_source(root: Path) -> str:
    """'given' for a rig folder with a poses.txt, else 'smoother' (from imu.csv + gnss.csv)."""
    return "given" if (root / "poses.txt").is_file() else "smoother"


@click.command("rig")
@click.option(
    "--root",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Rig folder: rig.yaml, scans/<t_ns>.bin|pcd|ply, images/<t_ns>.png|jpg, optional labels/, poses.txt, "
    "imu.csv + gnss.csv.",
)
@sequence_cache_options("Motion-compensate every scan to its stamp with the rig's poses (as `kitti --deskew`).")
@click.option(
    "--pair-tolerance-ms",
    type=POSITIVE,
    default=20.0,
    show_default=True,
    help="Largest time between a scan and its image (ms); a scan without an image that close is an error.",
)
@adi_options
def rig(root: Path, out: Path, frames: str | None, pair_tolerance_ms: float, deskew: bool, **cache_opts: Any) -> None:
    """Preprocess a rig folder into an HDF5 cache: RGB (undistorted), 3-channel ADI, depth, normals, labels.

    Poses: --pose-source given takes poses.txt; filter / smoother run the loosely coupled INS/GNSS filter and the
    RTS smoother on imu.csv + gnss.csv. Without --pose-source: given when the folder has a poses.txt, else
    smoother. Scans are paired with the images nearest in time (reported in the cache's params).
    """
    if click.get_current_context().get_parameter_source("pose_source") == ParameterSource.DEFAULT:
        cache_opts["pose_source"] = _default_pose_source(root)
    run_sequence_cache(root, "rig", out, frames, deskew, cache_opts, {"pair_tolerance_ms": pair_tolerance_ms})
