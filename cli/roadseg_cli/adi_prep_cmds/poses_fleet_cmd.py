"""`adi-prep poses-fleet`: the filter and smoother over every drive under a folder, as a table, summary and plot."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from roadseg_cli.options import check_output, choice_option, out_option, run_lock


@click.command("poses-fleet")
@click.argument("root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@out_option("Folder for fleet.md / fleet.json / fleet.png (and noise_fit.json with --fit).", folder=True)
@choice_option(
    "--filter-states",
    ["auto", "15", "both"],
    "both",
    "auto: 18/21 states (OXTS errors as Gauss-Markov states); 15: the paper's plain filter; both.",
)
@click.option(
    "--fit/--no-fit",
    default=False,
    show_default=True,
    help="Also recompute the noise model's fit from these drives (navigation.noise).",
)
@click.option(
    "--align/--no-align",
    default=True,
    show_default=True,
    help="On the drives that have scans (velodyne_points/data), also run the alignment check of the default "
    "smoother and filter against OXTS (alignment.md, and alignment/<drive>/ per drive; docs/alignment.md).",
)
def poses_fleet(root: Path, out: Path, filter_states: str, fit: bool, align: bool) -> None:
    """Run the INS/GNSS smoother over every KITTI drive (folders with oxts/) under ROOT and report consistency
    (and, on drives with scans, how well the poses register them)."""
    from adi_prep.navigation.fleet import find_drives

    check_output(out, "dir")
    drives = find_drives(root)
    if not drives:
        raise click.ClickException(f"{root}: no drive folders with oxts/data under it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise click.ClickException(f"{out}: cannot create the output folder ({exc.strerror})") from None
    lock = run_lock(out / "poses-fleet")
    try:
        _run_modes(root, out, drives, filter_states, fit)
        if align:
            _align_drives(root, out, drives)
    finally:
        lock.release()


def _run_modes(root: Path, out: Path, drives: list[Path], filter_states: str, fit: bool) -> None:
    """The fleet report for each filter mode (and the noise fit): the body of poses-fleet."""
    from adi_prep.navigation.fleet import run_fleet, write_fleet_report
    from adi_prep.navigation.ins_gnss import NavConfig

    modes = ["auto", "15"] if filter_states == "both" else [filter_states]
    for mode in modes:
        with click.progressbar(
            length=len(drives), label=f"{mode} states over {len(drives)} drives", file=sys.stderr
        ) as bar:
            rows = run_fleet(drives, NavConfig(filter_states=mode), progress=lambda _d: bar.update(1))
        sub = out / ("augmented" if mode == "auto" else "plain15")
        summary = write_fleet_report(sub, rows, f"INS/GNSS smoother, filter_states={mode}, {root}")
        click.echo(
            f"[{mode}] "
            + ", ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                for k, v in summary.items()
                if k not in ("failed", "failed_reasons")
            )
        )
        for r in rows:
            if r.error:
                click.echo(f"warning: [{mode}] {r.drive} failed (listed in the report): {r.error}", err=True)
    if fit:
        import numpy as np
        from adi_prep.navigation.noise import SamplingResiduals, fit_noise_model, sampling_residuals
        from adi_prep.readers.oxts import load_oxts

        parts = []
        for d in drives:
            try:
                s = load_oxts(d / "oxts")
                parts.append(sampling_residuals(s.t_seconds(), s.records))
            except Exception as exc:  # noqa: BLE001 - the fit goes on without the drive, as the report does
                click.echo(f"warning: {d.name} left out of the noise fit: {exc}", err=True)
        if not parts:
            raise click.ClickException(f"{root}: no drive could be read for the noise fit")
        pooled = SamplingResiduals(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in SamplingResiduals.__dataclass_fields__)
        )
        res = fit_noise_model(pooled)
        (out / "noise_fit.json").write_text(json.dumps(res, indent=1))
        click.echo(f"noise fit over {res['steps']} steps written to {out / 'noise_fit.json'}")
    click.echo(f"reports written under {out}")


def _align_drives(root: Path, out: Path, drives: list[Path]) -> None:
    """The alignment check on every drive with scans: alignment/<drive>/ and the fleet table alignment.md."""
    from adi_prep.geometry.alignment_report import fleet_markdown, write_report
    from adi_prep.geometry.drive_alignment import DriveCheck, check_drive, pairs_to_check
    from adi_prep.readers.errors import KittiFormatError
    from adi_prep.readers.raw import RawDrive

    with_scans = [d for d in drives if any((d / "velodyne_points" / "data").glob("*.bin"))]
    if not with_scans:
        return
    check = DriveCheck(sources=(("smoother", "smoother", None), ("filter", "filter", None)))
    reports: dict = {}
    for d in with_scans:
        try:
            drive = RawDrive(d)
            with click.progressbar(
                length=pairs_to_check(drive, check), label=f"aligning {d.name}", file=sys.stderr
            ) as bar:
                rep, _ = check_drive(drive, check, lambda: bar.update(1))
        except (KittiFormatError, OSError, ValueError) as exc:
            click.echo(f"warning: alignment check of {d.name} failed (listed in alignment.md): {exc}", err=True)
            reports[d.name] = str(exc).replace("|", "/")
            continue
        write_report(rep, out / "alignment" / d.name, d.name)
        reports[d.name] = rep
    from adi_prep.base.atomic import atomic_write

    with atomic_write(out / "alignment.md", "w") as fh:
        fh.write(fleet_markdown(reports, "smoother", str(root)))
    click.echo(f"alignment check of {len(with_scans)} drives with scans: {out / 'alignment.md'}")
