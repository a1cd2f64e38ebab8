"""`adi-prep poses`: per-scan IMU poses of a raw drive from the OXTS solution, the INS/GNSS filter or the smoother."""

from __future__ import annotations

import sys
from pathlib import Path

import click
from adi_prep.base.atomic import atomic_path

from roadseg_cli.options import check_output, choice_option, drive_option, out_option, output_locks


def _selected(frames: str | None, n: int) -> list[int]:
    """The positions ``--frames A:B`` keeps of n poses (all for none; click errors for a bad or empty range)."""
    from adi_prep.cache.source_run import parse_frames

    try:
        keep = list(parse_frames(frames, n))
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--frames") from None
    if not keep:
        raise click.BadParameter(f"{frames!r} selects none of the {n} poses", param_hint="--frames")
    return keep


@click.command("poses")
@drive_option("Raw drive folder (<date>/<date>_drive_NNNN_sync); its _extract sibling is used when present.", False)
@click.option(
    "--bag",
    "bag_path",
    default=None,
    type=click.Path(exists=True, path_type=Path),
    help="Instead of --drive: a ROS 1 / ROS 2 / MCAP bag with an Imu and a NavSatFix topic (raw IMU + GNSS "
    "fixes: navigation.gnss_ins); poses every 1/--pose-rate s, their stamps in <out stem>_times.txt.",
)
@click.option(
    "--input",
    "input_path",
    default=None,
    type=click.Path(exists=True, path_type=Path),
    help="Instead of --drive / --bag: any registered input (`adi-prep sources`); poses at its frames' scan times "
    "from its navigation records, their stamps in <out stem>_times.txt.",
)
@click.option("--kind", default=None, help="--input: its source kind [default: detected from the path].")
@click.option("--imu-topic", default=None, help="Bag: the Imu topic [default: the only one].")
@click.option("--gnss-topic", default=None, help="Bag: the NavSatFix topic [default: the only one].")
@click.option(
    "--lever-arm",
    default="0,0,0",
    show_default=True,
    metavar="X,Y,Z",
    help="Bag: IMU -> GNSS antenna in the IMU's axes, forward, left, up (m).",
)
@click.option(
    "--pose-rate",
    type=click.FloatRange(min=0.1, max=1000),
    default=10.0,
    show_default=True,
    help="Bag: poses per second.",
)
@out_option("Poses text file: one line per scan, row-major 3x4 T_world<-imu, world = ENU at the first scan.")
@choice_option(
    "--source",
    ["oxts", "filter", "smoother"],
    "smoother",
    "oxts: the OXTS solution as recorded; filter: forward INS/GNSS Kalman filter; smoother: + RTS.",
)
@choice_option(
    "--loop",
    ["open", "closed"],
    "closed",
    "Closed loop feeds the estimated errors back into the INS; open loop (the 3MT paper) does not.",
)
@choice_option(
    "--rate",
    ["auto", "100", "10"],
    "auto",
    "OXTS input: auto = the 100 Hz extract when the drive has one, else the 10 Hz synced records.",
)
@click.option(
    "--filter-states",
    type=click.Choice(["auto", "15"]),
    default="auto",
    show_default=True,
    help="auto: OXTS errors as Gauss-Markov states (18 at 100 Hz, 21 at 10 Hz); 15: the paper's plain "
    "filter (OXTS errors white, in R).",
)
@click.option(
    "--timestamp-fallback",
    type=click.Choice(["none", "oxts"]),
    default="none",
    show_default=True,
    help="A bad velodyne_points/timestamps.txt (garbled, repeated, backwards, wrong count) stops the run; "
    "'oxts' takes the synced OXTS stamps instead (reported). A missing file always falls back.",
)
@click.option(
    "--velocity/--no-velocity", default=False, show_default=True, help="Also use the OXTS velocity as a measurement."
)
@click.option(
    "--cov",
    "cov_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the 6x6 pose covariances (36 numbers a line: E, N, U m then rotation rad).",
)
@click.option(
    "--report",
    "report_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Write report.md/.json and PNG plots comparing all three sources (vs ground truth if present).",
)
@click.option(
    "--frames",
    default=None,
    metavar="A:B",
    help="Write the poses of positions A..B-1 only (Python slice; the estimator still runs over the whole input).",
)
def poses(
    drive_dir: Path | None,
    bag_path: Path | None,
    input_path: Path | None,
    kind: str | None,
    imu_topic: str | None,
    gnss_topic: str | None,
    lever_arm: str,
    pose_rate: float,
    out: Path,
    source: str,
    loop: str,
    rate: str,
    filter_states: str,
    timestamp_fallback: str,
    velocity: bool,
    cov_path: Path | None,
    report_dir: Path | None,
    frames: str | None,
) -> None:
    """Estimate the IMU pose of every scan of a KITTI (or synthetic KITTI) raw drive, or poses at a fixed rate
    from a bag's raw IMU and GNSS fixes, and write them as text."""
    import numpy as np

    if sum(p is not None for p in (drive_dir, bag_path, input_path)) != 1:
        raise click.ClickException("give one of --drive, --bag and --input")
    if input_path is not None:
        _input_poses(input_path, kind, source, out, frames)
        return
    if bag_path is not None:
        if source == "oxts":
            raise click.ClickException("--source oxts needs a KITTI drive; a bag gives filter or smoother poses")
        _bag_poses(bag_path, imu_topic, gnss_topic, lever_arm, pose_rate, source, out, frames)
        return
    assert drive_dir is not None
    from adi_prep.navigation.ins_gnss import NavConfig, NavigationError
    from adi_prep.readers.errors import KittiFormatError
    from adi_prep.readers.poses import write_poses_txt

    _check_paths(drive_dir, out, cov_path, report_dir)
    cfg = NavConfig(loop=loop, use_velocity=velocity, filter_states=filter_states)
    locked = [out] + ([report_dir / "report"] if report_dir is not None else [])
    with output_locks(*locked):
        try:
            drive, inp, results = _estimate(drive_dir, rate, timestamp_fallback, cfg, source, report_dir is not None)
            res = results[source]
            with atomic_path(out) as tmp:
                keep = _selected(frames, len(res.T_world_imu))
                write_poses_txt(tmp, res.T_world_imu[keep])
            if cov_path is not None:
                with atomic_path(cov_path) as tmp:
                    np.savetxt(tmp, res.cov[keep].reshape(len(keep), 36), fmt="%.9g")
            if report_dir is not None:
                inputs = (
                    f"{inp.rate} OXTS from {inp.source_name}, {len(inp.t_scans)} scans, "
                    f"loop {loop}, velocity aiding {'on' if velocity else 'off'}"
                )
                _write_report(report_dir, drive, results, source, drive_dir.name, inputs)
        except (KittiFormatError, NavigationError, FileNotFoundError) as exc:
            raise click.ClickException(str(exc)) from None
    for p in inp.problems + res.problems:
        click.echo(f"warning: {p}", err=True)
    click.echo(f"{len(res.T_world_imu)} poses ({source}) written to {out}")
    if report_dir is not None:
        click.echo(f"report written to {report_dir / 'report.md'}")


