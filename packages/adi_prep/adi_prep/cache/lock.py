"""An exclusive lock next to an output: two runs never write the same cache at once.

``<out>.lock`` holds the owner's pid, host and start time (JSON) and is held with ``fcntl.flock`` for the run.
The kernel releases a flock when its holder dies, so a lock file whose flock can be taken is stale: it is taken
over and said so. A second live run gets ``OutputLocked`` naming the owner. Worker processes of a run are asked
to die with their parent (``die_with_parent``, Linux prctl PR_SET_PDEATHSIG; defined in readers.worker_process
for every stage's pools), so an orphan never keeps a file.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from adi_prep.readers.worker_process import die_with_parent

__all__ = ["OutputLock", "OutputLocked", "die_with_parent", "lock_path"]


class OutputLocked(RuntimeError):
    """Another live run holds the output's lock; the message names the output and the owner."""


def lock_path(out: str | Path) -> Path:
    """``<out>.lock``."""
    out = Path(out)
    return out.with_name(out.name + ".lock")


class OutputLock:
    """``with OutputLock(out):`` ... or acquire() / release(); ``took_over`` holds a stale owner's description."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.path = lock_path(self.out)
        self.fd: int | None = None
        self.took_over: str | None = None

    def acquire(self) -> OutputLock:
        """Take the lock or raise OutputLocked (a stale lock of a dead process is taken over)."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _describe(_read(fd))
            os.close(fd)
            raise OutputLocked(
                f"{self.out}: another run is writing it ({owner}; lock {self.path}); wait for it to finish or stop it"
            ) from None
        previous = _read(fd)
        if previous:
            self.took_over = _describe(previous)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self.fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and drop the flock (idempotent)."""
        if self.fd is None:
            return
        import fcntl

        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read(fd: int) -> dict:
    """The JSON a lock file holds ({} when empty or garbled)."""
    try:
        raw = os.pread(fd, 4096, 0)
        return json.loads(raw.decode()) if raw.strip() else {}
    except (OSError, ValueError):
        return {}


def _describe(info: dict) -> str:
    """'pid 123 on host, started ...' for a message."""
    if not info:
        return "owner unknown"
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}"
