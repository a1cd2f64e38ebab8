"""KITTI timestamp files: 'YYYY-MM-DD HH:MM:SS.fffffffff' lines <-> int64 nanoseconds since the Unix epoch (UTC).

Parsing uses integer arithmetic only, so the nanoseconds of every line survive exactly (a float64 second count
since 1970 keeps only ~0.2 us).  Irregular stamps (repeats, steps backwards, holes) are *reported* by
``check_timestamps``, never silently fixed: the navigation filter decides how to use them.
"""

from __future__ import annotations

import datetime as _dt
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from adi_prep.readers.errors import KittiFormatError, read_kitti_text

NS_PER_S = 1_000_000_000
_EPOCH_ORDINAL = _dt.date(1970, 1, 1).toordinal()
_STAMP_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")


def parse_timestamp(text: str) -> int:
    """One KITTI timestamp -> int ns since 1970-01-01 UTC (fractions shorter than 9 digits are right-padded)."""
    m = _STAMP_RE.match(text.strip())
    if m is None:
        raise ValueError(f"not a timestamp 'YYYY-MM-DD HH:MM:SS.fffffffff': {text.strip()!r}")
    year, month, day, hour, minute, second = (int(g) for g in m.groups()[:6])
    frac = m.group(7) or ""
    if hour > 23 or minute > 59 or second > 59:
        raise ValueError(f"time of day out of range: {text.strip()!r}")
    try:
        days = _dt.date(year, month, day).toordinal() - _EPOCH_ORDINAL
    except ValueError as exc:
        raise ValueError(f"invalid date in {text.strip()!r}: {exc}") from None
    seconds = days * 86400 + hour * 3600 + minute * 60 + second
    return seconds * NS_PER_S + int(frac.ljust(9, "0") or "0")


def format_timestamp(ns: int) -> str:
    """int ns since the Unix epoch -> 'YYYY-MM-DD HH:MM:SS.fffffffff' (the exact inverse of ``parse_timestamp``)."""
    seconds, frac = divmod(int(ns), NS_PER_S)
    days, sod = divmod(seconds, 86400)
    date = _dt.date.fromordinal(_EPOCH_ORDINAL + days)
    hour, rem = divmod(sod, 3600)
    minute, second = divmod(rem, 60)
    return f"{date.isoformat()} {hour:02d}:{minute:02d}:{second:02d}.{frac:09d}"


def read_timestamps(path: str | Path) -> np.ndarray:
    """Read a KITTI timestamps file -> (N,) int64 ns; a malformed line raises KittiFormatError with its number."""
    path = Path(path)
    lines = read_kitti_text(path, "timestamps file").splitlines()
    while lines and not lines[-1].strip():  # a trailing newline / blank tail is harmless
        lines.pop()
    out = np.empty(len(lines), dtype=np.int64)
    for i, line in enumerate(lines):
        try:
            out[i] = parse_timestamp(line)
        except ValueError as exc:
            raise KittiFormatError(path, f"line {i + 1}: {exc}") from None
    return out


def write_timestamps(path: str | Path, ns: Iterable[int] | np.ndarray) -> None:
    """Write int ns stamps as a KITTI timestamps file (one line each, nanosecond precision, trailing newline)."""
    values = np.asarray(ns)
    if values.ndim != 1 or not np.issubdtype(values.dtype, np.integer):
        raise ValueError("timestamps must be a 1-D integer array of nanoseconds")
    Path(path).write_text("".join(format_timestamp(int(v)) + "\n" for v in values))


def _index_list(idx: np.ndarray, limit: int = 10) -> str:
    shown = ", ".join(str(int(i)) for i in idx[:limit])
    return shown + (f", ... ({len(idx) - limit} more)" if len(idx) > limit else "")


def check_timestamps(ns: np.ndarray, hole_factor: float = 5.0) -> list[str]:
    """Human-readable problems of a stamp series: repeated and backwards stamps (by index), holes > hole_factor x
    the median step.  An empty list means strictly increasing stamps without holes."""
    ns = np.asarray(ns, dtype=np.int64)
    problems: list[str] = []
    if ns.size < 2:
        return problems
    dt = np.diff(ns)
    repeated = np.flatnonzero(dt == 0) + 1
    backwards = np.flatnonzero(dt < 0) + 1
    if repeated.size:
        problems.append(
            f"{repeated.size} repeated timestamp(s) (same stamp as the previous line) at index {_index_list(repeated)}"
        )
    if backwards.size:
        worst = int(-dt.min())
        problems.append(
            f"{backwards.size} timestamp(s) going backwards at index {_index_list(backwards)} "
            f"(largest step back {worst / NS_PER_S:.6f} s)"
        )
    positive = dt[dt > 0]
    if positive.size:
        median = float(np.median(positive))
        holes = np.flatnonzero(dt > hole_factor * median) + 1
        if holes.size:
            problems.append(
                f"{holes.size} hole(s) longer than {hole_factor:g} x the median step "
                f"({median / NS_PER_S:.6f} s) before index {_index_list(holes)} "
                f"(longest {dt.max() / NS_PER_S:.6f} s)"
            )
    return problems
