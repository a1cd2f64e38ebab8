"""Worker processes of the matcher: a spawned pool and an ordered map over it (or in this process)."""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import cv2

from adi_prep.readers.worker_process import die_with_parent


def _init_worker() -> None:
    die_with_parent()  # an orphan exits quietly (no BrokenPipe traceback) and Ctrl-C is the parent's
    cv2.setNumThreads(1)  # one process per core: no thread pools inside


#: the -W option the resource tracker of spawned pools starts with (see _quiet_resource_tracker)
_TRACKER_WARNING = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (it inherits sys.warnoptions) without its warning about the
    pool's semaphores: after a kill -9 of this process it removes them and would say so on the terminal."""
    from multiprocessing import resource_tracker

    added = _TRACKER_WARNING not in sys.warnoptions
    if added:
        sys.warnoptions.append(_TRACKER_WARNING)
    try:
        resource_tracker.ensure_running()
    finally:
        if added:
            sys.warnoptions.remove(_TRACKER_WARNING)


def worker_pool(workers: int) -> AbstractContextManager[Any]:
    """A pool of ``workers`` spawned processes, or a null context giving 1 when workers <= 1.  Spawned, not
    forked: forking a process that has run OpenCV's or BLAS's thread pools can deadlock the children.  Its
    workers exit quietly when this process dies (die_with_parent)."""
    if workers <= 1:
        return nullcontext(1)
    _quiet_resource_tracker()
    return multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)


Workers = Any  # an int (1: in this process; more: a pool for this call) or a pool from worker_pool()


def parallel_imap(
    fn: Callable[[Any], Any], items: Sequence[Any], workers: Workers = 1, chunksize: int = 8
) -> Iterator[Any]:
    """fn(x) for x in items, yielded in order as they arrive, in this process or over a worker pool
    (``workers``); an exception in a worker is raised here."""
    if isinstance(workers, int):
        if workers <= 1 or len(items) < 2:
            for x in items:
                yield fn(x)
            return
        with worker_pool(min(workers, len(items))) as pool:
            yield from parallel_imap(fn, items, pool, chunksize)
        return
    yield from workers.imap(fn, items, chunksize=max(1, min(chunksize, len(items) // 8 or 1)))


def parallel_map(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    workers: Workers = 1,
    update: Callable[[int], None] | None = None,
    chunksize: int = 8,
) -> list[Any]:
    """[fn(x) for x in items] in order, in this process or over a worker pool (``workers``); ``update(1)`` per
    item; an exception in a worker is raised here."""
    update = update or (lambda n: None)
    out = []
    for r in parallel_imap(fn, items, workers, chunksize):
        out.append(r)
        update(1)
    return out
