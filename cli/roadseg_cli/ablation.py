"""The paper's Table 1 ablation, measured on the synthetic world (`roadseg ablate`).

Glue between the two libraries (it synthesises data and builds caches with adi_prep, trains and evaluates with
roadseg_model), so it lives in the CLI layer.  Every figure in the table is measured by the run:

1. a synthetic road-benchmark set (um, umm, uu drives, road-to-raw mapping) at a reduced size;
2. train/val caches with 3-channel temporal ADIs (poses from the INS/GNSS smoother) and with standard ADIs;
3. each row of the table trained with the same short schedule and seeds, evaluated on the same validation frames
   with the devkit metrics, overall and on the darkest and brightest halves of the validation frames (mean
   luminance of the evaluated pixels), so the question "does LiDAR help where the image is dark?" has a number;
4. forward time per frame of each row at 384x1280, batch 1, on the machine that runs the ablation.

The run is resumable: finished rows are read back from their run directories, unfinished ones resume.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# (row label, configuration, ADI mode of its caches); the paper's Table 1 rows first.
PAPER_ROWS: tuple[tuple[str, str, str], ...] = (
    ("rgb / S / aux S", "paper-rgb-s", "temporal"),
    ("lidar / S / aux S", "paper-lidar-s", "temporal"),
    ("rgb+lidar / S / aux S", "paper-fusion-s", "temporal"),
    ("rgb+lidar / S+D / aux S+D", "paper-fusion-sd", "temporal"),
    ("rgb+lidar / S+D / aux S+D+N", "paper-fusion-sd-n", "temporal"),
    ("rgb+lidar (standard ADI) / S+D / aux S+D+N", "paper-fusion-sd-n-standard", "standard"),
)
EXTRA_ROWS: tuple[tuple[str, str, str], ...] = (
    ("rgb / S+D / aux S+D", "paper-rgb-sd", "temporal"),
    ("lidar / S+D / aux S+D", "paper-lidar-sd", "temporal"),
    ("rgb / S+D / aux S+D+N", "paper-rgb-sd-n", "temporal"),
    ("lidar / S+D / aux S+D+N", "paper-lidar-sd-n", "temporal"),
)
METRIC_KEYS = ("MaxF", "AP", "PRE", "REC", "FPR", "FNR")


@dataclass
class AblationConfig:
    """Data size, schedule and seeds shared by every row (defaults: about an hour on a 2-core CPU)."""

    frames_per_category: int = 24
    size: str = "small"
    epochs: int = 8
    batch_size: int = 4
    lr: float = 5e-4
    height: int = 96
    width: int = 320
    backbone: str = "hrnet_w18_small_v2"
    seeds: tuple[int, ...] = (0,)
    data_seed: int = 0
    rows: tuple[tuple[str, str, str], ...] = PAPER_ROWS
    pose_source: str = "smoother"
    runtime_size: tuple[int, int] = (384, 1280)
    workers: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def prepare_data(out: Path, cfg: AblationConfig, log: Callable[[str], None]) -> dict[str, dict[str, Path]]:
    """Synthesise the road set (once) and build train/val caches for every ADI mode the rows need."""
    from functools import partial

    from adi_prep.cache.frame_set import run_frame_set
    from adi_prep.cache.jobs import PrepConfig
    from adi_prep.sources.kitti_road import RoadInput, open_road_split
    from adi_prep.synth.road_set import RoadSetConfig, synth_road_set

    data = out / "data"
    road_root = data / "data_road"
    mapping = road_root / "road_mapping.txt"
    if not mapping.is_file():
        log(f"synthesising {cfg.frames_per_category} road frames per category under {data}")
        synth_road_set(
            data,
            RoadSetConfig(
                train_frames=cfg.frames_per_category, test_frames=0, size=cfg.size, seed=cfg.data_seed, overwrite=True
            ),
        )
    caches: dict[str, dict[str, Path]] = {}
    for mode in sorted({r[2] for r in cfg.rows}):
        caches[mode] = {}
        for split in ("train", "val"):
            path = out / "caches" / f"{mode}_{split}.h5"
            path.parent.mkdir(parents=True, exist_ok=True)
            if not path.is_file():
                log(f"building {path.name} ({mode} ADI, poses: {cfg.pose_source})")
                road = RoadInput(road_root, split, raw_root=data, mapping=mapping)
                run_frame_set(
                    partial(open_road_split, road), path, PrepConfig(adi_mode=mode, pose_source=cfg.pose_source)
                )
            caches[mode][split] = path
    return caches


def _luminance_split(val_path: Path) -> dict[str, str]:
    """Frame id -> 'dark' or 'bright': below or above the median mean luminance of the evaluated pixels."""
    import h5py
    from adi_prep import cache_format as fmt
    from adi_prep.base.hdf5 import as_str_list

    with h5py.File(val_path, "r") as f:
        ids = as_str_list(f[fmt.FRAME_IDS][()])
        lum = []
        for i in range(len(ids)):
            rgb = f[fmt.RGB][i].astype(np.float32)
            valid = f[fmt.LABEL][i] != 255
            y = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]  # ITU-R BT.601 luma
            lum.append(float(y[valid].mean()) if valid.any() else float(y.mean()))
    median = float(np.median(lum))
    return {fid: ("dark" if v <= median else "bright") for fid, v in zip(ids, lum, strict=True)}


def evaluate_row(ckpt: Path, val_path: Path, groups: dict[str, str]) -> dict[str, dict[str, float]]:
    """Devkit metrics of a checkpoint on the validation cache: overall, per category, dark and bright halves."""
    from adi_prep import cache_format as fmt
    from roadseg_model.inference import dataset_for, iterate_predictions, load_model
    from roadseg_model.metrics.road import RoadCounts, counts_from_label, road_scores

    loaded = load_model(ckpt, "cpu")
    ds = dataset_for(loaded, [val_path])
    pooled: dict[str, RoadCounts] = {}
    for idx, pred in iterate_predictions(loaded, ds, batch_size=4):
        label = ds.original(idx)[fmt.LABEL]
        c = counts_from_label(pred["road"], label)
        for key in ("overall", ds.categories[idx] or "all", groups.get(ds.frame_ids[idx], "bright")):
            pooled[key] = pooled[key] + c if key in pooled else c
    return {k: road_scores(v) for k, v in pooled.items() if v.pos > 0 and v.neg > 0}


def forward_seconds(config_names: Sequence[str], cfg: AblationConfig) -> dict[str, float]:
    """Median CPU forward time per frame at ``runtime_size``, batch 1 (roadseg_cli.benchmarks.models)."""
    from roadseg_cli.benchmarks.models import bench_models

    h, w = cfg.runtime_size
    res = bench_models(list(config_names), height=h, width=w, quick=True, device="cpu", backbone=cfg.backbone)
    return {k: float(v) for k, v in res["models"].items()}


def run_ablation(out: str | Path, cfg: AblationConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train and evaluate every row (resumable); write results.json, table.md and bars.png into ``out``."""
    from roadseg_model.model import get_config
    from roadseg_model.training.loop import TrainConfig, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    caches = prepare_data(out, cfg, log)
    groups = _luminance_split(caches["temporal"]["val"] if "temporal" in caches else next(iter(caches.values()))["val"])
    rows: list[dict[str, Any]] = []
    for label, name, mode in cfg.rows:
        per_seed = []
        for seed in cfg.seeds:
            run_dir = out / "runs" / f"{name}_seed{seed}"
            done = run_dir / "ablation_eval.json"
            if done.is_file():
                per_seed.append(json.loads(done.read_text()))
                continue
            resume = (run_dir / "last.pt").is_file()
            log(f"{'resuming' if resume else 'training'} {name} (seed {seed})")
            tcfg = TrainConfig(
                epochs=cfg.epochs,
                batch_size=cfg.batch_size,
                lr=cfg.lr,
                height=cfg.height,
                width=cfg.width,
                seed=seed,
                workers=cfg.workers,
            )
            train(
                get_config(name, backbone=cfg.backbone),
                tcfg,
                [caches[mode]["train"]],
                [caches[mode]["val"]],
                run_dir,
                resume=resume,
                progress=None,
                log=log,
                device="cpu",
            )
            ckpt = run_dir / "best.pt" if (run_dir / "best.pt").is_file() else run_dir / "last.pt"
            metrics = evaluate_row(ckpt, caches[mode]["val"], groups)
            done.write_text(json.dumps(metrics, indent=1))
            per_seed.append(metrics)
        rows.append(
            {"row": label, "config": name, "adi": mode, "seeds": list(cfg.seeds), "metrics": _mean_over_seeds(per_seed)}
        )
    runtimes = forward_seconds([r["config"] for r in rows], cfg)
    for r in rows:
        r["runtime_s"] = runtimes.get(r["config"])
    result = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "extra"},
        "rows": rows,
        "runtime_device": "cpu",
        "runtime_size": list(cfg.runtime_size),
    }
    (out / "results.json").write_text(json.dumps(result, indent=1))
    (out / "table.md").write_text(markdown_table(result))
    plot_bars(out / "bars.png", result)
    return result