def _check_paths(drive_dir: Path, out: Path, cov_path: Path | None, report_dir: Path | None) -> None:
    """Refuse a missing or non-drive input and unwritable outputs before any work."""
    from adi_prep.readers.raw import is_raw_drive

    if not drive_dir.is_dir():
        raise click.ClickException(f"{drive_dir}: no such folder")
    if not (drive_dir / "oxts").is_dir() and not is_raw_drive(drive_dir):
        raise click.ClickException(f"{drive_dir}: not a raw drive (no oxts/ folder)")
    if not out.parent.is_dir():
        raise click.ClickException(f"{out.parent}: output folder does not exist")
    check_output(out)
    if cov_path is not None:
        check_output(cov_path, option="--cov")
    if report_dir is not None:
        check_output(report_dir, "dir", "--report")


def _estimate(drive_dir: Path, rate: str, timestamp_fallback: str, cfg, source: str, all_sources: bool):
    """(drive, navigation inputs, {source: ScanPoses}) for ``source``, or for all three with a report."""
    import numpy as np
    from adi_prep.navigation.ins_gnss import run_filter
    from adi_prep.navigation.poses import drive_inputs, estimate_scan_poses, poses_from_run
    from adi_prep.readers.raw import RawDrive

    drive = RawDrive(drive_dir)
    inp = drive_inputs(drive, prefer_extract=rate != "10", timestamp_fallback=timestamp_fallback)
    if rate == "100" and inp.rate != "100 Hz extract":
        raise click.ClickException(f"{drive_dir}: --rate 100 asked but the drive has no _extract OXTS")
    wanted = ["oxts", "filter", "smoother"] if all_sources else [source]
    results = {}
    run = None
    label = f"poses from {inp.rate} OXTS ({len(inp.t_oxts)} records)"
    with click.progressbar(wanted, label=label, file=sys.stderr) as bar:
        for name in bar:
            if name == "oxts":
                results[name] = estimate_scan_poses(
                    inp.t_oxts, inp.records, inp.t_scans, name, cfg, scan_records=inp.scan_records, t0_ns=inp.t0_ns
                )
                continue
            if run is None:  # filter and smoother share one forward run
                run = run_filter(inp.t_oxts, inp.records, cfg, inp.source_name)
            results[name] = poses_from_run(run, inp.t_scans, name, t0_ns=inp.t0_ns)
    if not np.all(np.isfinite(results[source].T_world_imu)):
        raise click.ClickException(f"{drive_dir}: the {source} produced non-finite poses")
    return drive, inp, results


