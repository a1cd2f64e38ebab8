"""OXTS reader and writer: the real drive's values, each malformed-input case, bit-exact round trips."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from adi_prep.readers.errors import KittiFormatError, KittiMissingError
from adi_prep.readers.oxts import OXTS_FIELDS, load_oxts, read_oxts_file, write_oxts_dir
from adi_prep.readers.timestamps import read_timestamps


@pytest.fixture()
def oxts_copy(tmp_path: Path, raw_sample_drive: Path) -> Path:
    """A writable copy of the real drive's oxts folder."""
    dst = tmp_path / "oxts"
    shutil.copytree(raw_sample_drive / "oxts", dst)
    return dst


def test_field_names() -> None:
    assert len(OXTS_FIELDS) == 30 and len(set(OXTS_FIELDS)) == 30
    assert OXTS_FIELDS[:3] == ("lat", "lon", "alt") and OXTS_FIELDS[11:14] == ("ax", "ay", "az")
    assert OXTS_FIELDS[17:20] == ("wx", "wy", "wz") and OXTS_FIELDS[-5:] == (
        "navstat",
        "numsats",
        "posmode",
        "velmode",
        "orimode",
    )


def test_real_drive_values(raw_sample_drive: Path) -> None:
    s = load_oxts(raw_sample_drive / "oxts")
    assert len(s) == 108 and s.records.dtype.names == OXTS_FIELDS
    assert all(s.records.dtype[name] == np.float64 for name in OXTS_FIELDS)
    r0 = s.records[0]
    # numbers read off oxts/data/0000000000.txt
    assert r0["lat"] == 49.015003823272 and r0["lon"] == 8.4342971002335 and r0["alt"] == 116.43032836914
    assert r0["roll"] == 0.035752 and r0["pitch"] == 0.00903 and r0["yaw"] == -2.6087069803847
    assert r0["vn"] == -6.811441479104 and r0["az"] == 10.209865300506 and r0["au"] == 10.209117821189
    assert r0["wz"] == -0.017909034508194 and r0["pos_accuracy"] == 0.027658633371879
    assert (r0["navstat"], r0["numsats"], r0["posmode"], r0["velmode"], r0["orimode"]) == (4, 11, 6, 6, 6)
    assert s.timestamps_ns[0] == 1317042145 * 10**9 + 964389445
    assert s.source == raw_sample_drive / "oxts" and s.problems == []
    arr = s.array()
    assert arr.shape == (108, 30) and arr.dtype == np.float64
    np.testing.assert_array_equal(arr[:, 0], s.records["lat"])
    np.testing.assert_array_equal(arr[:, 29], s.records["orimode"])
    assert s["yaw"][0] == r0["yaw"]
    t = s.t_seconds()
    assert t[0] == 0.0 and t[-1] == pytest.approx(37.004854985 - 25.964389445, abs=1e-12)


def test_last_file_matches_its_text(raw_sample_drive: Path) -> None:
    path = raw_sample_drive / "oxts" / "data" / "0000000107.txt"
    expected = np.array([float(t) for t in path.read_text().split()])
    np.testing.assert_array_equal(load_oxts(raw_sample_drive / "oxts").array()[-1], expected)


def _rewrite_line(path: Path, fn) -> None:
    tokens = path.read_text().split()
    path.write_text(" ".join(fn(tokens)) + "\n")


def test_29_numbers(oxts_copy: Path) -> None:
    bad = oxts_copy / "data" / "0000000017.txt"
    _rewrite_line(bad, lambda t: t[:29])
    with pytest.raises(KittiFormatError) as err:
        load_oxts(oxts_copy)
    assert str(err.value).startswith(str(bad)) and "expected 30 numbers, found 29" in str(err.value)


def test_31_numbers(oxts_copy: Path) -> None:
    bad = oxts_copy / "data" / "0000000003.txt"
    _rewrite_line(bad, lambda t: t + ["1"])
    with pytest.raises(KittiFormatError, match="found 31"):
        read_oxts_file(bad)


@pytest.mark.parametrize("token", ["nan", "NaN", "inf", "-inf"])
def test_non_finite_value(oxts_copy: Path, token: str) -> None:
    bad = oxts_copy / "data" / "0000000040.txt"
    _rewrite_line(bad, lambda t: t[:7] + [token] + t[8:])  # field 8 = ve
    with pytest.raises(KittiFormatError) as err:
        load_oxts(oxts_copy)
    assert str(err.value).startswith(str(bad)) and "non-finite" in str(err.value) and "ve=" in str(err.value)


def test_not_a_number(oxts_copy: Path) -> None:
    bad = oxts_copy / "data" / "0000000002.txt"
    _rewrite_line(bad, lambda t: ["49.0x"] + t[1:])
    with pytest.raises(KittiFormatError, match="'lat' is not a number"):
        load_oxts(oxts_copy)


def test_two_lines(oxts_copy: Path) -> None:
    bad = oxts_copy / "data" / "0000000005.txt"
    bad.write_text(bad.read_text() * 2)
    with pytest.raises(KittiFormatError, match="found 2 non-empty lines"):
        load_oxts(oxts_copy)


