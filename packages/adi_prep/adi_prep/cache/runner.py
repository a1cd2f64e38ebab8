"""The write loop: frames computed here or in worker processes, written by this process (CacheWriter)."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import nullcontext

from adi_prep.cache.compute import compute_frame
from adi_prep.cache.jobs import FrameJob, PrepConfig, RunSummary
from adi_prep.cache.lock import die_with_parent
from adi_prep.cache.writer import CacheWriter, FrameRecord
from adi_prep.readers import (
    KittiFormatError,
)


# ---- the write loop ---------------------------------------------------------------------------------------------
def _worker_run(job: FrameJob, config: PrepConfig, skip_bad: bool) -> tuple:
    """One frame in a worker process: (slot, record, None) or (slot, None, the reading error)."""
    try:
        return job.slot, compute_frame(job, config, skip_bad), None
    except KittiFormatError as exc:
        return job.slot, None, exc


def frame_handler(
    writer: CacheWriter, summary: RunSummary, skip_bad: bool, name_of: Callable[[int], str]
) -> Callable[[int, FrameRecord | None, Exception | None], None]:
    """``handle(slot, record, error)``: write a computed frame and account for it, or report/raise its error."""

    def handle(slot: int, rec: FrameRecord | None, err: Exception | None) -> None:
        if err is not None:
            if not skip_bad:
                raise err
            summary.skipped.append(name_of(slot))
            summary.problems.append(f"left out {name_of(slot)}: {err}")
            return
        tw = time.perf_counter()
        writer.write(slot, rec)
        rec.timings["hdf5_write"] = time.perf_counter() - tw
        for k, v in rec.timings.items():
            summary.stage_seconds[k] = summary.stage_seconds.get(k, 0.0) + v
        summary.problems.extend(rec.problems or [])
        summary.written += 1

    return handle


def run_jobs(
    jobs: list[FrameJob],
    writer: CacheWriter,
    config: PrepConfig,
    skip_bad: bool = False,
    workers: int = 1,
    progress: Callable[[int], object] | None = None,
    summary: RunSummary | None = None,
) -> RunSummary:
    """Compute the pending jobs (in order, or in a process pool) and write each frame as it arrives.

    An unreadable frame raises (the partial cache keeps every frame written so far) unless ``skip_bad``.
    """
    summary = summary or RunSummary(out=writer.out)
    pending = set(writer.pending())
    todo = [j for j in jobs if j.slot in pending]
    t_start = time.perf_counter()

    names = {j.slot: j.frame_id for j in todo}
    handle = frame_handler(writer, summary, skip_bad, names.__getitem__)
    bar_cm = progress(len(todo)) if progress is not None else nullcontext()
    try:
        with bar_cm as bar:
            _loop(todo, config, skip_bad, workers, handle, bar)
    finally:
        summary.seconds += time.perf_counter() - t_start
        writer.add_problems(summary.problems)
    return summary


def _loop(todo: list[FrameJob], config: PrepConfig, skip_bad: bool, workers: int, handle, bar) -> None:
    """Sequential or process-pool computation; ``handle(slot, record, error)`` runs in this process."""
    if workers <= 1:
        scan_cache: dict = {}
        for job in todo:
            try:
                rec = compute_frame(job, config, skip_bad, scan_cache)
            except KittiFormatError as exc:
                handle(job.slot, None, exc)
            else:
                handle(job.slot, rec, None)
            if bar is not None:
                bar.update(1)
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=die_with_parent) as pool:
        queue = list(reversed(todo))
        running = set()
        while queue or running:
            while queue and len(running) < 2 * workers:
                running.add(pool.submit(_worker_run, queue.pop(), config, skip_bad))
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                handle(*fut.result())
                if bar is not None:
                    bar.update(1)
