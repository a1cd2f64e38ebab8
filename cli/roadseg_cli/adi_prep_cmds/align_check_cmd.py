"""`adi-prep align-check`: how well pose sources register a drive's real scans, without ground truth."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from roadseg_cli.options import check_output, drive_option, output_locks, without_option_hint


def _parse_poses(values: tuple[str, ...]) -> list[tuple[str, Path]]:
    """NAME=FILE or FILE (named by its stem) pairs, names unique."""
    out: list[tuple[str, Path]] = []
    for v in values:
        name, sep, path = v.partition("=")
        p = Path(path if sep else v)
        name = name if sep else p.stem
        if not p.is_file():
            raise click.BadParameter(f"{p}: no such file", param_hint="--poses")
        if name in [n for n, _ in out] or name in ("oxts", "filter", "smoother"):
            raise click.BadParameter(f"{name!r}: the name is taken (give NAME=FILE)", param_hint="--poses")
        out.append((name, p))
    return out


def _frames(spec: str | None, n: int) -> list[int]:
    """The positions of ``--frames A:B`` (kitti's slice semantics, cache.raw_drive.parse_frames), never empty."""
    from adi_prep.cache.source_run import parse_frames

    try:
        frames = list(parse_frames(spec, n))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--frames") from None
    if n and not frames:
        raise click.BadParameter(f"{spec!r} selects no frame of the {n}", param_hint="--frames")
    return frames


@click.command("align-check")
@drive_option("Raw drive folder with velodyne_points/ and oxts/ (the scans are the check).", required=False)
@click.option(
    "--input",
    "input_path",
    default=None,
    type=click.Path(exists=True, path_type=Path),
    help="Instead of --drive: any registered input (`adi-prep sources`): its scans and the pose sources it "
    "gives (--source, --reference).",
)
@click.option("--kind", default=None, help="--input: its source kind [default: detected from the path].")
@click.option(
    "--reference",
    default=None,
    help="--input: the pose source every other is compared with (ratio 1) [default: oxts with an INS solution, "
    "else the input's own poses, else smoother].",
)
@click.option(
    "--poses",
    "pose_files",
    multiple=True,
    help="NAME=FILE or FILE: a pose file (one line per scan, 12 numbers, T_world<-imu), e.g. from `adi-prep "
    "poses`. Repeatable.",
)
@click.option(
    "--source",
    "sources",
    multiple=True,
    type=click.Choice(["filter", "smoother", "oxts", "given", "groundtruth"]),
    help="Also estimate this source here (default options). Repeatable; with no --poses and no --source: smoother. "
    "--drive takes filter and smoother; --input any its navigation records give.",
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Report folder: alignment.md, alignment.json, alignment.png.",
)
@click.option("--frames", "frames_spec", default=None, help="Scans A:B only (B exclusive).")
@click.option(
    "--lags", default="1,2", show_default=True, help="Scan lags K: scan t-K is moved into scan t (comma-separated)."
)
@click.option(
    "--deskew/--no-deskew",
    default=False,
    show_default=True,
    help="Motion-compensate every scan with each source's own trajectory before the check (docs/alignment.md).",
)
@click.option(
    "--adi-frames",
    default="",
    help="Also draw the 3-channel ADI of these frames (comma-separated) once per pose source: adi_<frame>.png "
    "(pose errors show as colour fringes).",
)
def align_check(
    drive_dir: Path | None,
    input_path: Path | None,
    kind: str | None,
    reference: str | None,
    pose_files: tuple[str, ...],
    sources: tuple[str, ...],
    out_dir: Path,
    frames_spec: str | None,
    lags: str,
    deskew: bool,
    adi_frames: str,
) -> None:
    """Compare pose sources by how well they register the scans t-1, t-2 into scan t (no ground truth), on a
    raw drive or on any registered input.

    A drive's reference (ratio 1) is its raw OXTS solution; below 1 registers the scans better.
    """
    lag_list = _lags(lags)
    if (drive_dir is None) == (input_path is None):
        raise click.UsageError("give one of --drive and --input")
    if input_path is not None:
        if pose_files or adi_frames or deskew:
            raise click.UsageError("--poses, --adi-frames and --deskew go with --drive")
        _check_input(input_path, kind, sources or ("smoother",), reference, frames_spec, lag_list, out_dir)
        return
    assert drive_dir is not None
    if reference is not None:
        raise click.UsageError("--reference goes with --input (a drive's reference is its OXTS solution)")
    if any(s not in ("filter", "smoother") for s in sources):
        raise click.BadParameter("a drive estimates filter and smoother here", param_hint="--source")
    _check_drive(drive_dir, _parse_poses(pose_files), sources, out_dir, frames_spec, lag_list, deskew, adi_frames)


def _lags(lags: str) -> tuple[int, ...]:
    """``--lags 1,2`` -> (1, 2) (click errors for other text or a lag below 1)."""
    try:
        lag_list = tuple(sorted({int(x) for x in lags.split(",") if x.strip()}))
    except ValueError:
        raise click.BadParameter(f"{lags!r}: expected integers such as 1,2", param_hint="--lags") from None
    if not lag_list or min(lag_list) < 1:
        raise click.BadParameter(f"{lags!r}: lags must be >= 1", param_hint="--lags")
    return lag_list


def _check_drive(drive_dir: Path, files, sources, out_dir: Path, frames_spec, lag_list, deskew, adi_frames) -> None:
    """`align-check --drive`: every refusal before any output exists, then the check and its report."""
    from adi_prep.navigation.ins_gnss import NavigationError
    from adi_prep.readers.errors import KittiFormatError
    from adi_prep.readers.raw import RawDrive

    try:
        pictures = [int(x) for x in adi_frames.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(
            f"{adi_frames!r}: expected frame numbers such as 40,65", param_hint="--adi-frames"
        ) from None
    if not drive_dir.is_dir():
        raise click.ClickException(f"{drive_dir}: no such folder")
    try:
        n_frames = len(RawDrive(drive_dir).frame_ids)
    except (KittiFormatError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    _frames(frames_spec, n_frames)
    if any(not 0 <= f < n_frames for f in pictures):
        raise click.BadParameter(f"{adi_frames!r}: the drive has frames 0..{n_frames - 1}", param_hint="--adi-frames")
    check_output(out_dir, "dir", "--out")
    with output_locks(out_dir / "alignment"):
        try:
            rep, title, problems, check = _run(
                drive_dir, files, sources or (() if files else ("smoother",)), frames_spec, lag_list, deskew
            )
        except (KittiFormatError, NavigationError, FileNotFoundError) as exc:
            raise click.ClickException(without_option_hint(exc)) from None
        from adi_prep.geometry.alignment_report import markdown, write_report

        paths = write_report(rep, out_dir, title)
        paths.update(_pictures(drive_dir, check, pictures, out_dir))
    for p in problems + rep.problems:
        click.echo(f"warning: {p}", err=True)
    click.echo(markdown(rep, title))
    click.echo(f"report written to {paths['md']}")


def _run(drive_dir: Path, files, sources, frames_spec, lags, deskew):
    """Read the drive, the pose sources and the scans; the alignment report, its title and the problems."""
    from adi_prep.geometry.alignment import AlignmentConfig
    from adi_prep.geometry.drive_alignment import DriveCheck, check_drive, pairs_to_check
    from adi_prep.readers.poses import read_poses_txt
    from adi_prep.readers.raw import RawDrive

    drive = RawDrive(drive_dir)
    if not drive.has_data("velodyne"):
        raise click.ClickException(f"{drive_dir}: no velodyne_points/data: the check needs the scans")
    given = tuple((name, read_poses_txt(path)) for name, path in files)
    check = DriveCheck(
        sources=tuple((s, s, None) for s in sources),
        given=given,
        frames=_frames(frames_spec, len(drive.frame_ids)),
        deskew=deskew,
        config=AlignmentConfig(lags=lags),
    )
    with click.progressbar(length=pairs_to_check(drive, check), label="aligning scan pairs", file=sys.stderr) as bar:
        rep, problems = check_drive(drive, check, lambda: bar.update(1))
    return rep, f"{drive_dir.name}{' (deskewed)' if deskew else ''}", problems, check


def _pictures(drive_dir: Path, check, frames: list[int], out_dir: Path) -> dict[str, Path]:
    """adi_<frame>.png per frame: its 3-channel ADI with each pose source (cache.export.pose_comparison); the
    sources' poses are estimated once for all frames."""
    if not frames:
        return {}
    from adi_prep.base.png import write_png
    from adi_prep.cache.export import pose_comparison
    from adi_prep.geometry.drive_alignment import drive_poses
    from adi_prep.geometry.projection import velo_to_image_matrix
    from adi_prep.readers.raw import RawDrive

    drive = RawDrive(drive_dir)
    ids = drive.frame_ids
    poses, _, _, _ = drive_poses(drive, check)
    c = drive.calib
    P = velo_to_image_matrix(c.P_rect_20, c.R_rect_00, c.T_cam0_velo_unrect)
    out = {}
    for frame in frames:
        img = pose_comparison(lambda s: drive.velodyne(int(ids[s])), poses, frame, c.T_velo_imu, P, c.image_size(2))
        path = out_dir / f"adi_{frame}.png"
        write_png(path, img)
        out[f"adi_{frame}"] = path
    return out


def _check_input(path: Path, kind: str | None, sources, reference, frames_spec, lags, out_dir: Path) -> None:
    """`align-check --input`: the check over any registered input (sources.alignment.check_source)."""
    from adi_prep.geometry.alignment import AlignmentConfig
    from adi_prep.geometry.alignment_report import markdown, write_report
    from adi_prep.navigation.ins_gnss import NavigationError
    from adi_prep.readers.errors import InputFormatError
    from adi_prep.sources.alignment import check_source, default_reference
    from adi_prep.sources.registry import open_source

    try:
        src = open_source(path, kind)
        n = len(src.frames())
        ref = reference or default_reference(src)
    except (InputFormatError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    frames = _frames(frames_spec, n)
    names = [s for s in sources if s != ref]
    check_output(out_dir, "dir", "--out")
    cfg = AlignmentConfig(lags=lags)
    with output_locks(out_dir / "alignment"):
        total = len(frames) * len(lags)
        try:
            with click.progressbar(length=total, label="aligning scan pairs", file=sys.stderr) as bar:
                rep, problems = check_source(src, names, ref, frames, cfg, lambda: bar.update(1))
        except (InputFormatError, NavigationError, ValueError) as exc:
            raise click.ClickException(str(exc)) from None
        title = f"{path.name} ({src.kind})"
        paths = write_report(rep, out_dir, title)
    for p in problems + rep.problems:
        click.echo(f"warning: {p}", err=True)
    click.echo(markdown(rep, title))
    click.echo(f"report written to {paths['md']}")
