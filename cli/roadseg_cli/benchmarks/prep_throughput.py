"""`make bench`: `adi-prep kitti` frames per second on one core, this code beside a baseline revision, one run.

Each revision runs the kitti command's library call (``run_input``; ``run_kitti`` before the source layer) in its
own process, pinned to one core, on the same KITTI-size synthetic drive, alternating revisions for ``repeats``
rounds (best of them: the least disturbed by the rest of a shared machine). Reported per revision: the frame loop's
throughput (what the command's own summary prints: frames / seconds of reading-to-HDF5, after the poses), the whole
process (interpreter start, imports, poses, the loop) and whether the caches decode to byte-identical datasets. The
baseline is checked out with ``git worktree`` into a temporary folder (skipped, with the reason, without git or the
revision).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import click
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[3]
#: the baseline revision of make bench-prep: the preprocessing without numba kernels (h5py's LZF, numpy ADI, normals)
DEFAULT_BASELINE = "f563cda"
_DRIVER = """
import json, sys, time
from adi_prep.cache.jobs import PrepConfig, RunOptions
try:  # this revision: a source through the registry; revisions before the source layer: run_kitti
    from adi_prep.cache.source_run import run_input
except ImportError:
    from adi_prep.cache.raw_drive import run_kitti as run_input
s = run_input(sys.argv[1], sys.argv[2], PrepConfig(), options=RunOptions(overwrite=True))
print(json.dumps({"written": s.written, "loop_s": s.seconds}))
"""


def _pythonpath(root: Path) -> str:
    """The PYTHONPATH that imports a checkout's packages (not the installed ones)."""
    return os.pathsep.join(str(root / p) for p in ("packages/adi_prep", "packages/roadseg_model", "cli"))


def _run_once(root: Path, drive: Path, out: Path, core: int | None) -> dict:
    """One pinned process of the kitti library call: its loop figures and the whole process's wall seconds."""
    env = dict(os.environ, PYTHONPATH=_pythonpath(root))

    def pin() -> None:  # in the child, before exec: one core
        if core is not None:
            os.sched_setaffinity(0, {core})

    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(drive), str(out)],
        env=env,
        capture_output=True,
        text=True,
        preexec_fn=pin if hasattr(os, "sched_setaffinity") else None,
        check=False,
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"the kitti run at {root} failed: {res.stderr.strip().splitlines()[-1:]}")
    got = json.loads(res.stdout.strip().splitlines()[-1])
    return {"loop_s": got["loop_s"], "process_s": wall, "written": got["written"]}


