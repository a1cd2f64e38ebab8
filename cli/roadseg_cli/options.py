"""What the commands share: finite-float parameter types (click.FloatRange lets NaN through), up-front output
checks, output locks and the click progress bar the libraries report through."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import click
from adi_prep.base.progress import Progress, ProgressBar, null_progress


class FiniteFloat(click.ParamType):
    """A finite float, optionally > or >= a minimum and <= a maximum (NaN and inf are refused)."""

    name = "float"

    def __init__(self, minimum: float | None = None, maximum: float | None = None, min_open: bool = False) -> None:
        self.minimum, self.maximum, self.min_open = minimum, maximum, min_open

    def convert(self, value, param, ctx) -> float:
        """Parse and check one value (click calls this)."""
        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        if self.minimum is not None and (x <= self.minimum if self.min_open else x < self.minimum):
            self.fail(f"{value!r} must be {'>' if self.min_open else '>='} {self.minimum}", param, ctx)
        if self.maximum is not None and x > self.maximum:
            self.fail(f"{value!r} must be <= {self.maximum}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"FiniteFloat({self.minimum}, {self.maximum})"


POSITIVE = FiniteFloat(0.0, min_open=True)
NON_NEGATIVE = FiniteFloat(0.0)


def _first_existing(path):
    """The path itself or its nearest existing ancestor."""
    from pathlib import Path

    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output(path, kind: str = "file", option: str = "--out") -> None:
    """Before any work: ClickException when ``path`` (an output file or folder) cannot be written.

    Refused: a folder where a file should be (or a file where a folder should be), a file in the way of the
    folders above it, and a first existing folder that this process may not write into.
    """
    import os
    from pathlib import Path

    p = Path(path)
    if p.exists():
        if kind == "file" and p.is_dir():
            raise click.ClickException(f"{p}: is a folder; {option} needs a file name")
        if kind == "dir" and not p.is_dir():
            raise click.ClickException(f"{p}: is a file; {option} needs a folder")
        target = p if kind == "dir" else p.parent
    else:
        target = _first_existing(p.parent if kind == "file" else p)
        if not target.is_dir():
            raise click.ClickException(f"{p}: cannot be created: {target} is a file, not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        raise click.ClickException(f"{p}: cannot be written: {target} is read-only for this user")


def run_lock(out):
    """The output lock of a run (adi_prep.cache.lock; the rank-0 process of a torchrun job takes it), or a
    ClickException naming the live run that holds it. Call .release() when done."""
    import os

    from adi_prep.cache.lock import OutputLock, OutputLocked

    lock = OutputLock(out)
    if int(os.environ.get("RANK", "0")) != 0:
        return lock  # released trivially: never acquired
    try:
        lock.acquire()
    except OutputLocked as exc:
        raise click.ClickException(str(exc)) from None
    if lock.took_over:
        click.echo(f"took over the stale lock of a run that died ({lock.took_over})", err=True)
    return lock


@contextmanager
def output_locks(*outs) -> Iterator[None]:
    """Hold the run locks of every output (``<out>.lock`` each, see run_lock) for the block."""
    locks = []
    try:
        for out in outs:
            locks.append(run_lock(out))
        yield
    finally:
        for lock in reversed(locks):
            lock.release()


def without_option_hint(exc: BaseException) -> str:
    """An error's message without the hint of an option this command lacks (readers.scan_times'
    TimestampFallbackError names `--timestamp-fallback`, an option of kitti, road and poses only)."""
    without = getattr(exc, "without_hint", None)
    return str(without()) if callable(without) else str(exc)


def click_progress(prefix: str = "", width: int = 0) -> Progress:
    """The command line's progress factory (base.progress protocol): a click bar on stderr, its label
    ``prefix + label`` padded to ``width``, the info of ``update(n, info)`` shown beside it; no bar for no steps."""

    def factory(label: str, total: int, /) -> AbstractContextManager[ProgressBar]:
        if total == 0:
            return null_progress(label, total)
        return click.progressbar(
            length=total,
            label=f"{prefix}{label}".ljust(width),
            file=sys.stderr,
            show_pos=True,
            show_eta=True,
            item_show_func=lambda info: info or "",
        )

    return factory


def choice_option(name: str, choices: Sequence[str], default: str, help: str) -> Callable:
    """A click option taking one of ``choices`` (its default shown in --help)."""
    return click.option(name, type=click.Choice(list(choices)), default=default, show_default=True, help=help)


def drive_option(help: str, required: bool = True) -> Callable:
    """The ``--drive`` option of the commands that read one raw drive folder (as ``drive_dir``)."""
    return click.option(
        "--drive",
        "drive_dir",
        required=required,
        default=None,
        type=click.Path(file_okay=False, path_type=Path),
        help=help,
    )


def out_option(help: str, folder: bool = False) -> Callable:
    """A required ``--out``: a file (``folder`` False) or a folder."""
    kind = click.Path(file_okay=False, path_type=Path) if folder else click.Path(dir_okay=False, path_type=Path)
    return click.option("--out", required=True, type=kind, help=help)


def command_group(help: str, commands: Sequence[click.Command]) -> click.Group:
    """A top-level command (-h / --help, --version) made of ``commands``."""
    group = click.Group(help=help, commands=list(commands), context_settings={"help_option_names": ["-h", "--help"]})
    return click.version_option(package_name="roadseg3mt")(group)
