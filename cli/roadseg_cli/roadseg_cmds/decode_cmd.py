"""`roadseg decode-cache`: the decoded training caches of adi-prep caches, ahead of `roadseg train --decoded`."""

from __future__ import annotations

from pathlib import Path

import click

from roadseg_cli.options import click_progress


@click.command("decode-cache")
@click.argument("caches", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Folder of the decoded caches: <cache name>.decoded/ per cache (what `roadseg train --decoded` reads).",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def decode_cache(caches, out_dir, quiet) -> None:
    """Decode the training arrays of each CACHE (HDF5) into an uncompressed, memory-mapped folder.

    The loader then copies items out of the page cache instead of decoding LZF chunks (about 10x less CPU per
    KITTI-size item, the same batches bit for bit). A decoded cache takes ~10 MB per 375x1242 frame (3 GB for
    KITTI's 289 road training frames): its size is printed, and checked against the free space, before writing.
    One that is up to date with its cache is kept, a stale one (its cache changed) rebuilt; the cache must stay
    where it is (frame ids and sizes are still read from it).
    """
    from roadseg_model.data.cache_dataset import DataError
    from roadseg_model.data.decoded import ensure_decoded

    for p in caches:
        if not Path(p).is_file():
            raise click.ClickException(f"{p}: cache file not found")
    try:
        folders = ensure_decoded(list(caches), out_dir, None if quiet else click_progress(), click.echo)
    except DataError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"done: {len(folders)} decoded cache(s) in {out_dir}")
