"""`adi-prep road`: one split of the KITTI road benchmark -> an HDF5 cache."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
from adi_prep.sources.kitti_road import ROAD_SPLITS

from roadseg_cli.adi_prep_cmds.kitti_cmd import adi_options, cache_job, run_and_report
from roadseg_cli.options import check_output


@click.command("road")
@click.option(
    "--road-root",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="The data_road folder (training/, testing/).",
)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="Cache file (.h5).")
@click.option(
    "--split",
    type=click.Choice(ROAD_SPLITS),
    required=True,
    help="train = indices 000000-000067 of each training category, val = the rest (the paper's 70/30 "
    "as in the public 3MT code; categories without indices above 67 split 70/30 by position), "
    "test = data_road/testing.",
)
@click.option(
    "--raw-root",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Root of the raw drives the mapping points into (3-channel ADIs for mapped frames).",
)
@click.option(
    "--mapping",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Road-to-raw mapping file ('<split> <frame> <drive rel. to raw root> <index>' lines).",
)
@click.option(
    "--allow-missing-scans",
    is_flag=True,
    help="Frames without a velodyne scan are written with empty LiDAR channels (image, label and "
    "calibration kept) instead of stopping the run.",
)
@adi_options
def road(
    road_root: Path,
    out: Path,
    split: str,
    raw_root: Path | None,
    mapping: Path | None,
    allow_missing_scans: bool,
    **cache_opts: Any,
) -> None:
    """Preprocess a road-benchmark split: RGB, ADI, depth, normals, devkit labels (1 road, 0 not, 255 ignored).

    Frames the mapping ties to a raw drive get 3-channel temporal ADIs (scans t-1, t-2 of that drive); the
    others get standard single-scan ADIs from data_road(_velodyne)/<split>/velodyne, as the paper did for the
    test set. A mapping that maps no frame of the split is reported; with an explicit --adi temporal it is an
    error for the train and val splits.  Images of different sizes are stored top-left in arrays of the largest
    size (image_size holds each frame's own).
    """
    from functools import partial

    from adi_prep.cache.frame_set import run_frame_set
    from adi_prep.sources.kitti_road import RoadInput, open_road_split

    if (raw_root is None) != (mapping is None):
        raise click.UsageError("--raw-root and --mapping go together")
    check_output(out)
    from click.core import ParameterSource

    asked = click.get_current_context().get_parameter_source("adi_mode") == ParameterSource.COMMANDLINE
    config, options = cache_job(cache_opts, f"{split} ")
    road = RoadInput(
        road_root,
        split,
        raw_root=raw_root,
        mapping=mapping,
        allow_missing_scans=allow_missing_scans,
        require_mapped=asked and config.adi_mode == "temporal" and mapping is not None,
    )
    run_and_report(run_frame_set, out, open_set=partial(open_road_split, road), config=config, options=options)
