"""`roadseg predict`: road probability PNGs (benchmark names), BEV, depth PNGs and overlays from a checkpoint.

Output layout under --out:

- ``<cat>_road_<%06d>.png``: uint8 road probability × 255 at the original image size (KITTI submission names;
  a frame id ``um_000012`` gives ``um_road_000012.png``); frames without a category (raw drives) are named
  ``road_<frame id>.png`` (e.g. ``road_0000000042.png``);
- ``bev/<same name>`` with --bev: the same in bird's-eye view (800×400, the benchmark's submission format);
- ``depth/<stem>.png``: uint16 depth × 256 (0 = none), KITTI's depth PNG convention (models with task D);
- ``overlay/<stem>.png``: the RGB image with the road probability tinted in green.

Each file is written to a temporary name and renamed, so an interrupted run leaves only complete files.
With --drive the preprocessing (pose estimation for the drive, then per frame: reading, projection, ADI, targets)
runs on the fly through adi_prep.cache.pipeline, and the time per frame is reported split into preprocessing
and model.
"""

from __future__ import annotations

import os
import re
import statistics
import sys
import time
from pathlib import Path

import click
import numpy as np

from roadseg_cli.options import check_output, run_lock


def output_name(frame_id: str, category: str) -> str:
    """Benchmark file name of a frame: ``um_000012`` -> ``um_road_000012.png``; no category -> ``road_<id>.png``."""
    m = re.fullmatch(r"([a-z]+)_(\d+)", frame_id)
    if category and m and m.group(1) == category:
        return f"{category}_road_{int(m.group(2)):06d}.png"
    if category:
        return f"{category}_road_{frame_id}.png"
    return f"road_{frame_id}.png"


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise click.ClickException(f"{path}: could not write the PNG")
    os.replace(tmp, path)


def overlay(rgb: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """RGB (H, W, 3) uint8 with the road probability tinted green (alpha 0.5 · p)."""
    a = (0.5 * prob.astype(np.float32))[..., None]
    green = np.array([0, 255, 0], np.float32)
    return np.clip(rgb.astype(np.float32) * (1 - a) + green * a, 0, 255).astype(np.uint8)


def depth_png(depth: np.ndarray) -> np.ndarray:
    """uint16 depth × 256 (KITTI convention), 0 where the depth is not positive."""
    return np.clip(np.round(np.where(depth > 0, depth, 0) * 256.0), 0, 65535).astype(np.uint16)


class _Writer:
    def __init__(self, out: Path, bev: bool) -> None:
        self.out, self.bev = out, bev
        out.mkdir(parents=True, exist_ok=True)
        for sub in ("overlay", "depth") + (("bev",) if bev else ()):
            (out / sub).mkdir(exist_ok=True)
        self.luts: dict = {}
        self.count = 0

    def write(self, name: str, pred: dict, rgb: np.ndarray | None, calib: dict | None) -> None:
        import cv2
        from roadseg_model.metrics.bev import bev_homography, bev_lookup

        stem = name[:-4]
        if "road" in pred:
            _write_png(self.out / name, pred["road"])
            if rgb is not None:
                _write_png(
                    self.out / "overlay" / name, cv2.cvtColor(overlay(rgb, pred["road_prob"]), cv2.COLOR_RGB2BGR)
                )
            if self.bev:
                hom = bev_homography(calib["P2"], calib["R0_rect"], calib["Tr_cam_to_road"])
                key = (hom.tobytes(), pred["road"].shape)
                if key not in self.luts:
                    self.luts[key] = bev_lookup(hom, pred["road"].shape)
                _write_png(self.out / "bev" / name, self.luts[key].apply(pred["road"], 0))
        if "depth" in pred:
            _write_png(self.out / "depth" / f"{stem}.png", depth_png(pred["depth"]))
        self.count += 1

    def write_panel(
        self, name: str, rgb: np.ndarray, adi: np.ndarray | None, adi_valid: np.ndarray | None, pred: dict
    ) -> None:
        """OUT/panels/<name>: image, the ADI channels and the prediction one above the other, each titled."""
        import cv2
        from adi_prep.cache.export import adi_channel_panels, legend_strip

        W = rgb.shape[1]
        rows = [legend_strip(W, ["camera image (image_02)"]), rgb]
        if adi is not None and adi_valid is not None:
            rows.append(adi_channel_panels(adi, adi_valid))
        if "road_prob" in pred:
            rows += [
                legend_strip(W, ["road probability: green tint, alpha = 0.5 x p"]),
                overlay(rgb, pred["road_prob"]),
            ]
        (self.out / "panels").mkdir(exist_ok=True)
        _write_png(self.out / "panels" / name, cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))


