"""What every worker process of a pool runs first: it dies quietly with its parent and leaves Ctrl-C to it.

The first stage holds it so that every stage's pools (match-road's, the cache runner's, predict --drive's) can
use the one function (``adi_prep.cache.lock`` re-exports it)."""

from __future__ import annotations

import os


def die_with_parent() -> None:
    """In a worker process: receive SIGTERM when the parent dies (Linux), die silently on a broken pipe, and
    leave Ctrl-C to the parent.

    A terminal's Ctrl-C reaches the whole process group; the parent stops the pool (and its own death takes the
    workers down), so a worker ignores SIGINT rather than print a KeyboardInterrupt traceback of its own.  A
    worker that writes a result after its parent died (the kernel closes the parent's pipes before it sends the
    death signal) would print a BrokenPipeError traceback; SIGPIPE's default action ends it without a word.
    """
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() == 1:  # the parent died before the call
            os._exit(1)
    except (OSError, AttributeError):
        pass
