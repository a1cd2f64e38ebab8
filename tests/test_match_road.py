"""`adi-prep match-road`: recovering the road-to-raw mapping of a synthetic road set (whose true mapping is known)
under re-encoding, decoys and missing drives, on the real road sample files, and through the command line."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from adi_prep.readers.calib import read_calib_file, write_calib_file
from adi_prep.readers.road import read_road_mapping
from adi_prep.readers.road_match import (
    AMBIGUOUS,
    MATCHED,
    NO_CALIB_REASON,
    SCAN_CLOSE,
    SCAN_IDENTICAL,
    SCAN_UNKNOWN,
    UNMATCHED,
    Candidate,
    MatchConfig,
    decide,
    match_road,
    write_match_file,
)
from adi_prep.readers.velodyne import read_velodyne_bin, write_velodyne_bin
from adi_prep.synth.road_set import RoadSetConfig, synth_road_set
from click.testing import CliRunner
from roadseg_cli.adi_prep_main import main

DATE = "2011_09_26"
DRIVES = {
    "um": f"{DATE}/{DATE}_drive_9101_sync",
    "umm": f"{DATE}/{DATE}_drive_9102_sync",
    "uu": f"{DATE}/{DATE}_drive_9103_sync",
}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A small synthetic road set: 3 categories x (3 training + 2 testing) frames, drives of 11 frames."""
    root = tmp_path_factory.mktemp("match_road")
    synth_road_set(root, RoadSetConfig(train_frames=3, test_frames=2, stride=2, seed=3, size="small"))
    return root


@pytest.fixture(scope="module")
def truth(world: Path) -> dict:
    return read_road_mapping(world / "data_road" / "road_mapping.txt")


def _raw_view(world: Path, dest: Path, drop: tuple[str, ...] = ()) -> Path:
    """A raw root of symbolic links to the world's calibration and drives, without the drives in ``drop``."""
    date = dest / DATE
    date.mkdir(parents=True)
    for p in (world / DATE).iterdir():
        if p.name.endswith(".txt") or (p.name.endswith("_sync") and f"{DATE}/{p.name}" not in drop):
            (date / p.name).symlink_to(p)
    return dest


def _road_copy(world: Path, dest: Path, scans: bool = True) -> Path:
    road = dest / "data_road"
    shutil.copytree(world / "data_road", road)
    if not scans:
        for split in ("training", "testing"):
            shutil.rmtree(road / split / "velodyne")
    return road


def _run(road: Path, raw: Path, **kw) -> dict:
    report = match_road(road, raw, **kw)
    return {(m.split, m.name): m for m in report.matches}