def _check_bev_calib(calib: dict, where: str) -> None:
    tr = calib.get("Tr_cam_to_road")
    if tr is None or not np.all(np.isfinite(tr)):
        raise click.ClickException(f"{where}: no calib/Tr_cam_to_road (raw drives have none): --bev needs it")


@click.command("predict")
@click.option("--ckpt", required=True, type=click.Path(dir_okay=False), help="Checkpoint (best.pt / last.pt).")
@click.option("--data", "caches", multiple=True, type=click.Path(dir_okay=False), help="Cache(s) to predict on.")
@click.option(
    "--drive",
    "drive",
    default=None,
    type=click.Path(file_okay=False),
    help="A raw KITTI drive (<date>_drive_<n>_sync): preprocessed on the fly.",
)
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output directory.")
@click.option("--bev", is_flag=True, help="Also write bird's-eye-view probability PNGs (needs Tr_cam_to_road).")
@click.option(
    "--batch-size", default=4, show_default=True, type=click.IntRange(1), help="Frames per forward pass (--data)."
)
@click.option(
    "--pose-source",
    default=None,
    type=click.Choice(["smoother", "filter", "oxts", "groundtruth"]),
    help="Poses for the temporal ADI of a raw drive (default: the training caches' pose source).",
)
@click.option(
    "--adi",
    "adi_mode",
    default=None,
    type=click.Choice(["temporal", "standard", "plard"]),
    help="ADI of a raw drive (default: the training caches' ADI mode and parameters).",
)
@click.option(
    "--prep-workers",
    type=click.IntRange(0),
    default=1,
    show_default=True,
    help="--drive: worker processes preprocessing frames ahead of the model (streamed); 0 = one after "
    "the other in this process.",
)
@click.option(
    "--allow-preprocessing-mismatch",
    is_flag=True,
    help="Use caches or options preprocessed differently from the model's training caches (the "
    "differing parameters are still printed).",
)
@click.option("--device", default=None, type=click.Choice(["cpu", "cuda"]), help="Default: CUDA when available.")
def predict(
    ckpt, caches, drive, out, bev, batch_size, pose_source, adi_mode, prep_workers, allow_preprocessing_mismatch, device
) -> None:
    """Write road probability PNGs named as the KITTI benchmark expects, depth PNGs and overlays.

    \b
    OUT/<cat>_road_<%06d>.png   uint8 probability x 255, original size (raw frames: road_<frame id>.png)
    OUT/bev/<same name>         the same in bird's-eye view, 800x400 (--bev; submission format)
    OUT/depth/<same name>       uint16 depth x 256, 0 = none (models with task D)
    OUT/overlay/<same name>     road tinted green on the RGB image
    OUT/panels/<same name>      raw drives: image, the three ADI channels (turbo) and the prediction, titled
    Prints the median time per frame, split into preprocessing (reading / ADI) and model.
    A raw drive is preprocessed with exactly the parameters of the model's training caches (ADI mode and
    parameters, pose source); caches or options that differ are refused unless --allow-preprocessing-mismatch.
    """
    import torch
    from roadseg_model.data.cache_dataset import DataError
    from roadseg_model.inference import load_model
    from roadseg_model.training.checkpoint import CheckpointError

    check_output(out, "dir")
    if bool(caches) == bool(drive):
        raise click.ClickException("give either --data CACHE (one or more) or --drive DIR")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        loaded = load_model(ckpt, device)
    except CheckpointError as exc:
        raise click.ClickException(str(exc)) from exc
    writer = _Writer(Path(out), bev)
    lock = run_lock(Path(out) / "predict")
    try:
        if caches:
            for p in caches:
                _check_contract(loaded, p, allow_preprocessing_mismatch)
            prep_s, model_s = _predict_caches(loaded, list(caches), writer, batch_size, bev)
            extra, what = "", "preprocessing (cache read + resize)"
        else:
            prep = drive_prep_config(loaded, pose_source, adi_mode, allow_preprocessing_mismatch)
            prep_s, model_s, pose_s = _predict_drive(loaded, Path(drive), writer, prep, bev, prep_workers=prep_workers)
            extra, what = f"; pose estimation for the drive {pose_s:.2f} s", "preprocessing (read, project, ADI)"
    except DataError as exc:
        raise click.ClickException(str(exc)) from exc
    finally:
        lock.release()
    click.echo(f"{writer.count} frames written to {out}")
    if prep_s:
        click.echo(
            f"time per frame (median): {what} {statistics.median(prep_s) * 1000:.1f} ms, "
            f"model {statistics.median(model_s) * 1000:.1f} ms on {device}{extra}"
        )


