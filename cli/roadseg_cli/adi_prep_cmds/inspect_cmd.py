"""`adi-prep inspect PATH`: summary of a raw drive, a date folder, a road-benchmark folder or an HDF5 cache."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click


def _is_hdf5(path: Path) -> bool:
    import h5py

    try:
        return bool(h5py.is_hdf5(str(path)))
    except OSError:
        return False


PROGRESS_MIN_FILES = 2000


def _count_files(folder: Path) -> int:
    try:
        with os.scandir(folder) as entries:
            return sum(1 for _ in entries)
    except OSError:
        return 0


def _preload_oxts(drive) -> None:
    """Read a drive's OXTS (and its extract's) behind a progress bar when there are many files; errors are left
    for the summary to report."""
    from adi_prep.readers.errors import KittiFormatError

    jobs = [("reading OXTS", drive.path / "oxts" / "data", drive.load_oxts)]
    if drive.extract_path is not None:
        jobs.append(("reading extract OXTS", drive.extract_path / "oxts" / "data", drive.extract_oxts))
    for label, folder, loader in jobs:
        n = _count_files(folder)
        if n < PROGRESS_MIN_FILES:
            continue
        with click.progressbar(length=n, label=label, file=sys.stderr) as bar:
            done = [0]

            def report(count: int, total: int, bar=bar, done=done) -> None:
                bar.update(count - done[0])
                done[0] = count

            try:
                loader(progress=report)
            except (KittiFormatError, FileNotFoundError):
                pass


def _describe_file(path: Path) -> str:
    """The summary of a cache file; other files are refused (click.ClickException)."""
    if path.suffix.lower() not in (".h5", ".hdf5") and not _is_hdf5(path):
        raise click.ClickException(f"{path}: not an HDF5 cache (and files of other kinds are not inspected)")
    if not _is_hdf5(path):
        raise click.ClickException(f"{path}: not a readable HDF5 file")
    from adi_prep.cache.inspect import describe_cache

    try:
        return describe_cache(path)
    except (OSError, KeyError, ValueError, RuntimeError) as exc:  # CacheError is a RuntimeError
        text = str(exc)
        raise click.ClickException(text if text.startswith(str(path)) else f"{path}: {text}") from None


def _registered_source(path: Path):
    """The source a registered kind opens ``path`` as (None when no kind accepts it)."""
    from adi_prep.readers.errors import InputFormatError
    from adi_prep.sources.registry import REGISTRY

    try:
        kind = REGISTRY.detect(path)
    except InputFormatError as exc:
        if "ambiguous" in exc.problem:
            raise
        return None
    return kind.open(path, {})


def describe_path(path: Path, camera: int = 2) -> tuple[str, int]:
    """(summary text, number of problems) for any supported path; unsupported paths raise click.ClickException."""
    from adi_prep.readers.errors import KittiFormatError
    from adi_prep.readers.raw import RawDrive, is_raw_drive
    from adi_prep.readers.rosbag import is_bag
    from adi_prep.readers.summary import (
        describe_date_folder,
        describe_raw_drive,
        describe_raw_root,
        describe_road_folder,
        is_date_folder,
        is_raw_root,
        is_road_folder,
    )
    from adi_prep.sources.bag import describe_bag_input

    if not path.exists():
        raise click.ClickException(f"{path}: no such file or folder")
    try:
        if is_bag(path):
            text, problems = describe_bag_input(path)
            return text, len(problems)
        if path.is_file():
            return _describe_file(path), 0
        if is_raw_drive(path):
            drive = RawDrive(path, camera=camera)
            _preload_oxts(drive)
            text, problems = describe_raw_drive(drive)
            return text, len(problems)
        if is_road_folder(path):
            text, problems = describe_road_folder(path)
            return text, len(problems)
        if is_date_folder(path):
            return describe_date_folder(path), 0
        if is_raw_root(path):
            return describe_raw_root(path), 0
        source = _registered_source(path)
        if source is not None:
            text, problems = source.describe()
            return text, len(problems)
    except KittiFormatError as exc:
        raise click.ClickException(str(exc)) from None
    raise click.ClickException(
        f"{path}: not a raw drive (oxts/, velodyne_points/ or image_0x/), a raw date folder, a road benchmark folder "
        "(training/ or testing/ with image_2/), a ROS bag (.bag, .mcap, a ROS 2 bag folder) or an HDF5 cache"
    )


@click.command("inspect")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--camera",
    type=click.IntRange(0, 3),
    default=2,
    show_default=True,
    help="Camera whose images and calibration a raw drive summary uses.",
)
@click.option("--strict", is_flag=True, help="Exit with status 1 when problems are found.")
@click.option(
    "--verify",
    is_flag=True,
    help="Caches: read every chunk (each frame's Fletcher-32 checksum) and list the damaged frames; "
    "exit 1 when any is damaged.",
)
def inspect(path: Path, camera: int, strict: bool, verify: bool) -> None:
    """Summarise PATH: a KITTI raw drive (frames per sensor, time span and rates, distance travelled from OXTS,
    calibration, extract drive, ground truth, problems), a raw date folder (its drives), a data_road folder or one
    of its splits (frames per split and category, ground truth / calib / velodyne found, problems), a ROS 1 / ROS 2
    / MCAP bag (topics, types, rates, time span, which topic each sensor would use) or an HDF5 cache."""
    text, n_problems = describe_path(path, camera=camera)
    click.echo(text)
    if verify:
        _verify(path)
    if strict and n_problems:
        raise SystemExit(1)


def _verify(path: Path) -> None:
    """Check every chunk of a cache; list the damaged frames and exit 1 if there are any."""
    import sys

    from adi_prep.cache.inspect import verify_cache
    from adi_prep.cache.reader import cache_length

    if not path.is_file():
        raise click.ClickException(f"{path}: --verify checks HDF5 caches only")
    with click.progressbar(length=cache_length(path), label="verifying", file=sys.stderr) as bar:
        n, bad = verify_cache(path, bar.update)
    if not bad:
        click.echo(f"verify: {n} frames, every chunk intact")
        return
    frames = sorted({i for _, i, _ in bad})
    click.echo(f"verify: {len(frames)} of {n} frames damaged: rows " + ", ".join(str(i) for i in frames[:30]))
    for name, i, err in bad[:50]:
        click.echo(f"  {name} frame row {i}: {err}")
    raise click.ClickException(
        f"{path}: {len(frames)} damaged frame(s); re-create the cache (adi-prep kitti/road "
        "--overwrite) or restore it from a copy"
    )
