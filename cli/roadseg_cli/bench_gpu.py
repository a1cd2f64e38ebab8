"""`make bench-gpu`: the GPU figures in one short script (no download), written to bench/results_gpu.json and
results_gpu.md.

For the paper's five configurations (HRNet-W32, 384x1280 by default): batch-1 latency of every inference engine
(fp32 eager, BN-folded, channels-last, bf16 autocast; torch.compile for the paper's best configuration), batch-8
throughput and peak memory, one AMP training step; then onnxruntime with the best provider installed (TensorRT, CUDA,
else the CPU), training steps with the input pipeline (raw items from 2 workers, prepared on the device, frames/s and
peak memory), the training-step memory table (CUDA peak, with and without --checkpoint-activations;
benchmarks/memory.py), one DDP step in a 1-process ``torchrun`` (NCCL on CUDA, gloo on CPU) and ``roadseg predict
--drive`` on a synthetic KITTI-size drive (time per frame, preprocessing + model). Every step is isolated: one that
fails is recorded with its error and the others still run; steps that would start after ``--budget-s`` are skipped (a
whole run stays within ~6 minutes on one GPU). On a CPU (``make bench-gpu DEVICE=cpu``, used by the tests with a tiny
size) the same code runs, so it works the first time a GPU is lent.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from roadseg_cli.benchmarks.timing import median_seconds

PAPER_CONFIGS = ("paper-rgb-s", "paper-lidar-s", "paper-fusion-s", "paper-fusion-sd", "paper-fusion-sd-n")


def model_figures(
    name: str, backbone: str, size: tuple[int, int], device: str, runs: int, batch: int, compile_it: bool
) -> dict[str, Any]:
    """Engines at batch 1, throughput and peak memory at ``batch``, one AMP training step."""
    import torch
    from roadseg_model.fast_inference import bf16_supported, compare_outputs, make_engine
    from roadseg_model.losses import compute_loss
    from roadseg_model.model import build_model, get_config

    cuda = device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    cfg = get_config(name, backbone=backbone)
    torch.manual_seed(0)
    model = build_model(cfg).to(device).eval()
    h, w = size
    x1 = torch.randn(1, 3, h, w, device=device)
    rgb1, lid1 = (x1 if cfg.uses_rgb else None), (x1 if cfg.uses_lidar else None)
    out: dict[str, Any] = {"engines": {}}
    ref = make_engine(model, "eager", device).run(rgb1, lid1)
    engines = ["eager", "folded", "channels_last"] + (["bf16"] if bf16_supported(device) else [])
    engines += ["compiled"] if compile_it else []
    for eng_name in engines:
        try:
            eng = make_engine(model, eng_name, device)
            t = median_seconds(lambda e=eng: e.run(rgb1, lid1), runs, warmup=1, sync=sync)
            entry = {"batch1_s": t, **compare_outputs(ref, eng.run(rgb1, lid1))}
        except (RuntimeError, ValueError) as exc:  # e.g. no compiler toolchain on this machine
            entry = {"skipped": str(exc).splitlines()[0][:200]}
        out["engines"][eng_name] = entry
    xb = torch.randn(batch, 3, h, w, device=device)
    rgbb, lidb = (xb if cfg.uses_rgb else None), (xb if cfg.uses_lidar else None)
    best = make_engine(model, "channels_last", device)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    tb = median_seconds(lambda: best.run(rgbb, lidb), runs, warmup=1, sync=sync)
    out[f"batch{batch}_frames_per_s"] = batch / tb
    if cuda:
        out["peak_memory_gb_inference"] = torch.cuda.max_memory_allocated() / 1e9
    # one AMP training step (bf16 autocast on CUDA; fp32 on CPU) at batch 2
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    xt = torch.randn(2, 3, h, w, device=device)
    targets = {
        "label": torch.randint(0, 2, (2, h, w), device=device),
        "depth": torch.rand(2, 1, h, w, device=device) * 50,
        "normals": torch.nn.functional.normalize(torch.randn(2, 3, h, w, device=device), dim=1),
        "normals_valid": torch.ones(2, 1, h, w, dtype=torch.bool, device=device),
    }

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        ctx = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)
        with ctx:
            res = model(xt if cfg.uses_rgb else None, xt if cfg.uses_lidar else None)
            loss, _ = compute_loss(res, targets, cfg)
        loss.backward()
        opt.step()

    if cuda:
        torch.cuda.reset_peak_memory_stats()
    out["train_step_s"] = median_seconds(step, max(1, runs // 2), warmup=1, sync=sync)
    if cuda:
        out["peak_memory_gb_train_batch2"] = torch.cuda.max_memory_allocated() / 1e9
    return out


def ddp_worker(backbone: str, size: tuple[int, int], device: str) -> dict[str, Any]:
    """One DistributedDataParallel training step in this (torchrun-started) process: NCCL on CUDA, gloo on CPU."""
    import torch
    import torch.distributed as dist
    from roadseg_model.model import build_model, get_config
    from torch.nn.parallel import DistributedDataParallel

    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend)
    try:
        rank = dist.get_rank()
        dev = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if backend == "nccl" else "cpu"
        model = build_model(get_config("paper-rgb-s", backbone=backbone)).to(dev)
        net = DistributedDataParallel(model, device_ids=[dev] if backend == "nccl" else None)
        x = torch.randn(2, 3, *size, device=dev)
        times = []
        for _ in range(2):  # the first one sets up the buckets
            t0 = time.perf_counter()
            # every output in the loss, as the training loss has them (the deep-supervision heads included): DDP
            # needs each parameter to receive a gradient
            _all_outputs_mean(net(x, None)).backward()
            if backend == "nccl":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        return {"backend": backend, "world_size": dist.get_world_size(), "rank": rank, "step_s": times[-1]}
    finally:
        dist.destroy_process_group()


def _all_outputs_mean(out: Any) -> Any:
    """The sum of the means of every tensor in a (nested) model output."""
    import torch

    if isinstance(out, torch.Tensor):
        return out.float().mean()
    items = out.values() if isinstance(out, dict) else out
    return sum(_all_outputs_mean(v) for v in items)


def ddp_step(backbone: str, size: tuple[int, int], device: str) -> dict[str, Any]:
    """`torchrun --nproc_per_node 1` of :func:`ddp_worker` (a real launcher, its rendezvous and environment)."""
    import subprocess

    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1"]
    cmd += ["-m", "roadseg_cli.bench_gpu", "--ddp-worker", "--device", device, "--backbone", backbone]
    cmd += ["--height", str(size[0]), "--width", str(size[1])]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if res.returncode != 0 or not lines:
        raise RuntimeError(f"torchrun exited {res.returncode}: {(res.stderr or res.stdout).strip()[-300:]}")
    return {"launcher": "torchrun --nproc_per_node 1", **json.loads(lines[-1])}


def predict_drive(tmp: Path, device: str, frames: int, size_kind: str, backbone: str, h: int, w: int) -> dict[str, Any]:
    """`roadseg predict --drive` on a synthetic drive with a freshly built checkpoint: seconds per frame."""
    import subprocess

    from roadseg_cli.benchmarks.streaming import untrained_checkpoint

    py = sys.executable
    synth = subprocess.run(
        [
            py,
            "-m",
            "roadseg_cli.adi_prep_main",
            "synth",
            "--out",
            str(tmp / "synth"),
            "--frames",
            str(frames),
            "--size",
            size_kind,
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    drive = synth.stdout.strip().splitlines()[-1]
    ck = untrained_checkpoint(tmp / "model.pt", backbone, h, w)
    t0 = time.perf_counter()
    res = subprocess.run(
        [
            py,
            "-m",
            "roadseg_cli.roadseg_main",
            "predict",
            "--ckpt",
            str(ck),
            "--drive",
            drive,
            "--out",
            str(tmp / "pred"),
            "--device",
            "cuda" if device.startswith("cuda") else "cpu",
        ],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        return {"error": (res.stdout + res.stderr)[-500:]}
    return {
        "frames": frames,
        "wall_s": wall,
        "s_per_frame_incl_start": wall / frames,
        "report": res.stdout.strip().splitlines()[-1],
    }


def onnxruntime_figures(backbone: str, size: tuple[int, int], device: str, runs: int) -> dict[str, Any]:
    """paper-fusion-sd-n through onnxruntime (the ONNX file of the torch.export path) with the best provider
    installed: batch-1 seconds and the road-probability difference from fp32 eager on the CPU."""
    import tempfile

    import onnxruntime as ort
    import torch
    from roadseg_model.model import build_model, get_config
    from roadseg_model.onnx_engine import export_onnx

    cfg = get_config("paper-fusion-sd-n", backbone=backbone)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    wanted = ["TensorrtExecutionProvider", "CUDAExecutionProvider"] if device.startswith("cuda") else []
    providers = [p for p in wanted if p in ort.get_available_providers()] + ["CPUExecutionProvider"]
    x = torch.randn(1, 3, *size, generator=torch.Generator().manual_seed(3))
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, cfg, size, Path(tmp) / "m.onnx")
        sess = ort.InferenceSession(str(path), providers=providers)
        feed = {"rgb": x.numpy(), "lidar": x.numpy()}
        t = median_seconds(lambda: sess.run(["S"], feed), runs, warmup=1)
        s_onnx = torch.from_numpy(sess.run(["S"], feed)[0])
    with torch.no_grad():
        s_ref = model(x, x)["final"]["S"]
    diff = (torch.softmax(s_onnx.double(), 1)[:, 1] - torch.softmax(s_ref.double(), 1)[:, 1]).abs().max()
    return {"provider": sess.get_providers()[0], "batch1_s": t, "max_abs_prob_diff": float(diff)}


def loader_training(size: tuple[int, int], device: str, frames: int, batch: int, steps: int) -> dict[str, Any]:
    """Training steps fed by the input pipeline (benchmarks.loader.loader_step: 2 workers, raw items prepared on
    ``device``) on KITTI-size toy frames, read from the decoded cache (roadseg_model.data.decoded; ``lzf``: the
    same from the LZF chunks): frames/s and the peak memory."""
    import tempfile

    import torch
    from roadseg_model.data.decoded import ensure_decoded

    from roadseg_cli.benchmarks.loader import loader_step, toy_kitti_cache

    cuda = device.startswith("cuda")
    with tempfile.TemporaryDirectory() as tmp:
        cache = toy_kitti_cache(Path(tmp) / "toy.h5", frames)
        (folder,) = ensure_decoded([cache], Path(tmp) / "decoded", say=lambda _m: None)
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        out = loader_step(str(cache), size, device, batch, steps, workers=2, decoded=str(folder))
        if cuda:
            out["peak_memory_gb"] = torch.cuda.max_memory_allocated() / 1e9
        out["lzf"] = loader_step(str(cache), size, device, batch, steps, workers=2)
    out.update({"batch": batch, "config": "paper-fusion-sd-n", "backbone": "hrnet_w18_small_v2", "reader": "decoded"})
    return out


#: the memory table's CUDA column: (module, function(device=..., backbone=..., size=...) -> dict), measured by the
#: memory benchmark where this revision has it
def memory_step(args: argparse.Namespace, size: tuple[int, int], device: str) -> dict[str, Any]:
    """The memory table (benchmarks.memory.memory_section) for the backbones and batch sizes asked for."""
    from roadseg_cli.benchmarks.memory import PAPER_BACKBONES, memory_section

    backbones = [b for b in args.memory_backbones.split(",") if b] or list(PAPER_BACKBONES)
    return memory_section(device, size, backbones, [int(b) for b in args.memory_batches.split(",") if b])


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The benchmark's command line (defaults: the paper's configurations at 384x1280 on HRNet-W32)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="cuda (default when available) or cpu")
    ap.add_argument("--backbone", default="hrnet_w32")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--configs", default=",".join(PAPER_CONFIGS))
    ap.add_argument("--drive-frames", type=int, default=20)
    ap.add_argument("--drive-size", default="kitti", choices=["kitti", "small"])
    ap.add_argument("--loader-frames", type=int, default=16, help="KITTI-size toy frames of the loader's steps")
    ap.add_argument("--loader-steps", type=int, default=6)
    ap.add_argument("--budget-s", type=float, default=330.0, help="no step starts after this many seconds")
    ap.add_argument("--out", default="bench")
    ap.add_argument("--ddp-worker", action="store_true", help=argparse.SUPPRESS)  # what ddp_step's torchrun runs
    ap.add_argument(
        "--memory-backbones", default="", help="memory table backbones (default: W18-Small-v2, W32, W48 on CUDA)"
    )
    ap.add_argument("--memory-batches", default="1,2,4")
    return ap.parse_args(argv)


def _isolated(res: dict[str, Any], key: str, fn: Any, t_start: float, budget_s: float) -> None:
    """res[key] = fn(), or {'error': ...} when it fails, or {'skipped': ...} past the time budget; printed."""
    t0 = time.perf_counter()
    if t0 - t_start > budget_s:
        res[key] = {"skipped": f"time budget of {budget_s:.0f} s spent"}
    else:
        try:
            res[key] = fn()
        except Exception as exc:  # noqa: BLE001 (one failing step is reported, the others still run)
            res[key] = {"error": f"{type(exc).__name__}: {str(exc).strip().splitlines()[:1]}"[:400]}
    print(f"{key}: {json.dumps(res[key], default=str)[:300]} ({time.perf_counter() - t0:.0f} s)", flush=True)


def _measure(args: argparse.Namespace, device: str, size: tuple[int, int], res: dict[str, Any]) -> None:
    """Fill ``res`` step by step (each isolated: ``_isolated``)."""
    import tempfile

    t_start = time.perf_counter()
    configs = [c for c in args.configs.split(",") if c]
    for name in configs:
        compile_it = device.startswith("cuda") and name == configs[-1]
        _isolated(
            res["models"],
            name,
            lambda n=name, c=compile_it: model_figures(n, args.backbone, size, device, args.runs, args.batch, c),
            t_start,
            args.budget_s,
        )
    steps = {
        "onnxruntime": lambda: onnxruntime_figures(args.backbone, size, device, args.runs),
        "loader_training": lambda: loader_training(
            size, device, args.loader_frames, max(2, args.batch // 2), args.loader_steps
        ),
        "memory": lambda: memory_step(args, size, device),
        "ddp": lambda: ddp_step(args.backbone, size, device),
    }
    for key, fn in steps.items():
        _isolated(res, key, fn, t_start, args.budget_s)
    with tempfile.TemporaryDirectory() as tmp:
        _isolated(
            res,
            "predict_drive",
            lambda: predict_drive(Path(tmp), device, args.drive_frames, args.drive_size, args.backbone, *size),
            t_start,
            args.budget_s,
        )


def _fmt(entry: dict[str, Any], key: str, scale: float = 1.0, spec: str = ".3f") -> str:
    """entry[key] formatted, or why it is missing (error / skipped)."""
    if key in entry:
        return format(entry[key] * scale, spec)
    return str(entry.get("error") or entry.get("skipped") or "-")[:70]


def _engine_lines(res: dict[str, Any]) -> list[str]:
    """Engine latencies and agreement per configuration."""
    lines = ["| configuration | engine | batch-1 ms | max prob diff | agreement |", "|---|---|---|---|---|"]
    for name, m in res["models"].items():
        if "engines" not in m:
            lines.append(f"| {name} | failed: {_fmt(m, 'engines')} | | | |")
            continue
        for eng, e in m["engines"].items():
            if "batch1_s" in e:
                lines.append(
                    f"| {name} | {eng} | {e['batch1_s'] * 1e3:.1f} | {e['max_abs_prob_diff']:.2e} | "
                    f"{e['threshold_agreement']:.4f} |"
                )
            else:
                lines.append(f"| {name} | {eng} | skipped: {e.get('skipped', '')[:60]} | | |")
    ort_ = res.get("onnxruntime", {})
    if "batch1_s" in ort_:
        lines.append(
            f"| paper-fusion-sd-n | onnxruntime ({ort_['provider']}) | {ort_['batch1_s'] * 1e3:.1f} | "
            f"{ort_['max_abs_prob_diff']:.2e} | |"
        )
    else:
        lines.append(f"| paper-fusion-sd-n | onnxruntime | {_fmt(ort_, 'batch1_s')} | | |")
    return lines


def _markdown_report(res: dict[str, Any], backbone: str, batch: int) -> list[str]:
    """The lines of results_gpu.md: engines, batch throughput and training step, the loader's training steps,
    memory, DDP, predict --drive."""
    size = res["size"]
    lines = [f"# GPU benchmark: {res.get('gpu', res['device'])}, torch {res['torch']}, {backbone} {size[0]}x{size[1]}"]
    lines += ["", *_engine_lines(res), ""]
    lines += [
        "| configuration | batch throughput (frames/s) | train step (s) | peak GB (inference) |",
        "|---|---|---|---|",
    ]
    for name, m in res["models"].items():
        lines.append(
            f"| {name} | {_fmt(m, f'batch{batch}_frames_per_s', spec='.2f')} | {_fmt(m, 'train_step_s')} | "
            f"{_fmt(m, 'peak_memory_gb_inference', spec='.2f')} |"
        )
    lt, ddp = res.get("loader_training", {}), res.get("ddp", {})
    lines += [
        "",
        f"training with the input pipeline (raw items from the decoded cache, 2 workers, prepared on "
        f"{res['device']}): {_fmt(lt, 'frames_per_s', spec='.2f')} frames/s, {_fmt(lt, 'step_s')} s per step, peak "
        f"{_fmt(lt, 'peak_memory_gb', spec='.2f')} GB; from the LZF chunks "
        f"{_fmt(lt.get('lzf', {}), 'frames_per_s', spec='.2f')} frames/s",
        f"memory table: {json.dumps(res.get('memory', {}))[:300]}",
        f"DDP ({ddp.get('launcher', 'torchrun')}, {ddp.get('backend', '?')}): {_fmt(ddp, 'step_s')} s per step",
        f"predict --drive: {json.dumps(res.get('predict_drive', {}))[:300]}",
        f"total {res['total_s']:.0f} s",
    ]
    from roadseg_cli.benchmarks.memory import markdown_lines

    return lines + markdown_lines(res.get("memory"))


def main(argv: list[str] | None = None) -> int:
    """Run the GPU benchmark (or its CPU proof) and write <out>/results_gpu.json and results_gpu.md."""
    args = _parse_args(argv)
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    size = (args.height, args.width)
    if args.ddp_worker:
        print(json.dumps(ddp_worker(args.backbone, size, device)), flush=True)
        return 0
    res: dict[str, Any] = {
        "device": device,
        "torch": torch.__version__,
        "size": list(size),
        "backbone": args.backbone,
        "models": {},
    }
    if device.startswith("cuda"):
        res["gpu"] = torch.cuda.get_device_name(0)
    t_all = time.perf_counter()
    _measure(args, device, size, res)
    res["total_s"] = time.perf_counter() - t_all
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results_gpu.json").write_text(json.dumps(res, indent=1, default=str))
    lines = _markdown_report(res, args.backbone, args.batch)
    (out / "results_gpu.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