def _jpeg70(img: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _perturb_road(road: Path, scans: bool) -> None:
    """Images: JPEG 70 saved back as PNG / re-saved PNG / +5 levels, in turn; scans: float noise of 1e-5 m."""
    rng = np.random.default_rng(7)
    for i, path in enumerate(sorted(road.glob("*/image_2/*.png"))):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if i % 3 == 0:
            img = _jpeg70(img)
        elif i % 3 == 2:
            img = np.clip(img.astype(np.int16) + 5, 0, 255).astype(np.uint8)
        cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if scans:
        for path in sorted(road.glob("*/velodyne/*.bin")):
            pts = read_velodyne_bin(path)
            pts[:, :3] += rng.normal(0.0, 1e-5, size=(len(pts), 3)).astype(np.float32)
            write_velodyne_bin(path, pts)


def _assert_no_wrong_match(found: dict, truth: dict) -> None:
    """Every matched frame is matched to its true raw frame; every ambiguous one lists it among its candidates."""
    for key, m in found.items():
        if m.verdict == MATCHED:
            assert (m.drive, m.frame) == truth[key], f"{key}: confident wrong match {m.comment()}"
        elif m.verdict == AMBIGUOUS:
            assert truth[key] in {(c.drive, c.frame) for c in m.candidates}, m.comment()


def test_recovers_the_true_mapping_exactly(world: Path, truth: dict, tmp_path: Path):
    """Unchanged road set: every frame matched through identical scan bytes; the written file reads back as the
    synthetic set's own mapping, with an evidence comment per frame and the summary last (2 workers)."""
    report = match_road(world / "data_road", world, workers=2)
    assert report.counts() == {MATCHED: 15, AMBIGUOUS: 0, UNMATCHED: 0}
    assert {(s, n): (d, i) for s, n, d, i in report.entries()} == truth
    assert all("velodyne bytes identical" in m.evidence and m.score == 1.0 for m in report.matches)
    out = tmp_path / "mapping.txt"
    write_match_file(out, report)
    assert read_road_mapping(out) == truth
    lines = out.read_text().splitlines()
    assert lines[-1] == "# summary: 15 road frames: 15 matched, 0 ambiguous, 0 unmatched"
    assert "# training um_000001: matched (score 1.0000): velodyne bytes identical; image pixels identical" in (
        "\n".join(lines)
    )


@pytest.mark.parametrize("scans", [True, False], ids=["with-scans", "images-only"])
def test_recovers_the_mapping_after_re_encoding(world: Path, truth: dict, tmp_path: Path, scans: bool):
    """Road images re-encoded (JPEG 70 -> PNG, re-saved PNG, +5 levels) and scans rewritten with 1e-5 m noise (in
    a separate --velodyne-root), or no road scans at all: the mapping is still recovered exactly."""
    road = _road_copy(world, tmp_path, scans)
    _perturb_road(road, scans)
    velodyne_root = None
    if scans:  # the scans in a folder of their own, as data_road_velodyne is distributed
        velodyne_root = tmp_path / "velodyne_elsewhere"
        for split in ("training", "testing"):
            (velodyne_root / split).mkdir(parents=True)
            shutil.move(road / split / "velodyne", velodyne_root / split / "velodyne")
    found = _run(road, world, velodyne_root=velodyne_root)
    assert {k: (m.drive, m.frame) for k, m in found.items() if m.verdict == MATCHED} == truth, [
        m.comment() for m in found.values() if m.verdict != MATCHED
    ]
    if scans:
        assert all(m.candidates[0].scan == SCAN_CLOSE for m in found.values())
    jpeg = found[("testing", "um_000000")]  # first image in sorted order: the JPEG one
    assert 0.98 <= jpeg.score < 0.9999


def _shifted_decoy(world: Path, raw: Path, altered: set[int]) -> Path:
    """Drive 9104 = drive 9101 one frame later (frame j = 9101's j + 1), frames ``altered`` with +5 levels and
    1e-5 m scan noise, the rest byte copies."""
    src = world / DRIVES["um"]
    dst = raw / DATE / f"{DATE}_drive_9104_sync"
    rng = np.random.default_rng(3)
    for sub, ext in (("image_02/data", "png"), ("velodyne_points/data", "bin")):
        (dst / sub).mkdir(parents=True)
        for f in sorted((src / sub).glob(f"*.{ext}"))[1:]:
            j = int(f.stem) - 1
            out = dst / sub / f"{j:010d}.{ext}"
            if j not in altered:
                shutil.copyfile(f, out)
            elif ext == "png":
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                cv2.imwrite(str(out), np.clip(img.astype(np.int16) + 5, 0, 255).astype(np.uint8))
            else:
                pts = read_velodyne_bin(f)
                pts[:, :3] += rng.normal(0.0, 1e-5, size=(len(pts), 3)).astype(np.float32)
                write_velodyne_bin(out, pts)
    return dst


def _other_date_copy(world: Path, raw: Path) -> None:
    """A byte copy of drive 9102 under a date folder whose P_rect_02 differs (calibration must rule it out)."""
    date = raw / "2011_09_28"
    date.mkdir()
    for p in (world / DATE).glob("calib_*.txt"):
        shutil.copyfile(p, date / p.name)
    cam = read_calib_file(date / "calib_cam_to_cam.txt")
    cam["P_rect_02"] = cam["P_rect_02"] * np.array([1.01] + [1.0] * 11)
    write_calib_file(date / "calib_cam_to_cam.txt", cam)
    shutil.copytree(world / DRIVES["umm"], date / "2011_09_28_drive_9102_sync")


def test_decoys_give_no_confident_wrong_match(world: Path, truth: dict, tmp_path: Path):
    """A copy of the um drive shifted by one frame (some frames altered) and a copy of the umm drive under another
    calibration: identical copies make frames ambiguous, altered ones lose on the scan bytes, the other date is
    never a candidate; with perturbed road frames nothing is matched wrongly either."""
    raw = _raw_view(world, tmp_path / "raw")
    um_index = {name: i for (s, name), (d, i) in truth.items() if name.startswith("um_") and s == "training"}
    altered = {um_index["um_000000"] - 1, um_index["um_000002"] - 1}  # decoy frames equal to those road frames
    _shifted_decoy(world, raw, altered)
    _other_date_copy(world, raw)
    found = _run(world / "data_road", raw)
    _assert_no_wrong_match(found, truth)
    assert found[("training", "um_000000")].verdict == MATCHED
    assert found[("training", "um_000002")].verdict == MATCHED
    twin = found[("training", "um_000001")]  # the decoy holds a byte copy of its raw frame
    assert twin.verdict == AMBIGUOUS and "too close" in twin.evidence
    assert {(c.drive, c.frame) for c in twin.candidates} == {
        truth[("training", "um_000001")],
        (f"{DATE}/{DATE}_drive_9104_sync", truth[("training", "um_000001")][1] - 1),
    }
    assert all(found[k].verdict == MATCHED for k in truth if k[1].startswith("umm_") or k[1].startswith("uu_"))

    road = _road_copy(world, tmp_path / "perturbed")
    _perturb_road(road, scans=True)
    found = _run(road, raw)
    _assert_no_wrong_match(found, truth)
    assert all(found[k].verdict != MATCHED for k in truth if k[1].startswith("um_"))  # decoy equally close


@pytest.mark.parametrize("scans", [True, False], ids=["with-scans", "images-only"])
def test_missing_raw_drive_is_unmatched(world: Path, truth: dict, tmp_path: Path, scans: bool):
    """The uu drive deleted from the raw root: its road frames are reported unmatched (never guessed) and get no
    mapping line; the others are still matched."""
    raw = _raw_view(world, tmp_path / "raw", drop=(DRIVES["uu"],))
    road = world / "data_road" if scans else _road_copy(world, tmp_path, scans=False)
    report = match_road(road, raw)
    found = {(m.split, m.name): m for m in report.matches}
    for key, m in found.items():
        if key[1].startswith("uu_"):
            assert m.verdict == UNMATCHED and "not on disk" in m.evidence, m.comment()
        else:
            assert m.verdict == MATCHED and (m.drive, m.frame) == truth[key]
    assert report.counts() == {MATCHED: 10, AMBIGUOUS: 0, UNMATCHED: 5}
    out = tmp_path / "mapping.txt"
    write_match_file(out, report)
    assert read_road_mapping(out) == {k: v for k, v in truth.items() if not k[1].startswith("uu_")}
    assert "# training uu_000000: unmatched: " in out.read_text()


def test_real_road_samples_read_and_unmatched(road_sample_root: Path, kitti_samples: Path, world: Path):
    """The real data_road samples (375x1242, 2011_09_26 calibration; training um_000001 has no calib file) against
    the synthetic raw root (small images, scaled P_rect_02) and against the real raw sample (its calibration
    matches but it holds no image_02 frames): every frame unmatched, with the reason."""
    found = _run(road_sample_root, world)
    assert set(found) == {("training", "um_000000"), ("training", "um_000001"), ("testing", "um_000000")}
    assert all(m.verdict == UNMATCHED for m in found.values())
    assert found[("training", "um_000000")].evidence == NO_CALIB_REASON
    assert found[("testing", "um_000000")].evidence == NO_CALIB_REASON
    assert "no calibration file" in found[("training", "um_000001")].evidence
    found = _run(road_sample_root, kitti_samples / "raw")
    assert all(
        m.verdict == UNMATCHED and "no raw image_02 frame of 375x1242" in m.evidence and DATE in m.evidence
        for m in found.values()
    )


def test_cli_writes_a_mapping_that_road_accepts(world: Path, truth: dict, tmp_path: Path):
    """The command writes the mapping (read_road_mapping = the truth) and its cache beside it, has a clear --help,
    and bad input gives a one-line error naming the file instead of a traceback."""
    runner = CliRunner()
    out = tmp_path / "mapping.txt"
    result = runner.invoke(
        main,
        [
            "match-road",
            "--road-root",
            str(world / "data_road"),
            "--raw-root",
            str(world),
            "--out",
            str(out),
            "--workers",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert read_road_mapping(out) == truth
    assert "summary: 15 road frames: 15 matched, 0 ambiguous, 0 unmatched" in result.output
    assert (tmp_path / "mapping.txt.index.npz").is_file()

    help_text = runner.invoke(main, ["match-road", "--help"]).output
    for opt in ("--road-root", "--velodyne-root", "--raw-root", "--out", "--workers", "--index-cache", "--min-score"):
        assert opt in help_text
    assert "ambiguous" in help_text and "unmatched" in help_text

    missing = tmp_path / "no_such_data_road"
    result = runner.invoke(
        main, ["match-road", "--road-root", str(missing), "--raw-root", str(world), "--out", str(out)]
    )
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)
    assert f"Error: {missing}: road benchmark folder not found" in result.output
    result = runner.invoke(
        main,
        [
            "match-road",
            "--road-root",
            str(world / "data_road"),
            "--raw-root",
            str(tmp_path / "no_raw"),
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 1 and "no_raw: raw root folder not found" in result.output
    road = _road_copy(world, tmp_path / "bad")
    bad_calib = road / "training" / "calib" / "um_000001.txt"
    bad_calib.write_text("P2: 1 2 3\n")
    result = runner.invoke(main, ["match-road", "--road-root", str(road), "--raw-root", str(world), "--out", str(out)])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit)
    assert f"Error: {bad_calib}: missing calibration key" in result.output


def test_index_cache_is_reused(world: Path, truth: dict, tmp_path: Path):
    """A second run takes every fingerprint and scan hash from the cache file; a raw image whose mtime changed is
    fingerprinted again; an unreadable cache file is rebuilt, with a note."""
    cache = tmp_path / "index.npz"
    raw = tmp_path / "raw"
    shutil.copytree(world / DATE, raw / DATE)
    first = match_road(world / "data_road", raw, cache_path=cache)
    assert cache.is_file() and first.index.images == 33 and first.index.images_cached == 0
    assert first.index.scans_hashed > 0 and first.index.scans_hash_cached == 0
    stamp = cache.stat().st_mtime_ns
    second = match_road(world / "data_road", raw, cache_path=cache)
    assert second.index.images_cached == 33 and second.index.scans_hash_cached == second.index.scans_hashed
    assert cache.stat().st_mtime_ns == stamp  # nothing new: not rewritten
    assert {(s, n): (d, i) for s, n, d, i in second.entries()} == truth
    img = raw / DRIVES["um"] / "image_02" / "data" / "0000000004.png"
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = match_road(world / "data_road", raw, cache_path=cache)
    assert third.index.images_cached == 32
    cache.write_bytes(cache.read_bytes()[:1000])  # truncated
    fourth = match_road(world / "data_road", raw, cache_path=cache)
    assert fourth.index.images_cached == 0 and "unreadable index cache" in fourth.cache_note
    assert {(s, n): (d, i) for s, n, d, i in fourth.entries()} == truth


def _cand(frame: int, scan: str = SCAN_UNKNOWN, ncc: float = 0.99, same: bool = False) -> Candidate:
    return Candidate("d/x_sync", frame, scan, scan, ncc, same, 0.9)


def test_decision_rules():
    """Scan evidence outranks image evidence; residuals 1 - NCC too close (identical pixels included) are
    ambiguous; NCC below min score is unmatched; scan and image disagreeing is ambiguous, not matched."""
    cfg = MatchConfig()
    assert decide("training", "um_000000", [_cand(1, SCAN_IDENTICAL), _cand(2, ncc=0.9999)], cfg).frame == 1
    assert decide("training", "um_000000", [_cand(1, ncc=1.0, same=True), _cand(2, ncc=0.999)], cfg).frame == 1
    assert (
        decide("training", "um_000000", [_cand(1, ncc=1.0, same=True), _cand(2, ncc=0.99999)], cfg).verdict == AMBIGUOUS
    )  # e.g. a decoy brightened by a few levels: NCC cannot tell
    assert decide("training", "um_000000", [_cand(1, ncc=0.997), _cand(2, ncc=0.95)], cfg).verdict == MATCHED
    assert decide("training", "um_000000", [_cand(1, ncc=0.997), _cand(2, ncc=0.995)], cfg).verdict == AMBIGUOUS
    assert decide("training", "um_000000", [_cand(1, ncc=0.97)], cfg).verdict == UNMATCHED
    assert decide("training", "um_000000", [_cand(1, SCAN_CLOSE, ncc=0.5)], cfg).verdict == AMBIGUOUS
    assert (
        decide("training", "um_000000", [_cand(1, SCAN_CLOSE), _cand(2, SCAN_CLOSE, ncc=0.9901)], cfg).verdict
        == AMBIGUOUS
    )
    assert decide("training", "um_000000", [], cfg, "why").evidence == "why"