def _write_report(report_dir: Path, drive, results: dict, source: str, title: str, inputs: str) -> None:
    """report.md/.json and plots of every source, against the drive's ground truth when it has one."""
    from adi_prep.navigation.report import write_pose_report

    gt = drive.groundtruth
    n = len(results[source].T_world_imu)
    gt_poses = gt.poses_imu if gt is not None else None
    if gt_poses is not None and len(gt_poses) != n:
        click.echo(f"warning: {gt.root}: {len(gt_poses)} ground-truth poses for {n} scans: no comparison", err=True)
        gt_poses = None
    biases = (gt.accel_bias, gt.gyro_bias) if gt is not None and gt.accel_bias is not None else None
    write_pose_report(report_dir, results, gt_poses, biases, title=title, inputs=inputs)
    if drive.has_data("velodyne"):  # the label-free check of the same poses on the drive's own scans
        _alignment(report_dir, drive, results, title)


def _alignment(report_dir: Path, drive, results: dict, title: str) -> None:
    """alignment.md/.json/.png of the filter and smoother against OXTS in the report folder (docs/alignment.md)."""
    from adi_prep.geometry.alignment_report import write_report
    from adi_prep.geometry.drive_alignment import DriveCheck, check_drive

    given = tuple((n, r.T_world_imu) for n, r in results.items() if n != "oxts")
    check = DriveCheck(sources=(), given=given)
    with click.progressbar(length=2 * len(drive.frame_ids), label="aligning scan pairs", file=sys.stderr) as bar:
        rep, _ = check_drive(drive, check, lambda: bar.update(1))
    write_report(rep, report_dir, title)


def _bag_poses(
    bag: Path,
    imu_topic: str | None,
    gnss_topic: str | None,
    lever_arm: str,
    rate: float,
    source: str,
    out: Path,
    frames: str | None,
) -> None:
    """`poses --bag`: the raw IMU + GNSS filter or smoother over a bag, poses and their stamps written."""
    import numpy as np
    from adi_prep.navigation.gnss_ins import GnssInsConfig, poses_from_bag
    from adi_prep.navigation.ins_gnss import NavigationError
    from adi_prep.readers.errors import InputFormatError
    from adi_prep.readers.poses import write_poses_txt

    try:
        flu = np.array([float(v) for v in lever_arm.split(",")])
        if flu.shape != (3,) or not np.isfinite(flu).all():
            raise ValueError
    except ValueError:
        raise click.ClickException(f"--lever-arm {lever_arm!r}: three numbers x,y,z (m)") from None
    if not out.parent.is_dir():
        raise click.ClickException(f"{out.parent}: output folder does not exist")
    times_path = out.with_name(f"{out.stem}_times.txt")
    check_output(out)
    check_output(times_path)
    cfg = GnssInsConfig(lever_arm_b=(float(flu[0]), -float(flu[1]), -float(flu[2])))  # FLU -> FRD
    with output_locks(out, times_path):
        try:
            with click.progressbar(length=1, label="INS/GNSS over the bag", file=sys.stderr) as bar:
                res = poses_from_bag(str(bag), imu_topic, gnss_topic, cfg, rate, source)
                bar.update(1)
        except (InputFormatError, NavigationError) as exc:
            raise click.ClickException(str(exc)) from None
        p = res.poses
        with atomic_path(out) as tmp:
            keep = _selected(frames, len(p.T_world_imu))
            write_poses_txt(tmp, p.T_world_imu[keep])
        with atomic_path(times_path) as tmp:
            np.savetxt(tmp, p.scan_times_ns[keep], fmt="%d")
    for note in res.notes + res.run.problems:
        click.echo(f"note: {note}", err=True)
    n_fix = len(res.run.innovations)
    click.echo(
        f"{len(p.T_world_imu)} poses ({source}, {rate:g} Hz) from {res.topics[0]} and {res.topics[1]} written to "
        f"{out} (stamps: {times_path}); {n_fix} fixes, mean NIS per dimension {res.nis_per_dimension:.2f}"
    )


def _input_poses(path: Path, kind: str | None, source: str, out: Path, frames: str | None) -> None:
    """`poses --input`: a registered source's poses at its frames (sources.poses.scan_poses) and their stamps."""
    import numpy as np
    from adi_prep.navigation.ins_gnss import NavigationError
    from adi_prep.readers.errors import InputFormatError
    from adi_prep.readers.poses import write_poses_txt
    from adi_prep.sources.poses import frame_poses
    from adi_prep.sources.registry import open_source

    if not out.parent.is_dir():
        raise click.ClickException(f"{out.parent}: output folder does not exist")
    times_path = out.with_name(f"{out.stem}_times.txt")
    check_output(out)
    check_output(times_path)
    with output_locks(out, times_path):
        try:
            src = open_source(path, kind)
            refs = src.frames()
            t = np.array([f.t_ns for f in refs], dtype=np.int64)
            T, problems = frame_poses(src, refs, source)
        except (InputFormatError, NavigationError, ValueError) as exc:
            raise click.ClickException(str(exc)) from None
        keep = _selected(frames, len(T))
        T, t = T[keep], t[keep]
        with atomic_path(out) as tmp:
            write_poses_txt(tmp, T)
        with atomic_path(times_path) as tmp:
            np.savetxt(tmp, t, fmt="%d")
    for p in problems:
        click.echo(f"warning: {p}", err=True)
    click.echo(f"{len(T)} poses ({source}) of {src.kind} input {path} written to {out} (stamps: {times_path})")
