"""`roadseg export`: ExportedProgram / TorchScript / ONNX export of a checkpoint, verified against the original."""

from __future__ import annotations

import click

from roadseg_cli.options import check_output


@click.command("export")
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint (best.pt / last.pt).")
@click.option(
    "--format",
    "fmt",
    default="exported",
    show_default=True,
    type=click.Choice(["exported", "torchscript", "onnx"]),
    help="exported: a torch.export ExportedProgram (.pt2), loaded by torch.export.load without this project; "
    "torchscript: deprecated by torch, kept for older runtimes; onnx needs the 'onnx' and 'onnxruntime' packages.",
)
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Output file (.pt2 / .pt / .onnx).")
@click.option("--height", default=None, type=click.IntRange(32), help="Input height (default: the training height).")
@click.option("--width", default=None, type=click.IntRange(32), help="Input width (default: the training width).")
def export(ckpt, fmt, out, height, width) -> None:
    """Export the model (final outputs as a tuple in task order), save it and check it on a sample.

    Inputs: the model's modalities in the order (rgb, lidar), (1, 3, H, W) normalised like the training data.
    Fails if the exported model's outputs differ from the original's by more than 1e-4.
    """
    check_output(out)
    from roadseg_model.export import ExportError, export_model
    from roadseg_model.inference import load_model
    from roadseg_model.training.checkpoint import CheckpointError

    try:
        if fmt == "onnx":
            from roadseg_model.export import require_onnx

            require_onnx()
        loaded = load_model(ckpt, "cpu")
        h = height or loaded.size[0]
        w = width or loaded.size[1]
        meta = {"adi_norm": loaded.adi_norm.to_dict() if loaded.adi_norm else None}
        rep = export_model(loaded.model, loaded.cfg, out, fmt=fmt, height=h, width=w, meta=meta)
    except (CheckpointError, ExportError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(
        f"{rep.format} model written to {rep.path}: inputs {', '.join(rep.input_names)} (1x3x{h}x{w}), "
        f"outputs {', '.join(rep.outputs)}; max abs diff vs the original {rep.max_abs_diff:.3g}"
    )