def _predict_caches(loaded, caches: list[str], writer: _Writer, batch_size: int, bev: bool):
    import torch
    from roadseg_model.inference import dataset_for, forward_batch, to_native
    from torch.utils.data import DataLoader

    for p in caches:
        if not Path(p).is_file():
            raise click.ClickException(f"{p}: cache file not found")
    ds = dataset_for(loaded, caches, targets=False)
    names = [output_name(f, c) for f, c in zip(ds.frame_ids, ds.categories, strict=True)]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise click.ClickException(f"frames with the same output name in {', '.join(caches)}: {', '.join(dup[:5])}")
    if bev:
        for i in range(len(ds)):
            _check_bev_calib(ds.calib(i), f"{ds.source(i)[0]} frame {ds.frame_ids[i]}")
    prep_s: list[float] = []
    model_s: list[float] = []
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)
    with click.progressbar(length=len(ds), label="predicting", file=sys.stderr) as bar:
        it = iter(loader)
        while True:
            t0 = time.perf_counter()
            batch = next(it, None)
            if batch is None:
                break
            t1 = time.perf_counter()
            final = forward_batch(loaded.model, loaded.cfg, batch, loaded.device)
            if loaded.device.startswith("cuda"):
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            n = len(batch["index"])
            prep_s += [(t1 - t0) / n] * n
            model_s += [(t2 - t1) / n] * n
            for i in range(n):
                idx = int(batch["index"][i])
                H, W = (int(x) for x in batch["orig_size"][i])
                pred = to_native(final, i, (H, W))
                orig = ds.original(idx)
                writer.write(names[idx], pred, orig.get("rgb"), ds.calib(idx) if bev else None)
            bar.update(n)
    return prep_s, model_s


def _check_contract(loaded, path: str, allow: bool) -> None:
    """Refuse (or, when allowed, warn about) a cache preprocessed differently from the training caches."""
    from roadseg_model.data.preprocessing import PreprocessingMismatch, check_cache, describe

    if loaded.preprocessing is None:
        click.echo("warning: the checkpoint predates the preprocessing record: caches are not checked", err=True)
        return
    if not Path(path).is_file():
        raise click.ClickException(f"{path}: cache file not found")
    try:
        diff = check_cache(loaded.preprocessing, path, allow)
    except PreprocessingMismatch as exc:
        raise click.ClickException(str(exc)) from None
    if diff:
        click.echo(f"warning: {path}: preprocessed differently from the training caches: {describe(diff)}", err=True)


def drive_prep_config(loaded, pose_source: str | None, adi_mode: str | None, allow: bool):
    """The PrepConfig of the model's training caches (their ADI mode and parameters and pose source).

    A --pose-source or --adi that differs from the training caches' is refused unless allowed. A checkpoint
    without a preprocessing record falls back to the model's ADI mode, default ADI parameters and OXTS poses.
    """
    from adi_prep.cache.pipeline import prep_config_from_params

    contract = loaded.preprocessing
    if contract is None:
        click.echo("warning: the checkpoint predates the preprocessing record: default ADI parameters used", err=True)
        contract = {"adi_mode": adi_mode or loaded.cfg.adi_mode, "pose_source": pose_source or "oxts"}
    wanted = dict(contract)
    for key, opt, value in (("pose_source", "--pose-source", pose_source), ("adi_mode", "--adi", adi_mode)):
        if value is None or value == contract.get(key):
            continue
        msg = f"{opt} {value} differs from the training caches' {key} {contract.get(key)!r}"
        if not allow:
            raise click.ClickException(msg + "; pass --allow-preprocessing-mismatch to use it anyway")
        click.echo(f"warning: {msg}", err=True)
        wanted[key] = value
    try:
        return prep_config_from_params(wanted)
    except ValueError as exc:
        raise click.ClickException(f"the checkpoint's preprocessing record cannot be used: {exc}") from None


def _compute(job, prep):
    """Worker side of the stream: one frame's preprocessing and the seconds it took."""
    from adi_prep.cache.pipeline import compute_frame

    t0 = time.perf_counter()
    rec = compute_frame(job, prep)
    return rec, time.perf_counter() - t0


