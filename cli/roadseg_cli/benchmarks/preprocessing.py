"""`make bench` figures of the preprocessing: per-stage time per KITTI-size frame, fast vs reference ADI, fps.

The references are the plain-loop oracles of tests/oracles/adi.py (test code, loaded from this checkout).

Frames come from ``adi_prep.synth`` (KITTI size: 375 x 1242, ~120,000 points per scan) when it can write a
drive; ``source`` in the result says which.  All
timings are medians over frames, in seconds of wall time, measured in this single-threaded process (the hot
paths make no BLAS calls); the ``*_cpu_s`` figures and ``stages_cpu`` are process CPU time, the better measure on a
shared machine (wall time counts the waits for a busy core). The measured figures are in bench/results.md and
the README.
"""

from __future__ import annotations

import importlib.util
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from adi_prep.adi.formula import AdiParams, adi_values
from adi_prep.adi.multi import temporal_adi
from adi_prep.adi.targets import point_normals
from adi_prep.cache.compute import compute_frame
from adi_prep.cache.jobs import PrepConfig, RunOptions
from adi_prep.cache.source_run import run_source, source_frame_jobs, source_frames
from adi_prep.cache.writer import CacheSpec, CacheWriter
from adi_prep.geometry.projection import merge_projections, project_to_image, velo_to_image_matrix
from adi_prep.readers import read_velodyne_bin
from adi_prep.sources.kitti_raw import KittiRawSource
from adi_prep.sources.poses import frame_poses


def _checksum_cost(records: list, tmp_path: Path, H: int, W: int) -> dict[str, float]:
    """CPU seconds per frame writing the frame datasets (lzf, rgb raw) with and without Fletcher-32 checksums."""
    import h5py
    from adi_prep import cache_format as fmt

    out: dict[str, float] = {}
    for fl in (False, True):
        best = float("inf")
        for rep in range(3):
            path = tmp_path / f"fl{int(fl)}_{rep}.h5"
            c0 = time.process_time()
            with h5py.File(path, "w") as f:
                for a in fmt.FRAME_ARRAYS:
                    row = a.row_shape(H, W)
                    filters = a.filters("lzf") | {"fletcher32": fl}
                    ds = f.create_dataset(
                        a.name, shape=(len(records), *row), dtype=a.dtype, chunks=(1, *row), **filters
                    )
                    for i, rec in enumerate(records):
                        ds[i] = np.asarray(getattr(rec, a.name)).astype(a.dtype, copy=False)
            best = min(best, (time.process_time() - c0) / max(1, len(records)))
            path.unlink()
        out["with_checksum_cpu_s" if fl else "without_checksum_cpu_s"] = best
    out["checksum_cost_cpu_s"] = out["with_checksum_cpu_s"] - out["without_checksum_cpu_s"]
    return out