def test_timestamp_count_mismatch(oxts_copy: Path) -> None:
    stamps = oxts_copy / "timestamps.txt"
    stamps.write_text("".join(stamps.read_text().splitlines(keepends=True)[:-1]))
    with pytest.raises(KittiFormatError) as err:
        load_oxts(oxts_copy)
    msg = str(err.value)
    assert msg.startswith(str(stamps)) and "107 timestamp lines but 108 data files" in msg


def test_frame_numbering_gap(oxts_copy: Path) -> None:
    (oxts_copy / "data" / "0000000050.txt").unlink()
    (oxts_copy / "data" / "0000000051.txt").unlink()
    with pytest.raises(KittiFormatError) as err:
        load_oxts(oxts_copy)
    msg = str(err.value)
    assert msg.startswith(str(oxts_copy / "data")) and "index 50, 51" in msg and "2 missing" in msg


def test_numbering_must_start_at_zero(oxts_copy: Path) -> None:
    (oxts_copy / "data" / "0000000000.txt").unlink()
    with pytest.raises(KittiFormatError, match="index 0 "):
        load_oxts(oxts_copy)


def test_missing_timestamps(oxts_copy: Path) -> None:
    (oxts_copy / "timestamps.txt").unlink()
    with pytest.raises(KittiMissingError, match="timestamps.txt"):
        load_oxts(oxts_copy)


def test_repeated_and_backwards_stamps_are_reported(oxts_copy: Path) -> None:
    stamps = oxts_copy / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    lines[10] = lines[9]  # repeated at index 10
    lines[20] = lines[18]  # backwards at index 20
    stamps.write_text("\n".join(lines) + "\n")
    s = load_oxts(oxts_copy)  # reading does not fail
    assert len(s) == 108
    text = " | ".join(s.problems)
    assert "repeated" in text and "index 10" in text and "backwards at index 20" in text
    assert all(p.startswith(str(stamps)) for p in s.problems)


def test_write_round_trip_of_the_real_drive(tmp_path: Path, raw_sample_drive: Path) -> None:
    src = load_oxts(raw_sample_drive / "oxts")
    write_oxts_dir(tmp_path / "oxts", src.records, src.timestamps_ns)
    back = load_oxts(tmp_path / "oxts")
    assert back.records.tobytes() == src.records.tobytes()
    np.testing.assert_array_equal(back.timestamps_ns, src.timestamps_ns)
    names = sorted(p.name for p in (tmp_path / "oxts" / "data").iterdir())
    assert names[0] == "0000000000.txt" and names[-1] == "0000000107.txt" and len(names) == 108
    # KITTI's text: one line, the integer fields as integers; the same numbers as the original file
    text = (tmp_path / "oxts" / "data" / "0000000000.txt").read_text()
    assert text.count("\n") == 1 and text.endswith(" 4 11 6 6 6\n")
    orig = (raw_sample_drive / "oxts" / "data" / "0000000000.txt").read_text().split()
    assert [float(t) for t in text.split()] == [float(t) for t in orig]
    fmt = (tmp_path / "oxts" / "dataformat.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in fmt] == list(OXTS_FIELDS)
    np.testing.assert_array_equal(read_timestamps(tmp_path / "oxts" / "timestamps.txt"), src.timestamps_ns)


def test_write_round_trip_random_float64(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    values = rng.normal(size=(7, 30)) * np.logspace(-12, 6, 30)
    values[:, 25:] = rng.integers(0, 12, size=(7, 5))
    stamps = np.cumsum(rng.integers(1, 20_000_000, size=7)) + 1_300_000_000 * 10**9
    write_oxts_dir(tmp_path / "o", values, stamps)
    back = load_oxts(tmp_path / "o")
    assert back.array().tobytes() == values.tobytes()
    np.testing.assert_array_equal(back.timestamps_ns, stamps)


def test_writer_refuses_bad_records(tmp_path: Path) -> None:
    values = np.zeros((2, 30))
    values[1, 26] = 10.5  # numsats must be an integer
    with pytest.raises(ValueError, match="numsats"):
        write_oxts_dir(tmp_path / "a", values, np.array([1, 2]))
    values[1, 26] = 10
    values[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_oxts_dir(tmp_path / "b", values, np.array([1, 2]))
    with pytest.raises(ValueError, match="timestamps"):
        write_oxts_dir(tmp_path / "c", np.zeros((2, 30)), np.array([1, 2, 3]))


def test_progress_callback(raw_sample_drive: Path) -> None:
    calls: list[tuple[int, int]] = []
    load_oxts(raw_sample_drive / "oxts", progress=lambda done, total: calls.append((done, total)))
    assert calls == [(108, 108)]


def test_rewriting_a_shorter_series_leaves_no_stale_frames(tmp_path: Path, raw_sample_drive: Path) -> None:
    src = load_oxts(raw_sample_drive / "oxts")
    write_oxts_dir(tmp_path / "oxts", src.records, src.timestamps_ns)
    write_oxts_dir(tmp_path / "oxts", src.records[:10], src.timestamps_ns[:10])
    back = load_oxts(tmp_path / "oxts")
    assert len(back) == 10 and back.records.tobytes() == src.records[:10].tobytes()