def _prepared_frames(jobs: list, prep, workers: int):
    """(job, record, preprocessing seconds) in frame order: computed here (workers 0) or by a pool of worker
    processes that run ahead of the model through a bounded queue (2 x workers frames in flight)."""
    from adi_prep.readers import KittiFormatError

    if workers <= 0:
        for job in jobs:
            try:
                rec, t = _compute(job, prep)
            except (KittiFormatError, OSError) as exc:
                raise click.ClickException(str(exc)) from exc
            yield job, rec, t
        return
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    from adi_prep.cache.lock import die_with_parent

    pool = ProcessPoolExecutor(max_workers=workers, initializer=die_with_parent)
    try:
        pending: deque = deque()
        it = iter(jobs)
        for job in it:
            pending.append((job, pool.submit(_compute, job, prep)))
            if len(pending) >= 2 * workers:
                break
        while pending:
            job, fut = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(_compute, nxt, prep)))
            try:
                rec, t = fut.result()
            except (KittiFormatError, OSError) as exc:
                raise click.ClickException(str(exc)) from exc
            yield job, rec, t
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _predict_drive(
    loaded, drive_path: Path, writer: _Writer, prep, bev: bool, panels: bool = True, prep_workers: int = 1
):
    import torch
    from roadseg_model.data.cache_dataset import frame_inputs
    from roadseg_model.inference import to_native

    try:
        from adi_prep.cache.pipeline import drive_frame_jobs, drive_poses
        from adi_prep.readers import KittiFormatError, RawDrive
    except ImportError as exc:  # pragma: no cover - adi_prep is part of this repository
        raise click.ClickException(f"--drive needs adi_prep's per-frame pipeline ({exc})") from exc
    from adi_prep.cache.writer import CacheError

    cfg = loaded.cfg
    try:
        drive = RawDrive(drive_path)
        t0 = time.perf_counter()
        temporal = cfg.uses_lidar and prep.adi_mode == "temporal"
        # standard ADI / RGB-only models need no registration of earlier scans: identity poses, standard jobs
        poses = (
            drive_poses(drive, prep.pose_source, prep.timestamp_fallback)[0]
            if temporal
            else np.tile(np.eye(4), (len(drive), 1, 1))
        )
        pose_s = time.perf_counter() - t0
        jobs = drive_frame_jobs(drive, range(len(drive)), poses, prep, labels=False)
    except (KittiFormatError, CacheError, ValueError, FileNotFoundError) as exc:
        raise click.ClickException(f"{drive_path}: {exc}") from exc
    if bev:
        raise click.ClickException(f"{drive_path}: raw drives have no Tr_cam_to_road: --bev needs road frames")
    if not temporal:
        for j in jobs:
            j.standard = True
    prep_s: list[float] = []
    model_s: list[float] = []
    t_loop = time.perf_counter()
    label = f"preprocessing ({prep_workers} worker{'s' if prep_workers != 1 else ''}) + predicting"
    with click.progressbar(length=len(jobs), label=label, file=sys.stderr) as bar:
        for job, rec, t_prep in _prepared_frames(jobs, prep, prep_workers):
            t1 = time.perf_counter()
            inputs = frame_inputs(rec.rgb, rec.adi, rec.adi_valid, loaded.size, cfg.inputs, loaded.adi_norm)
            t2 = time.perf_counter()
            with torch.no_grad():
                final = loaded.model(
                    inputs["rgb"].to(loaded.device) if cfg.uses_rgb else None,
                    inputs["lidar"].to(loaded.device) if cfg.uses_lidar else None,
                )["final"]
            pred = to_native(final, 0, rec.rgb.shape[:2])
            if loaded.device.startswith("cuda"):
                torch.cuda.synchronize()
            t3 = time.perf_counter()
            prep_s.append(t_prep + (t2 - t1))
            model_s.append(t3 - t2)
            bar.update(1)
            writer.write(output_name(job.frame_id, ""), pred, rec.rgb, None)
            if panels:
                writer.write_panel(
                    output_name(job.frame_id, ""),
                    rec.rgb,
                    rec.adi.astype(np.float32) if cfg.uses_lidar else None,
                    rec.adi_valid if cfg.uses_lidar else None,
                    pred,
                )
    loop_s = time.perf_counter() - t_loop
    click.echo(
        f"streamed: {len(jobs) / loop_s:.2f} frames/s ({loop_s / max(1, len(jobs)) * 1000:.1f} ms per frame "
        f"with {prep_workers} preprocessing worker(s); preprocessing + model one after the other would be "
        f"{(sum(prep_s) + sum(model_s)) / max(1, len(jobs)) * 1000:.1f} ms)"
    )
    return prep_s, model_s, pose_s
