"""KITTI OXTS packets (GPS/IMU): one text file of 30 numbers per epoch plus a timestamps.txt (reference.md §1).

``load_oxts`` returns an ``OxtsSeries`` with the 30 fields named (a structured float64 array).  Every data file
must hold exactly one line of 30 finite numbers, the files must be numbered 0..N-1 without gaps and
timestamps.txt must have one line per file; anything else raises ``KittiFormatError`` naming the file.
Repeated, backwards or irregular stamps (normal in ``*_extract`` drives) are listed in ``OxtsSeries.problems``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adi_prep.readers.errors import KittiFormatError, KittiMissingError, read_kitti_text
from adi_prep.readers.timestamps import NS_PER_S, check_timestamps, read_timestamps, write_timestamps

OXTS_FIELDS: tuple[str, ...] = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
OXTS_INT_FIELDS: tuple[str, ...] = ("navstat", "numsats", "posmode", "velmode", "orimode")
OXTS_DTYPE = np.dtype([(name, np.float64) for name in OXTS_FIELDS])

# KITTI's dataformat.txt with its two typos fixed (reference.md §1: 'ay' written for 'az', pos_accuracy text).
DATAFORMAT_TXT = """\
lat:   latitude of the oxts-unit (deg)
lon:   longitude of the oxts-unit (deg)
alt:   altitude of the oxts-unit (m)
roll:  roll angle (rad),    0 = level, positive = left side up,      range: -pi   .. +pi
pitch: pitch angle (rad),   0 = level, positive = front down,        range: -pi/2 .. +pi/2
yaw:   heading (rad),       0 = east,  positive = counter clockwise, range: -pi   .. +pi
vn:    velocity towards north (m/s)
ve:    velocity towards east (m/s)
vf:    forward velocity, i.e. parallel to earth-surface (m/s)
vl:    leftward velocity, i.e. parallel to earth-surface (m/s)
vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)
ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)
ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)
az:    acceleration in z, i.e. in direction of vehicle top (m/s^2)
af:    forward acceleration (m/s^2)
al:    leftward acceleration (m/s^2)
au:    upward acceleration (m/s^2)
wx:    angular rate around x (rad/s)
wy:    angular rate around y (rad/s)
wz:    angular rate around z (rad/s)
wf:    angular rate around forward axis (rad/s)
wl:    angular rate around leftward axis (rad/s)
wu:    angular rate around upward axis (rad/s)
pos_accuracy:  position accuracy (north/east in m)
vel_accuracy:  velocity accuracy (north/east in m/s)
navstat:       navigation status (see navstat_to_string)
numsats:       number of satellites tracked by primary GPS receiver
posmode:       position mode of primary GPS receiver (see gps_mode_to_string)
velmode:       velocity mode of primary GPS receiver (see gps_mode_to_string)
orimode:       orientation mode of primary GPS receiver (see gps_mode_to_string)
"""

_FRAME_NAME_RE = re.compile(r"^(\d{10})\.(\w+)$")


@dataclass(eq=False)
class OxtsSeries:
    """OXTS packets of one drive: named fields, int64 ns stamps, the folder read and the irregularities found."""

    records: np.ndarray  # (N,) structured, OXTS_DTYPE
    timestamps_ns: np.ndarray  # (N,) int64 ns since the Unix epoch, UTC
    source: Path
    problems: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.records.shape[0])

    def t_seconds(self) -> np.ndarray:
        """Float64 seconds since the first stamp (the integer difference is taken first, so no precision loss)."""
        if self.timestamps_ns.size == 0:
            return np.zeros(0)
        return (self.timestamps_ns - self.timestamps_ns[0]).astype(np.float64) / NS_PER_S

    def array(self) -> np.ndarray:
        """The records as a plain (N, 30) float64 array, columns in OXTS_FIELDS order."""
        return records_to_array(self.records)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.records[name]


def records_to_array(records: np.ndarray) -> np.ndarray:
    """Structured OXTS records (or an (N, 30) array) -> (N, 30) float64."""
    if records.dtype.names is not None:
        return np.stack([records[name].astype(np.float64) for name in OXTS_FIELDS], axis=-1).reshape(-1, 30)
    arr = np.asarray(records, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 30:
        raise ValueError(f"OXTS records must be structured or (N, 30), got shape {arr.shape}")
    return arr


def array_to_records(values: np.ndarray) -> np.ndarray:
    """(N, 30) float64 -> structured OXTS records (OXTS_DTYPE)."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != 30:
        raise ValueError(f"expected (N, 30) OXTS values, got shape {values.shape}")
    return values.view(OXTS_DTYPE).reshape(-1)


def parse_oxts_text(text: str, path: str | Path) -> np.ndarray:
    """The contents of one OXTS data file -> (30,) float64; anything but one line of 30 finite numbers raises."""
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) != 1:
        raise KittiFormatError(path, f"expected one line of 30 numbers, found {len(lines)} non-empty lines")
    tokens = lines[0].split()
    if len(tokens) != 30:
        raise KittiFormatError(path, f"expected 30 numbers, found {len(tokens)}")
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        field_name = OXTS_FIELDS[tokens.index(bad)]
        raise KittiFormatError(path, f"field '{field_name}' is not a number: {bad!r}") from None
    finite = np.isfinite(values)
    if not finite.all():
        names = [f"{OXTS_FIELDS[i]}={tokens[i]}" for i in np.flatnonzero(~finite)]
        raise KittiFormatError(path, f"non-finite value(s): {', '.join(names)}")
    return values


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_oxts_file(path: str | Path) -> np.ndarray:
    """Read one OXTS data file -> (30,) float64."""
    path = Path(path)
    text = read_kitti_text(path, "OXTS data file")
    return parse_oxts_text(text, path)