def _checkout(rev: str, where: Path) -> tuple[Path | None, str]:
    """A detached worktree of ``rev`` at ``where`` (None and the reason when git or the revision is missing)."""
    try:
        subprocess.run(
            ["git", "-C", str(REPO_ROOT), "worktree", "add", "--detach", str(where), rev],
            check=True,
            capture_output=True,
            text=True,
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        why = getattr(exc, "stderr", "") or str(exc)
        return None, f"no checkout of {rev}: {why.strip()[:200]}"
    return where, ""


def _remove_checkout(where: Path) -> None:
    """Remove the temporary worktree (and git's record of it)."""
    subprocess.run(
        ["git", "-C", str(REPO_ROOT), "worktree", "remove", "--force", str(where)], capture_output=True, check=False
    )


def _identical(a: Path, b: Path) -> bool:
    """Whether two caches hold the same datasets: names, dtypes, shapes, chunks, filters and decoded bytes."""
    import h5py

    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names: list[str] = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        other: list[str] = []
        fb.visititems(lambda n, o: other.append(n) if isinstance(o, h5py.Dataset) else None)
        if sorted(names) != sorted(other):
            return False
        for n in names:
            x, y = fa[n], fb[n]
            if (x.dtype, x.shape, x.chunks, x.compression, x.fletcher32) != (
                y.dtype,
                y.shape,
                y.chunks,
                y.compression,
                y.fletcher32,
            ):
                return False
            vx, vy = x[()], y[()]
            same = vx.tolist() == vy.tolist() if vx.dtype == object else vx.tobytes() == vy.tobytes()
            if not same:
                return False
    return True


def _summary(runs: list[dict]) -> dict:
    """Best-of-repeats figures of one revision."""
    best = min(runs, key=lambda r: r["loop_s"])
    n = best["written"]
    return {
        "frames": n,
        "loop_frames_per_s": n / best["loop_s"],
        "loop_ms_per_frame": 1e3 * best["loop_s"] / n,
        "process_s": min(r["process_s"] for r in runs),
        "process_frames_per_s": n / min(r["process_s"] for r in runs),
        "loop_s_all": [r["loop_s"] for r in runs],
    }


def bench_prep_throughput(
    quick: bool, baseline: str | None = DEFAULT_BASELINE, frames: int | None = None, repeats: int | None = None
) -> dict:
    """`adi-prep kitti` on one core: this code and ``baseline`` side by side (see the module docstring)."""
    from adi_prep.synth.drive import DriveConfig, synth_drive

    frames = frames or (6 if quick else 48)
    repeats = repeats or (1 if quick else 3)
    core = sorted(os.sched_getaffinity(0))[-1] if hasattr(os, "sched_getaffinity") else None
    with tempfile.TemporaryDirectory(prefix="bench_prep_fps_") as tmp:
        tmp_path = Path(tmp)
        drive = synth_drive(tmp_path / "raw", DriveConfig(frames=frames, size="kitti"))
        revisions: dict[str, Path] = {"this code": REPO_ROOT}
        skipped = ""
        base_root = None
        if baseline:
            base_root, skipped = _checkout(baseline, tmp_path / "baseline")
            if base_root is not None:
                revisions[f"baseline {baseline}"] = base_root
        try:
            runs: dict[str, list[dict]] = {name: [] for name in revisions}
            for _ in range(repeats):  # alternate, so that a busy spell hits both
                for name, root in revisions.items():
                    out = tmp_path / f"{name.split()[0]}.h5"
                    runs[name].append(_run_once(root, drive, out, core))
            result = {name: _summary(r) for name, r in runs.items()}
            same = _identical(tmp_path / "this.h5", tmp_path / "baseline.h5") if base_root is not None else None
        finally:
            if base_root is not None:
                _remove_checkout(base_root)
    out = {
        "drive": f"adi_prep.synth kitti size, {frames} frames",
        "core": core,
        "repeats": repeats,
        "revisions": result,
        "target_frames_per_s": 20.0,
    }
    if base_root is not None:
        this, base = result["this code"], result[f"baseline {baseline}"]
        out["speedup_loop"] = this["loop_frames_per_s"] / base["loop_frames_per_s"]
        out["caches_byte_identical"] = bool(same)
    else:
        out["baseline_skipped"] = skipped or "no baseline asked for"
    out["meets_target"] = bool(np.isfinite(result["this code"]["loop_frames_per_s"])) and (
        result["this code"]["loop_frames_per_s"] >= out["target_frames_per_s"]
    )
    return out


def markdown_lines(res: dict | None) -> list[str]:
    """The side-by-side table of :func:`bench_prep_throughput` (empty without a result)."""
    if not res or "revisions" not in res:
        return []
    lines = [
        "",
        f"`adi-prep kitti` on one core (core {res['core']}), {res['drive']}, best of {res['repeats']}:",
        "",
        "| revision | frame loop | frames/s | whole process | frames/s incl. start-up |",
        "|---|---|---|---|---|",
    ]
    for name, r in res["revisions"].items():
        lines.append(
            f"| {name} | {r['loop_ms_per_frame']:.1f} ms per frame | {r['loop_frames_per_s']:.1f} "
            f"| {r['process_s']:.2f} s | {r['process_frames_per_s']:.1f} |"
        )
    if "speedup_loop" in res:
        lines.append(
            f"\nframe loop {res['speedup_loop']:.2f}x the baseline; caches byte-identical: "
            f"{res['caches_byte_identical']}; target {res['target_frames_per_s']:.0f} frames/s met: "
            f"{res['meets_target']}"
        )
    else:
        lines.append(f"\nbaseline skipped: {res.get('baseline_skipped', '')}")
    return lines


@click.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("bench"), show_default=True)
@click.option(
    "--baseline", default=DEFAULT_BASELINE, show_default=True, help="Git revision to compare with ('' = none)."
)
@click.option("--frames", type=click.IntRange(3), default=48, show_default=True, help="Frames of the synthetic drive.")
@click.option("--repeats", type=click.IntRange(1), default=3, show_default=True, help="Alternating rounds (best kept).")
def main(out: Path, baseline: str, frames: int, repeats: int) -> None:
    """`adi-prep kitti` frames/s on one core, this code beside BASELINE; writes prep_throughput.json and .md."""
    res = bench_prep_throughput(False, baseline or None, frames, repeats)
    out.mkdir(parents=True, exist_ok=True)
    (out / "prep_throughput.json").write_text(json.dumps(res, indent=2))
    table = "\n".join(markdown_lines(res)).strip() + "\n"
    (out / "prep_throughput.md").write_text(table)
    click.echo(table)


if __name__ == "__main__":
    main()
