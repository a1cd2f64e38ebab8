"""`roadseg ablate`: the paper's Table 1 rows trained and evaluated on the synthetic world."""

from __future__ import annotations

from pathlib import Path

import click

from roadseg_cli.options import POSITIVE


@click.command("ablate")
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder for data, caches, runs and the table (rerun to resume).",
)
@click.option(
    "--frames-per-category",
    default=24,
    show_default=True,
    type=click.IntRange(4),
    help="Synthetic road frames per category (um, umm, uu), split 70/30.",
)
@click.option("--epochs", default=8, show_default=True, type=click.IntRange(1))
@click.option("--batch-size", default=4, show_default=True, type=click.IntRange(1))
@click.option("--lr", default=5e-4, show_default=True, type=POSITIVE)
@click.option("--height", default=96, show_default=True, type=int, help="Training height (multiple of 32).")
@click.option("--width", default=320, show_default=True, type=int, help="Training width (multiple of 32).")
@click.option("--backbone", default="hrnet_w18_small_v2", show_default=True)
@click.option("--seeds", default="0", show_default=True, help="Comma-separated training seeds (mean reported).")
@click.option(
    "--paper-rows-only",
    is_flag=True,
    help="Only the six rows of the paper's Table 1 (leave out rgb-only and lidar-only S+D, S+D+N).",
)
@click.option(
    "--size", default="small", show_default=True, type=click.Choice(["small", "kitti"]), help="Synthetic image size."
)
def ablate(
    out: Path,
    frames_per_category: int,
    epochs: int,
    batch_size: int,
    lr: float,
    height: int,
    width: int,
    backbone: str,
    seeds: str,
    paper_rows_only: bool,
    size: str,
) -> None:
    """Train the paper's Table 1 rows on one synthetic train/val split; write table.md, results.json, bars.png.

    Rows: rgb / lidar / rgb+lidar, each with S, S+D and S+D (aux S+D+N), and rgb+lidar with the standard
    single-scan ADI (the paper's Table 1 has six of these ten; --paper-rows-only keeps those). Every number
    is measured by this run; MaxF is also reported on the darkest and brightest halves of the validation frames.
    Rerunning with the same --out resumes: finished rows are read back.
    """
    from roadseg_cli.ablation import EXTRA_ROWS, PAPER_ROWS, AblationConfig, run_ablation

    try:
        seed_list = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        raise click.BadParameter(f"{seeds!r}: expected comma-separated integers", param_hint="--seeds") from None
    if height % 32 or width % 32:
        raise click.BadParameter("height and width must be multiples of 32")
    cfg = AblationConfig(
        frames_per_category=frames_per_category,
        size=size,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        height=height,
        width=width,
        backbone=backbone,
        seeds=seed_list or (0,),
        rows=PAPER_ROWS + (() if paper_rows_only else EXTRA_ROWS),
    )
    try:
        result = run_ablation(out, cfg, log=lambda m: click.echo(m, err=True))
    except (OSError, ValueError, RuntimeError) as exc:
        raise click.ClickException(str(exc)) from exc
    from roadseg_cli.ablation import markdown_table

    click.echo(markdown_table(result))
    click.echo(f"written: {out / 'table.md'}, {out / 'results.json'}, {out / 'bars.png'}", err=True)
