"""`adi-prep export-png`: ADI, depth and normal images of a cache, for a person to look at."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from roadseg_cli.options import POSITIVE, check_output, run_lock


@click.command("export-png")
@click.argument("cache", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--frames", default=None, metavar="A:B", help="Frame positions A..B-1 of the cache (default all).")
@click.option(
    "--max-depth", type=POSITIVE, default=80.0, show_default=True, help="Depth (m) at the end of the colormap."
)
def export_png(cache: Path, out: Path, frames: str | None, max_depth: float) -> None:
    """Write, for each frame: <frame>_adi.png (channels t, t-1, t-2 as R, G, B, points drawn 3x3, stretched so
    that the 99th percentile is white, with a legend), <frame>_adi_channels.png (each channel in the turbo
    colormap, with titles), <frame>_depth.png (turbo colormap, black = unknown), <frame>_normals.png
    ((n + 1) / 2 as RGB, black = invalid) and <frame>_rgb.png."""
    from adi_prep.cache.export import export_pngs
    from adi_prep.cache.reader import cache_length
    from adi_prep.cache.source_run import parse_frames
    from adi_prep.cache.writer import CacheError

    check_output(out, "dir")
    try:
        n = cache_length(cache)
        positions = list(parse_frames(frames, n))
    except (CacheError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    written = 0
    lock = run_lock(out / "export-png")
    try:
        with click.progressbar(positions, label="frames", file=sys.stderr) as bar:
            for i in bar:
                written += len(export_pngs(cache, i, out, max_depth=max_depth))
    except CacheError as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        lock.release()
    click.echo(f"{out}: {written} images from {len(positions)} frames of {cache}")