def list_frame_files(data_dir: str | Path, suffix: str) -> list[int]:
    """Frame indices of the '<10 digits>.<suffix>' files in a KITTI data folder (names only, no file is opened).

    Files must be numbered 0..N-1: a gap or a late start raises KittiFormatError naming the missing indices.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise KittiMissingError(data_dir, "data folder not found")
    ids = []
    with os.scandir(data_dir) as entries:
        for entry in entries:
            m = _FRAME_NAME_RE.match(entry.name)
            if m is not None and m.group(2) == suffix:
                ids.append(int(m.group(1)))
    ids.sort()
    check_frame_numbering(ids, data_dir)
    return ids


def check_frame_numbering(ids: list[int], data_dir: str | Path) -> None:
    """Raise KittiFormatError when the sorted frame indices are not exactly 0..N-1."""
    if not ids or (ids[0] == 0 and ids[-1] == len(ids) - 1):
        return
    present = np.asarray(ids)
    missing = np.setdiff1d(np.arange(ids[-1] + 1), present)
    shown = ", ".join(str(int(i)) for i in missing[:10])
    more = f", ... ({missing.size - 10} more)" if missing.size > 10 else ""
    raise KittiFormatError(
        data_dir,
        f"gap in the frame numbering: {missing.size} missing frame(s), "
        f"index {shown}{more} (files must be numbered 0..N-1)",
    )


def load_oxts(oxts_dir: str | Path, progress: Callable[[int, int], None] | None = None) -> OxtsSeries:
    """Read a KITTI ``oxts`` folder (data/*.txt + timestamps.txt) into an OxtsSeries.

    ``progress(done, total)``, when given, is called every 500 files and at the end (for progress bars).
    """
    oxts_dir = Path(oxts_dir)
    data_dir = oxts_dir / "data"
    ids = list_frame_files(data_dir, "txt")
    stamps_path = oxts_dir / "timestamps.txt"
    stamps = read_timestamps(stamps_path)
    if stamps.size != len(ids):
        raise KittiFormatError(stamps_path, f"{stamps.size} timestamp lines but {len(ids)} data files in {data_dir}")
    values = np.empty((len(ids), 30), dtype=np.float64)
    for row, i in enumerate(ids):
        values[row] = read_oxts_file(data_dir / f"{i:010d}.txt")
        if progress is not None and (row + 1) % 500 == 0:
            progress(row + 1, len(ids))
    if progress is not None:
        progress(len(ids), len(ids))
    problems = [f"{stamps_path}: {p}" for p in check_timestamps(stamps)]
    for name in OXTS_INT_FIELDS:
        col = values[:, OXTS_FIELDS.index(name)]
        if not np.array_equal(col, np.round(col)):
            problems.append(f"{data_dir}: integer field '{name}' has non-integer values")
    return OxtsSeries(records=array_to_records(values), timestamps_ns=stamps, source=oxts_dir, problems=problems)


def format_oxts_line(values: np.ndarray) -> str:
    """30 values -> one KITTI OXTS line: shortest round-trip float64 text, the 5 integer fields as integers."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size != 30:
        raise ValueError(f"an OXTS record has 30 values, got {values.size}")
    if not np.isfinite(values).all():
        raise ValueError("OXTS values must be finite")
    parts = [repr(float(v)) for v in values[:25]]
    for name, v in zip(OXTS_INT_FIELDS, values[25:], strict=True):
        if v != round(v):
            raise ValueError(f"OXTS field '{name}' must be an integer, got {v!r}")
        parts.append(str(int(round(v))))
    return " ".join(parts)


def write_oxts_dir(oxts_dir: str | Path, records: np.ndarray, timestamps_ns: np.ndarray) -> None:
    """Write a KITTI ``oxts`` folder: data/NNNNNNNNNN.txt (one line each), timestamps.txt and dataformat.txt.

    Frame files of an earlier, longer series in the same folder are removed.
    """
    oxts_dir = Path(oxts_dir)
    values = records_to_array(records)
    stamps = np.asarray(timestamps_ns)
    if stamps.shape != (values.shape[0],):
        raise ValueError(f"{values.shape[0]} OXTS records but timestamps of shape {stamps.shape}")
    data_dir = oxts_dir / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    lines = [format_oxts_line(row) for row in values]  # validate everything before touching the folder
    with os.scandir(data_dir) as entries:  # frames of an earlier, longer series would corrupt this one
        stale = [
            e.path
            for e in entries
            if (m := _FRAME_NAME_RE.match(e.name)) and m.group(2) == "txt" and int(m.group(1)) >= len(lines)
        ]
    for path in stale:
        os.remove(path)
    for i, line in enumerate(lines):
        (data_dir / f"{i:010d}.txt").write_text(line + "\n")
    write_timestamps(oxts_dir / "timestamps.txt", stamps)
    (oxts_dir / "dataformat.txt").write_text(DATAFORMAT_TXT)