def _mean_over_seeds(per_seed: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    keys = set.intersection(*(set(m) for m in per_seed)) if per_seed else set()
    out: dict[str, dict[str, float]] = {}
    for k in sorted(keys):
        out[k] = {m: float(np.mean([s[k][m] for s in per_seed])) for m in per_seed[0][k]}
        if len(per_seed) > 1:
            out[k]["MaxF_std"] = float(np.std([s[k]["MaxF"] for s in per_seed]))
    return out


def markdown_table(result: dict[str, Any]) -> str:
    """The Table 1 layout: overall metrics, MaxF on the dark and bright halves, forward time."""
    h, w = result["runtime_size"]
    head = "| input / tasks / aux | " + " | ".join(METRIC_KEYS) + " | MaxF dark | MaxF bright | runtime s |"
    lines = [head, "|" + "---|" * (len(METRIC_KEYS) + 4)]
    for r in result["rows"]:
        m = r["metrics"]
        o = m.get("overall", {})
        cells = [f"{o.get(k, float('nan')):.2f}" for k in METRIC_KEYS]
        dark = m.get("dark", {}).get("MaxF", float("nan"))
        bright = m.get("bright", {}).get("MaxF", float("nan"))
        rt = r.get("runtime_s")
        lines.append(
            f"| {r['row']} | "
            + " | ".join(cells)
            + f" | {dark:.2f} | {bright:.2f} | "
            + (f"{rt:.3f}" if rt is not None else "-")
            + " |"
        )
    c = result["config"]
    lines.append("")
    lines.append(
        f"Synthetic world, {c['frames_per_category']} frames per category (70/30 split), "
        f"{c['backbone']}, {c['epochs']} epochs at {c['height']}x{c['width']}, seeds {c['seeds']}; "
        f"runtime = CPU forward at {h}x{w}, batch 1."
    )
    return "\n".join(lines) + "\n"


def plot_bars(path: Path, result: dict[str, Any]) -> None:
    """Bar chart of MaxF per row: overall, dark half, bright half."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(rows)), 4.2))
    for j, (key, colour) in enumerate((("overall", "#444444"), ("dark", "#1f4e99"), ("bright", "#e0a020"))):
        vals = [r["metrics"].get(key, {}).get("MaxF", np.nan) for r in rows]
        ax.bar(x + (j - 1) * 0.27, vals, 0.27, label=key, color=colour)
    ax.set_xticks(x)
    ax.set_xticklabels([r["config"].replace("paper-", "") for r in rows], rotation=20, ha="right")
    ax.set_ylabel("MaxF (%)")
    finite = [r["metrics"].get(k, {}).get("MaxF") for r in rows for k in ("overall", "dark", "bright")]
    finite = [v for v in finite if v is not None and np.isfinite(v)]
    if finite:
        ax.set_ylim(max(0.0, min(finite) - 5.0), min(100.0, max(finite) + 2.0))
    ax.set_title("Synthetic-world ablation (validation MaxF)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