def _make_drive(root: Path, frames: int) -> tuple[Path, str]:
    """A KITTI-size synthetic drive (a failure of the synthetic world is an error, not a different drive)."""
    from adi_prep.synth.drive import DriveConfig, synth_drive

    return synth_drive(root, DriveConfig(frames=frames, size="kitti")), "adi_prep.synth (kitti size)"


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def bench_preprocessing(quick: bool) -> dict:
    """Per-stage seconds per frame, the core 3-channel timing, reference ADI timing and whole-command fps."""
    frames = 4 if quick else 12
    with tempfile.TemporaryDirectory(prefix="bench_prep_") as tmp:
        tmp_path = Path(tmp)
        drive_path, source = _make_drive(tmp_path / "raw", frames)
        src = KittiRawSource(drive_path)
        drive = src.drive
        config = PrepConfig(pose_source="groundtruth")
        refs = source_frames(src)
        poses, _ = frame_poses(src, refs, "groundtruth")
        jobs = source_frame_jobs(src, refs, range(len(refs)), poses, config)
        H, W = drive.image(0).shape[:2]
        per_frame = _stage_timings(jobs, config, tmp_path / "bench.h5", H, W)
        checksum = _checksum_cost(per_frame.pop("records"), tmp_path, H, W)
        calib = drive.calib
        P = velo_to_image_matrix(calib.P_rect_20, calib.R_rect_00, calib.T_cam0_velo_unrect)
        core = _core_timings(jobs, config, P, H, W)
        adi_ref = _adi_vs_reference(jobs, P, H, W)
        normals_ref = _normals_vs_reference(jobs, config, P, H, W)
        # the whole command path (reading, targets, HDF5 write; ground-truth poses), one process
        t0, c0 = time.perf_counter(), time.process_time()
        summary = run_source(
            KittiRawSource(drive_path), str(tmp_path / "whole.h5"), config, options=RunOptions(overwrite=True)
        )
        whole_s, whole_cpu = time.perf_counter() - t0, time.process_time() - c0

    med = {k: _median(v) for k, v in per_frame["stages"].items()}
    steady_cpu = per_frame["steady_cpu"]
    return {
        "source": source,
        "frames": len(jobs),
        "image_size": [H, W],
        "points_per_scan": core.pop("points_per_scan"),
        "occupied_pixels_per_channel": adi_ref.pop("occupied_pixels"),
        "stages": {
            "reading": med.get("reading", 0.0),
            "registration": 0.0,  # folded into the projection matrix: one 3x4 product per scan, timed there
            "projection": med.get("projection", 0.0),
            "adi": med.get("adi", 0.0),
            "targets": med.get("targets", 0.0),
            "hdf5_write": med.get("hdf5_write", 0.0),
        },
        "stages_cpu": {k: _median(v) for k, v in per_frame["stages_cpu"].items()},
        "fletcher32": checksum,
        "baselines": core
        | {
            "frame_compute_cpu_s": _median(per_frame["frame_cpu"]),
            # compute + write of the frames with three distinct scans (all but the first two of a drive, whose
            # channels reuse scan 0 and are cheaper): the rate of a long drive, without the command's set-up
            "steady_frame_compute_write_cpu_s": _median(steady_cpu),
            "steady_frames_per_cpu_second": 1.0 / _median(steady_cpu) if steady_cpu else float("nan"),
        }
        | adi_ref
        | normals_ref
        | {
            "kitti_command_frames_per_second_one_core": summary.written / whole_s if whole_s > 0 else 0.0,
            "kitti_command_frames_per_cpu_second": summary.written / whole_cpu if whole_cpu > 0 else 0.0,
        },
    }


def _stage_timings(jobs: list, config: PrepConfig, path: Path, H: int, W: int) -> dict:
    """Per-frame stage timings (wall and CPU) of compute_frame + the HDF5 write, and the first records."""
    spec = CacheSpec([j.frame_id for j in jobs], [j.source for j in jobs], [""] * len(jobs), H, W, config.to_dict(), {})
    writer = CacheWriter(path, spec, overwrite=True)
    stages: dict[str, list[float]] = {}
    stages_cpu: dict[str, list[float]] = {}
    frame_cpu, steady_cpu, records = [], [], []
    for job in jobs:
        c0 = time.process_time()
        rec = compute_frame(job, config)
        if len(records) < 6:
            records.append(rec)
        frame_cpu.append(time.process_time() - c0)
        t0, c0 = time.perf_counter(), time.process_time()
        writer.write(job.slot, rec)
        rec.timings["hdf5_write"] = time.perf_counter() - t0
        rec.timings_cpu["hdf5_write"] = time.process_time() - c0
        if len({str(c[0][0]) for c in job.channels}) == 3:  # three distinct scans: a frame inside a drive
            steady_cpu.append(frame_cpu[-1] + rec.timings_cpu["hdf5_write"])
        for k, v in rec.timings.items():
            stages.setdefault(k, []).append(v)
        for k, v in rec.timings_cpu.items():
            stages_cpu.setdefault(k, []).append(v)
    writer.close()
    return {
        "stages": stages,
        "stages_cpu": stages_cpu,
        "frame_cpu": frame_cpu,
        "steady_cpu": steady_cpu,
        "records": records,
    }


