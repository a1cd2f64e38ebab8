"""`adi-prep cache`: any registered input source -> an HDF5 cache; `adi-prep sources`: the registered kinds."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import click

from roadseg_cli.adi_prep_cmds.kitti_cmd import adi_options, run_sequence_cache, sequence_cache_options


def load_plugins(modules: tuple[str, ...]) -> None:
    """Import each plugin module (it registers its source kinds with adi_prep.sources.registry.register_source)."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise click.ClickException(f"--plugin {name}: cannot import it ({exc})") from None


def parse_source_options(pairs: tuple[str, ...]) -> dict[str, str]:
    """``KEY=VALUE`` pairs -> a dict (click.BadParameter for a pair without '=')."""
    out = {}
    for p in pairs:
        key, sep, value = p.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"{p!r}: expected KEY=VALUE", param_hint="--option")
        out[key.strip()] = value
    return out


def _kind(path: Path, kind: str | None):
    """The source kind named, or the one the registry detects for ``path`` (click errors otherwise)."""
    from adi_prep.readers.errors import InputFormatError
    from adi_prep.sources.registry import REGISTRY

    try:
        return REGISTRY.get(kind) if kind is not None else REGISTRY.detect(path)
    except (InputFormatError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None


@click.command("cache")
@click.option(
    "--input",
    "input_path",
    type=click.Path(exists=True, path_type=Path),
    required=True,
    help="The input: a folder or file of any registered source kind (`adi-prep sources` lists them).",
)
@click.option("--kind", default=None, help="Its source kind (default: detected from the path).")
@sequence_cache_options("Motion-compensate every scan to its stamp with the input's poses.")
@click.option(
    "--option",
    "source_option",
    multiple=True,
    metavar="KEY=VALUE",
    help="An option of the source kind (repeatable; `adi-prep sources` lists each kind's options).",
)
@click.option(
    "--plugin",
    multiple=True,
    metavar="MODULE",
    help="Import MODULE first: a Python module that registers its own source kinds (repeatable). Installed "
    "packages can register theirs through the 'adi_prep.sources' entry-point group instead.",
)
@adi_options
def cache(
    input_path: Path,
    kind: str | None,
    out: Path,
    frames: str | None,
    source_option: tuple[str, ...],
    plugin: tuple[str, ...],
    deskew: bool,
    **cache_opts: Any,
) -> None:
    """Preprocess any registered input (a KITTI raw drive, a rig folder, a ROS bag, a plugin's kind) into an HDF5
    cache, like `adi-prep kitti`: RGB, 3-channel ADI, depth, normals, labels, poses; resumable (OUT.partial)."""
    load_plugins(plugin)
    k = _kind(input_path, kind)
    opts: dict[str, Any] = parse_source_options(source_option)
    if "timestamp_fallback" in k.options and "timestamp_fallback" not in opts:
        opts["timestamp_fallback"] = cache_opts["timestamp_fallback"]
    run_sequence_cache(input_path, k.name, out, frames, deskew, cache_opts, opts)


@click.command("sources")
@click.option("--plugin", multiple=True, metavar="MODULE", help="Import MODULE first (see `adi-prep cache`).")
def sources(plugin: tuple[str, ...]) -> None:
    """List the registered input source kinds, what each reads and the options each takes."""
    from adi_prep.sources.registry import REGISTRY

    load_plugins(plugin)
    for name, k in sorted(REGISTRY.kinds().items()):
        opts = ", ".join(k.options) if k.options else "none"
        click.echo(f"{name}: {k.summary}\n    options: {opts}")
