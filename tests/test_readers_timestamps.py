"""KITTI timestamp files: exact nanoseconds, round trips, and reports of irregular stamps."""

from __future__ import annotations

import calendar
from pathlib import Path

import numpy as np
import pytest
from adi_prep.readers.errors import KittiFormatError, KittiMissingError
from adi_prep.readers.timestamps import (
    check_timestamps,
    format_timestamp,
    parse_timestamp,
    read_timestamps,
    write_timestamps,
)

# First line of the real drive's oxts/timestamps.txt: '2011-09-26 13:02:25.964389445'.
# `date -u -d '2011-09-26 13:02:25' +%s` = 1317042145.
FIRST_OXTS_NS = 1317042145 * 10**9 + 964389445


def test_real_oxts_stamps_keep_nanoseconds(raw_sample_drive: Path) -> None:
    ns = read_timestamps(raw_sample_drive / "oxts" / "timestamps.txt")
    assert ns.dtype == np.int64 and ns.shape == (108,)
    assert int(ns[0]) == FIRST_OXTS_NS
    assert int(ns[0]) == calendar.timegm((2011, 9, 26, 13, 2, 25, 0, 0, 0)) * 10**9 + 964389445
    # last line: 2011-09-26 13:02:37.004854985
    assert int(ns[-1]) == (1317042145 + 12) * 10**9 + 4854985
    assert int(ns[1] - ns[0]) == 109958171  # 26.074347616 - 25.964389445


def test_real_velodyne_stamps(raw_sample_drive: Path) -> None:
    ns = read_timestamps(raw_sample_drive / "velodyne_points" / "timestamps_start.txt")
    assert int(ns[0]) == 1317042145 * 10**9 + 899635528  # 13:02:25.899635528
    assert check_timestamps(ns) == []


def test_parse_and_format_are_inverse() -> None:
    assert parse_timestamp("1970-01-01 00:00:00.000000001") == 1
    assert parse_timestamp("1970-01-02 00:00:01.5") == 86401 * 10**9 + 500_000_000  # short fraction padded
    assert parse_timestamp("2011-09-26 13:02:25") == 1317042145 * 10**9
    assert format_timestamp(FIRST_OXTS_NS) == "2011-09-26 13:02:25.964389445"
    rng = np.random.default_rng(0)
    for ns in rng.integers(0, 2**62, size=200):
        assert parse_timestamp(format_timestamp(int(ns))) == int(ns)


@pytest.mark.parametrize(
    "bad",
    [
        "2011-09-26 13:02",
        "2011-13-26 13:02:25.1",
        "2011-09-26 25:02:25.1",
        "2011-09-26 13:02:25.1234567890",
        "hello",
        "2011-02-30 00:00:00.0",
    ],
)
def test_bad_lines_raise_with_file_and_line(tmp_path: Path, bad: str) -> None:
    path = tmp_path / "timestamps.txt"
    path.write_text(f"2011-09-26 13:02:25.000000000\n{bad}\n")
    with pytest.raises(KittiFormatError) as err:
        read_timestamps(path)
    assert str(err.value).startswith(str(path)) and "line 2" in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(KittiMissingError, match="timestamps.txt"):
        read_timestamps(tmp_path / "timestamps.txt")


def test_write_read_round_trip_bit_exact(tmp_path: Path, raw_sample_drive: Path) -> None:
    src = raw_sample_drive / "oxts" / "timestamps.txt"
    ns = read_timestamps(src)
    write_timestamps(tmp_path / "t.txt", ns)
    assert (tmp_path / "t.txt").read_text() == src.read_text()  # the same bytes as KITTI's file
    rng = np.random.default_rng(1)
    values = np.sort(rng.integers(10**18, 2 * 10**18, size=1000))
    write_timestamps(tmp_path / "r.txt", values)
    np.testing.assert_array_equal(read_timestamps(tmp_path / "r.txt"), values)


def test_check_reports_repeats_backwards_and_holes() -> None:
    step = 10_000_000  # 100 Hz
    ns = np.arange(20, dtype=np.int64) * step
    ns[5] = ns[4]  # repeated at index 5
    ns[12] = ns[11] - 3_000_000  # backwards at index 12 (and a larger step forward at 13)
    ns[16:] += 520_000_000  # a 0.53 s hole before index 16
    problems = check_timestamps(ns)
    assert len(problems) == 3
    repeated, backwards, holes = problems
    assert "repeated" in repeated and "index 5" in repeated
    assert "backwards" in backwards and "index 12" in backwards and "0.003000 s" in backwards
    assert "hole" in holes and "index 16" in holes and "0.530000" in holes
    assert check_timestamps(np.arange(10, dtype=np.int64) * step) == []


def test_irregular_stamps_are_read_not_rejected(tmp_path: Path) -> None:
    lines = ["2011-09-26 13:02:25.100000000", "2011-09-26 13:02:25.100000000", "2011-09-26 13:02:25.050000000"]
    (tmp_path / "t.txt").write_text("\n".join(lines) + "\n")
    ns = read_timestamps(tmp_path / "t.txt")
    assert ns.size == 3 and len(check_timestamps(ns)) == 2
