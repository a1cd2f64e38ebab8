"""`make demo`: the main job end to end on the built-in synthetic world.

Synthesise a drive and a road-benchmark set, inspect them, estimate poses with the INS/GNSS smoother (with a
report against ground truth), build train/val caches with 3-channel ADIs, train a small model, evaluate it with
the KITTI devkit metrics, predict, and print where everything is.  Each stage is one `adi-prep` / `roadseg`
command, run exactly as a user would type it, so the demo also documents the CLI.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from pathlib import Path

import click


def _run(title: str, args: list[str], log: Path) -> str:
    """Run one CLI stage, echoing its output live and keeping it in the log; stop the demo if it fails."""
    click.secho(f"\n== {title}", bold=True)
    click.echo("$ " + " ".join(shlex.quote(a) for a in args))
    t0 = time.perf_counter()
    lines: list[str] = []
    with subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            sys.stdout.write(line)
            lines.append(line)
        rc = proc.wait()
    with log.open("a") as fh:
        fh.write(f"$ {' '.join(args)}\n{''.join(lines)}\n")
    if rc != 0:
        raise click.ClickException(f"stage '{title}' failed (exit {rc}); see {log}")
    click.secho(f"   ({time.perf_counter() - t0:.1f} s)", dim=True)
    return "".join(lines)


def _tool(name: str) -> str:
    """Path of a console script installed beside this Python (the project's .venv)."""
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


@click.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("runs/demo"),
    show_default=True,
    help="Folder for everything the demo writes.",
)
@click.option("--frames", default=60, show_default=True, help="Scans in the synthetic raw drive.")
@click.option("--road-frames", default=24, show_default=True, help="Road-benchmark frames per category.")
@click.option("--epochs", default=6, show_default=True, help="Training epochs of the small model.")
@click.option("--seed", default=0, show_default=True)
def main(out: Path, frames: int, road_frames: int, epochs: int, seed: int) -> None:
    """Run the 3MT-RoadSeg pipeline end to end on a synthetic KITTI world (about 10 minutes on 2 cores)."""
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    log.write_text("")
    data = out / "data"
    adi, roadseg = _tool("adi-prep"), _tool("roadseg")
    t0 = time.perf_counter()

    printed = _run(
        "1. synthesise a KITTI-format drive and a road-benchmark set",
        [
            adi,
            "synth",
            "--out",
            str(data),
            "--frames",
            str(frames),
            "--seed",
            str(seed),
            "--size",
            "small",
            "--road",
            "--road-frames",
            str(road_frames),
        ],
        log,
    )
    drive = Path(printed.strip().splitlines()[-1].strip())
    road_root = data / "data_road"
    mapping = road_root / "road_mapping.txt"

    _run("2. inspect the drive and the road set", [adi, "inspect", str(drive)], log)
    _run("   ", [adi, "inspect", str(road_root)], log)

    poses = out / "poses_smoother.txt"
    report = out / "pose_report"
    _run(
        "3. INS/GNSS filter + RTS smoother poses, report against ground truth",
        [adi, "poses", "--drive", str(drive), "--out", str(poses), "--source", "smoother", "--report", str(report)],
        log,
    )

    caches = out / "caches"
    caches.mkdir(exist_ok=True)
    drive_cache = caches / "drive.h5"
    _run(
        "4. preprocess the raw drive (3-channel ADI, depth, normals)",
        [adi, "kitti", "--drive", str(drive), "--out", str(drive_cache), "--overwrite"],
        log,
    )
    split_caches = {}
    for split in ("train", "val"):
        split_caches[split] = caches / f"road_{split}.h5"
        _run(
            f"5. road benchmark {split} cache (3-channel ADIs through the road-to-raw mapping)",
            [
                adi,
                "road",
                "--road-root",
                str(road_root),
                "--out",
                str(split_caches[split]),
                "--split",
                split,
                "--raw-root",
                str(data),
                "--mapping",
                str(mapping),
                "--overwrite",
            ],
            log,
        )
    _run("   inspect a cache", [adi, "inspect", str(split_caches["train"])], log)

    run_dir = out / "run"
    _run(
        "6. train paper-fusion-sd-n (HRNet-W18-Small-v2, reduced size)",
        [
            roadseg,
            "train",
            "--train",
            str(split_caches["train"]),
            "--val",
            str(split_caches["val"]),
            "--config",
            "paper-fusion-sd-n",
            "--backbone",
            "hrnet_w18_small_v2",
            "--epochs",
            str(epochs),
            "--batch-size",
            "4",
            "--lr",
            "5e-4",
            "--height",
            "96",
            "--width",
            "320",
            "--seed",
            str(seed),
            "--out",
            str(run_dir),
        ],
        log,
    )
    ckpt = run_dir / "best.pt"
    metrics_json = out / "eval.json"
    _run(
        "7. evaluate with the KITTI devkit metrics (perspective and bird's-eye view)",
        [
            roadseg,
            "eval",
            "--ckpt",
            str(ckpt),
            "--data",
            str(split_caches["val"]),
            "--bev",
            "--json",
            str(metrics_json),
        ],
        log,
    )
    pred = out / "predictions"
    _run(
        "8. predict: road probabilities, BEV, depth and overlays",
        [roadseg, "predict", "--ckpt", str(ckpt), "--data", str(split_caches["val"]), "--out", str(pred)],
        log,
    )
    pngs = out / "cache_png"
    _run(
        "9. pictures of the cache (ADI, depth, normals)",
        [adi, "export-png", str(split_caches["val"]), "--out", str(pngs)],
        log,
    )

    click.secho(f"\nDemo finished in {time.perf_counter() - t0:.0f} s. Outputs:", bold=True)
    for label, path in [
        ("synthetic drive", drive),
        ("road set + mapping", road_root),
        ("poses", poses),
        ("pose report", report),
        ("caches", caches),
        ("checkpoint", ckpt),
        ("training curves", run_dir / "curves.png"),
        ("metrics (JSON)", metrics_json),
        ("predictions and overlays", pred),
        ("cache pictures", pngs),
        ("log", log),
    ]:
        click.echo(f"  {label:26s} {path}")


if __name__ == "__main__":
    main()