def _core_timings(jobs: list, config: PrepConfig, P: np.ndarray, H: int, W: int) -> dict:
    """The core: registration + projection + 3-channel ADI of scans already in memory (no file reading)."""
    core, core_cpu, proj_only, n_points = [], [], [], []
    for job in jobs[2:] if len(jobs) > 2 else jobs:
        scans = [read_velodyne_bin(c[0][0]) for c in job.channels]
        transforms = [c[0][1] for c in job.channels]
        n_points.append(scans[0].shape[0])
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            temporal_adi(scans, transforms, P, H, W, config.adi, np.float16)
            core.append(time.perf_counter() - t0)
            core_cpu.append(time.process_time() - c0)
            t0 = time.perf_counter()
            for s, T in zip(scans, transforms, strict=True):
                project_to_image(s, P, H, W, T_t_s=T)
            proj_only.append(time.perf_counter() - t0)
    return {
        "points_per_scan": int(np.median(n_points)) if n_points else 0,
        "registration_projection_3ch_adi_s": _median(core),
        "registration_projection_3ch_adi_cpu_s": _median(core_cpu),
        "registration_projection_3ch_adi_target_s": 0.010,
        "registration_projection_3_scans_s": _median(proj_only),
    }


def _adi_oracles():
    """tests/oracles/adi.py of this checkout: the plain-loop references are test code, and make bench runs in a
    checkout (the module imports only adi_prep)."""
    path = Path(__file__).resolve().parents[3] / "tests" / "oracles" / "adi.py"
    spec = importlib.util.spec_from_file_location("oracles_adi", path)
    if spec is None or spec.loader is None or not path.is_file():
        raise FileNotFoundError(f"{path}: the reference ADI and normals of the benchmark are missing")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _adi_vs_reference(jobs: list, P: np.ndarray, H: int, W: int) -> dict:
    """The fast ADI against the plain-loop reference on one channel of one frame."""
    proj = project_to_image(read_velodyne_bin(jobs[-1].channels[0][0][0]), P, H, W)
    fast = []
    for _ in range(5):
        t0 = time.perf_counter()
        v_fast = adi_values(proj, AdiParams())
        fast.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    v_ref = _adi_oracles().adi_values_reference(proj, AdiParams())
    ref_s = time.perf_counter() - t0
    return {
        "occupied_pixels": len(proj),
        "adi_fast_one_channel_s": _median(fast),
        "adi_reference_one_channel_s": ref_s,
        "adi_fast_vs_reference_speedup": ref_s / _median(fast) if fast else float("nan"),
        "adi_fast_minus_reference_max_abs": float(np.max(np.abs(v_fast - v_ref))) if len(proj) else 0.0,
    }


def _normals_vs_reference(jobs: list, config: PrepConfig, P: np.ndarray, H: int, W: int) -> dict:
    """Normals of the merged t, t-1, t-2 projection: fast vs the plain-loop reference on a sample of points."""
    merged = merge_projections(
        [project_to_image(read_velodyne_bin(c[0][0]), P, H, W, T_t_s=c[0][1]) for c in jobs[-1].channels]
    )
    n_fast = []
    for _ in range(3):
        c0 = time.process_time()
        nf, vf = point_normals(merged, config.normals)
        n_fast.append(time.process_time() - c0)
    sample = np.random.default_rng(0).choice(len(merged), min(len(merged), 300), replace=False)
    c0 = time.process_time()
    nr, vr = _adi_oracles().point_normals_reference(merged, config.normals, points=sample)
    ref_per_point = (time.process_time() - c0) / max(1, sample.shape[0])
    both = sample[vr[sample] & vf[sample]]
    return {
        "normals_fast_cpu_s": _median(n_fast),
        "normals_reference_cpu_s_extrapolated": ref_per_point * len(merged),
        "normals_fast_vs_reference_speedup": ref_per_point * len(merged) / _median(n_fast),
        "normals_fast_reference_mask_agreement": float(np.mean(vf[sample] == vr[sample])) if sample.shape[0] else 1.0,
        "normals_fast_reference_max_one_minus_abs_cos": float(
            np.max(1.0 - np.abs(np.einsum("ki,ki->k", nf[both], nr[both])))
        )
        if both.size
        else 0.0,
    }
