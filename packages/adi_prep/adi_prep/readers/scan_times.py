"""Scan times of a raw drive: the Velodyne stamps, or (reported) the synced OXTS stamps in their place.

Policy (README "Data layout"): ``velodyne_points/timestamps.txt`` is read and checked. A missing file is not an
error: the scans then get the synced OXTS stamps (one per scan, the OXTS sample nearest each scan) and that is
recorded. A present but bad file (a garbled line, fewer or more lines than scans, a repeated or backwards stamp)
stops with the file and line, unless ``fallback='oxts'``, which takes the OXTS stamps and records why. Times are
never left as zeros. The camera's ``image_0x/timestamps.txt`` is held to the same checks: its stamps are not
used (the synced images are triggered by the scans), but a bad file is a damaged drive, so it stops too, and
under ``fallback='oxts'`` it is recorded instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adi_prep.readers.errors import KittiFormatError, KittiMissingError

TIMESTAMP_FALLBACKS = ("none", "oxts")


class TimestampFallbackError(KittiFormatError):
    """A bad timestamps file that ``fallback='oxts'`` would go past: the message ends with the hint to pass
    ``--timestamp-fallback oxts`` (an option of `adi-prep kitti`, `road` and `poses`); a command without that
    option reports ``without_hint()`` (``bare``: the problem alone)."""

    def __init__(self, path: str | Path, problem: str, bare: str | None = None) -> None:
        super().__init__(path, problem)
        self.bare = problem if bare is None else bare

    def __reduce__(self):  # pickled by worker processes with the three-argument constructor
        return (type(self), (self.path, self.problem, self.bare))

    def without_hint(self) -> KittiFormatError:
        """The same error without the option hint."""
        return KittiFormatError(self.path, self.bare)


@dataclass
class ScanTimes:
    """(N,) int64 ns per scan, where they came from ('velodyne', 'oxts-grid' or 'oxts'), and the problems found."""

    ns: np.ndarray
    source: str
    problems: list[str] = field(default_factory=list)


def first_non_increasing(ns: np.ndarray) -> int | None:
    """Index of the first stamp that repeats or goes back (None when strictly increasing)."""
    bad = np.nonzero(np.diff(np.asarray(ns, dtype=np.int64)) <= 0)[0]
    return int(bad[0]) + 1 if bad.size else None


def _oxts_stamps(drive, n_scans: int, why: str) -> ScanTimes:
    """The synced OXTS stamps as scan times (they must be one per scan and increasing)."""
    path = drive.timestamps_path("oxts")
    try:
        ox = drive.timestamps("oxts")
    except (KittiFormatError, KittiMissingError) as exc:
        raise KittiFormatError(exc.path, f"{exc.problem}; needed as scan times because {why}") from None
    if ox.size != n_scans:
        raise KittiFormatError(
            path, f"{ox.size} OXTS stamps for {n_scans} scans: cannot stand in as scan times ({why})"
        )
    bad = first_non_increasing(ox)
    if bad is not None:
        raise KittiFormatError(
            path, f"line {bad + 1}: the stamp repeats or goes back; cannot stand in as scan times ({why})"
        )
    grid = regular_scan_grid(ox)
    if grid is None:
        return ScanTimes(ox, "oxts", [f"{drive.path}: scan times are the synced OXTS stamps ({why})"])
    return ScanTimes(
        grid,
        "oxts-grid",
        [f"{drive.path}: scan times are the regular grid fitted to the synced OXTS stamps ({why})"],
    )


#: largest departure (ns) of a synced OXTS stamp from its fitted grid for the grid to stand in as scan times:
#: the stamps are the ~100 Hz samples nearest the scans (within 5 ms of a regular 100 Hz stream; real
#: 2011_09_26_0001 reaches 6.9 ms), far below a dropped scan's 100 ms
GRID_TOLERANCE_NS = 10_000_000


def regular_scan_grid(oxts_ns: np.ndarray) -> np.ndarray | None:
    """Scan times as the least-squares regular grid t_k = a + b k through the synced OXTS stamps, or None.

    The scanner turns at a steady rate (real 2011_09_26_0001: Velodyne stamps 103.08 ms apart, SD 0.05 ms) and
    each synced OXTS record is the ~100 Hz sample nearest its scan, so the OXTS stamps step by 100 or 110 ms and
    scatter +-5 ms around the scan times; the fitted grid is within 0.6 ms RMS of the real Velodyne stamps
    (up to a constant, the OXTS latency, which moves every scan alike). None when a stamp departs from the grid
    by more than GRID_TOLERANCE_NS (a dropped scan or an irregular clock: the stamps are then used as they are).
    """
    ns = np.asarray(oxts_ns, dtype=np.int64)
    if ns.size < 3:
        return None
    k = np.arange(ns.size, dtype=np.float64)
    rel = (ns - ns[0]).astype(np.float64)
    slope, icpt = np.polyfit(k, rel, 1)
    fit = icpt + slope * k
    if np.max(np.abs(rel - fit)) > GRID_TOLERANCE_NS:
        return None
    return ns[0] + np.round(fit).astype(np.int64)


def camera_time_problems(drive, fallback: str = "none") -> list[str]:
    """Check the camera's timestamps file like the scans' (module docstring): [] when good or absent."""
    sensor = f"image_0{drive.camera}"
    path = drive.timestamps_path(sensor)
    if not path.exists() or not drive.has_data(sensor):
        return []
    drive.sensor_frame_ids(sensor)  # a gap in the image numbering is no timestamp problem: no fallback helps
    try:
        ns = drive.timestamps(sensor)
        bad = first_non_increasing(ns)
        if bad is not None:
            how = "repeats" if ns[bad] == ns[bad - 1] else "goes back"
            raise KittiFormatError(
                path, f"line {bad + 1}: the stamp {how} (line {bad}: a repeated, swapped or edited line)"
            )
    except KittiFormatError as exc:
        if fallback != "oxts":
            bare = f"{exc.problem}; the drive looks damaged"
            raise TimestampFallbackError(exc.path, f"{bare} (pass --timestamp-fallback oxts to go on)", bare) from None
        return [f"{exc.path}: {exc.problem} (image stamps are not used; went on under --timestamp-fallback oxts)"]
    return []


def scan_times(drive, fallback: str = "none") -> ScanTimes:
    """Scan times of a readers.RawDrive under the policy of the module docstring."""
    if fallback not in TIMESTAMP_FALLBACKS:
        raise ValueError(f"timestamp fallback must be one of {TIMESTAMP_FALLBACKS}, got {fallback!r}")
    camera_problems = camera_time_problems(drive, fallback)
    times = _velodyne_or_oxts(drive, fallback)
    times.problems = camera_problems + times.problems
    return times


def _velodyne_or_oxts(drive, fallback: str) -> ScanTimes:
    """The Velodyne stamps when good, else (missing file, or a bad one under 'oxts') the synced OXTS stamps."""
    n_scans = len(drive.sensor_frame_ids("velodyne")) if drive.has_data("velodyne") else len(drive)
    path = drive.timestamps_path("velodyne")
    if not path.exists():
        return _oxts_stamps(drive, n_scans, f"{path} does not exist")
    try:
        ns = drive.timestamps("velodyne")  # also checks the line count against the scans
        bad = first_non_increasing(ns)
        if bad is not None:
            how = "repeats" if ns[bad] == ns[bad - 1] else "goes back"
            bare = f"line {bad + 1}: the stamp {how} (line {bad}: a repeated, swapped or edited line"
            # the full text is also what a fallback run records (params.problems): kept as it was
            raise TimestampFallbackError(
                path, f"{bare}; pass --timestamp-fallback oxts to use the OXTS stamps)", bare + ")"
            )
    except KittiFormatError as exc:
        if fallback != "oxts":
            raise
        return _oxts_stamps(drive, n_scans, f"{exc.path}: {exc.problem}")
    return ScanTimes(ns, "velodyne")
