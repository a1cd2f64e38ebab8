"""`adi-prep synth`: write a synthetic KITTI raw drive (and optionally a data_road-style set) with ground truth."""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command("synth")
@click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Root folder: DIR/<date>/<date>_drive_<NNNN>_sync (+ _extract), DIR/data_road with --road.",
)
@click.option("--frames", default=100, show_default=True, type=click.IntRange(min=1), help="Scans in the drive.")
@click.option("--seed", default=0, show_default=True, type=int, help="Same seed, same bytes.")
@click.option(
    "--size",
    default="kitti",
    show_default=True,
    type=click.Choice(["kitti", "small"]),
    help="kitti: 375x1242 images, 0.18 deg LiDAR steps (~120k points); small: 1/4 images, 0.72 deg.",
)
@click.option(
    "--drive-number",
    default=9001,
    show_default=True,
    type=click.IntRange(0, 9999),
    help="NNNN of the drive folder name.",
)
@click.option("--road", is_flag=True, help="Also write DIR/data_road (um, umm, uu drives) and its mapping file.")
@click.option(
    "--road-frames",
    default=20,
    show_default=True,
    type=click.IntRange(min=1),
    help="Training frames per road category.",
)
@click.option(
    "--road-test-frames",
    default=None,
    type=click.IntRange(min=0),
    help="Testing frames per road category [default: half of --road-frames].",
)
@click.option(
    "--road-stride",
    default=3,
    show_default=True,
    type=click.IntRange(min=1),
    help="Scans between consecutive road frames of a category drive.",
)
@click.option(
    "--calib-dir",
    default=None,
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="KITTI date folder whose calib_*.txt to use [default: the real 2011_09_26 files shipped with the package].",
)
@click.option("--overwrite", is_flag=True, help="Replace drives / data_road that already exist.")
@click.option(
    "--rolling-shutter/--no-rolling-shutter",
    default=True,
    show_default=True,
    help="Cast each LiDAR column from the pose at its own instant, like the real scanner (off: every scan from "
    "its reference pose, an instantaneous scan; docs/alignment.md). The drive only, not --road.",
)
@click.option(
    "--cityscapes",
    is_flag=True,
    help="Instead of a drive, write DIR/cityscapes: a Cityscapes-format set (leftImg8bit, disparity, "
    "camera, gtFine; 2 cities per train/val/test split) for `adi-prep cityscapes`.",
)
@click.option(
    "--city-frames",
    default=3,
    show_default=True,
    type=click.IntRange(min=1),
    help="With --cityscapes: frames per city and split.",
)
@click.option(
    "--city-scale",
    default=0.125,
    show_default=True,
    type=click.FloatRange(0.0, 1.0, min_open=True),
    help="With --cityscapes: image size as a fraction of the real 1024x2048 (0.125: 128x256).",
)
@click.option(
    "--rig",
    "rig_dir",
    default=None,
    type=click.Path(file_okay=False, path_type=Path),
    help="Also write the drive as a rig folder here (docs/own_data_rig.md): the same scans, images and masks, "
    "rig.yaml with KITTI's rectification, the true poses, a 100 Hz IMU and 5 Hz GNSS fixes.",
)
@click.option(
    "--rig-scans",
    default="bin",
    show_default=True,
    type=click.Choice(["bin", "pcd", "ply"]),
    help="With --rig: the scans' file format (the same float32 numbers in each).",
)
@click.option(
    "--bags",
    default=None,
    metavar="KINDS",
    help="Also write the drive as ROS bags, comma-separated of ros1, sqlite3, mcap: DIR/bags/<drive>.bag, "
    "DIR/bags/<drive>_sqlite3/, DIR/bags/<drive>_mcap/ (100 Hz IMU, GNSS fixes, CameraInfo, /tf_static, the true "
    "poses as Odometry; `adi-prep bag`).",
)
def synth(
    out: Path,
    frames: int,
    seed: int,
    size: str,
    drive_number: int,
    road: bool,
    road_frames: int,
    road_test_frames: int | None,
    road_stride: int,
    calib_dir: Path | None,
    overwrite: bool,
    rolling_shutter: bool,
    cityscapes: bool,
    city_frames: int,
    city_scale: float,
    rig_dir: Path | None,
    rig_scans: str,
    bags: str | None,
) -> None:
    """Synthesise a KITTI-format drive with true poses, IMU biases and road masks; print its path last.

    The world: a road with curbs, lane markings, sidewalks, buildings, walls, poles, parked and moving vehicles,
    slopes, curves, sun shadows and dark stretches; an HDL-64E-like LiDAR and camera 2 through the real
    2011_09_26 calibration. An interrupted run leaves no half-written drive behind.
    """
    from adi_prep.readers.errors import KittiFormatError
    from adi_prep.synth.drive import DriveConfig, SynthError, drive_name, synth_drive
    from adi_prep.synth.motion_config import MotionError
    from adi_prep.synth.road_set import RoadSetConfig, synth_road_set

    if cityscapes:
        from adi_prep.synth.cityscapes import CitySynthConfig, synth_cityscapes, total_frames

        ccfg = CitySynthConfig(frames=city_frames, scale=city_scale, seed=seed, overwrite=overwrite)
        try:
            out.mkdir(parents=True, exist_ok=True)
            with click.progressbar(length=total_frames(ccfg), label="cityscapes frames", file=sys.stderr) as bar:
                city_root = synth_cityscapes(out, ccfg, progress=bar.update)
        except (SynthError, MotionError, OSError) as exc:
            raise click.ClickException(str(exc)) from exc
        click.echo(str(city_root))
        return
    bag_kinds = _bag_kinds(bags)
    cfg = DriveConfig(
        frames=frames,
        seed=seed,
        size=size,
        drive_number=drive_number,
        calib_dir=str(calib_dir) if calib_dir else None,
        overwrite=overwrite,
        rolling_shutter=rolling_shutter,
    )
    try:
        target = out / cfg.date / drive_name(cfg)
        if target.exists() and not overwrite:
            raise SynthError(f"{target}: already exists (use --overwrite to replace it)")
        out.mkdir(parents=True, exist_ok=True)
        if road:
            n_test = road_frames // 2 if road_test_frames is None else road_test_frames
            rcfg = RoadSetConfig(
                train_frames=road_frames,
                test_frames=n_test,
                stride=road_stride,
                seed=seed,
                size=size,
                overwrite=overwrite,
                calib_dir=str(calib_dir) if calib_dir else None,
            )
            n_scans = rcfg.first_index + (road_frames + n_test - 1) * road_stride + 1
            with click.progressbar(
                length=n_scans * len(rcfg.categories), label="road-set drives", file=sys.stderr
            ) as bar:
                road_root = synth_road_set(out, rcfg, progress=bar.update)
            click.echo(f"road set: {road_root} (mapping: {road_root / 'road_mapping.txt'})")
        with click.progressbar(length=frames, label=f"drive {drive_number:04d}", file=sys.stderr) as bar:
            drive = synth_drive(out, cfg, progress=bar.update)
        if rig_dir is not None:
            _write_rig(drive, rig_dir, cfg, rig_scans, overwrite)
        for bag in _write_bags(drive, out / "bags", bag_kinds):
            click.echo(f"bag: {bag}")
    except (SynthError, MotionError, KittiFormatError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(str(drive))


def _write_rig(drive: Path, rig_dir: Path, cfg, scans: str, overwrite: bool) -> None:
    """The drive just written as a rig folder (synth.rig_writer), its path echoed."""
    from adi_prep.synth.drive import SynthError, drive_motion
    from adi_prep.synth.rig_writer import RigWriteConfig, write_rig_folder

    if rig_dir.exists() and not overwrite:
        raise SynthError(f"{rig_dir}: already exists (use --overwrite to replace it)")
    write_rig_folder(drive, rig_dir, drive_motion(cfg), RigWriteConfig(scan_format=f".{scans}", seed=cfg.seed))
    click.echo(f"rig folder: {rig_dir}")


def _bag_kinds(kinds: str | None) -> list[str]:
    """The storage kinds of --bags (comma-separated; None: none)."""
    from adi_prep.synth.ros_bag import BAG_KINDS

    wanted = [k.strip() for k in kinds.split(",")] if kinds else []
    bad = [k for k in wanted if k not in BAG_KINDS]
    if bad:
        raise click.BadParameter(f"{', '.join(bad)}: not one of {', '.join(BAG_KINDS)}", param_hint="--bags")
    return wanted


def _write_bags(drive: Path, folder: Path, wanted: list[str]) -> list[Path]:
    """The drive as the bags of the kinds wanted, replacing those there."""
    import shutil

    from adi_prep.synth.drive_bag import write_drive_bag

    if not wanted:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for kind in wanted:
        path = folder / (f"{drive.name}.bag" if kind == "ros1" else f"{drive.name}_{kind}")
        if path.is_dir():
            shutil.rmtree(path)
        path.unlink(missing_ok=True) if path.is_file() else None
        out.append(write_drive_bag(drive, path, kind))
    return out
