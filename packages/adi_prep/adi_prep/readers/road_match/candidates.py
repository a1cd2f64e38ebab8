"""Candidate raw frames for each road frame, and their verification at full resolution (scan, pixels, NCC)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adi_prep.readers.errors import KittiFormatError
from adi_prep.readers.images import read_image
from adi_prep.readers.road_match.config import (
    NO_CALIB_REASON,
    SCAN_DIFFERS,
    SCAN_IDENTICAL,
    SCAN_UNKNOWN,
    MatchConfig,
)
from adi_prep.readers.road_match.fingerprints import compare_scans, file_digest, luma, ncc
from adi_prep.readers.road_match.raw_index import RawDate, RawIndex
from adi_prep.readers.road_match.road_side import RoadProbe, candidate_dates
from adi_prep.readers.velodyne import read_velodyne_bin


@dataclass(frozen=True)
class RawCandidate:
    """A raw frame to verify against a road frame."""

    drive: str
    frame: int
    image_path: str | None
    scan_path: str | None
    scan_identical: bool  # byte hash equal to the road scan's
    check_scan: bool  # compare the points (False: not needed, or nothing to compare)
    thumb_score: float  # fingerprint dot product (nan: found through the scan hash only)


@dataclass(frozen=True)
class VerifyTask:
    """One road frame and its raw candidates (picklable, for worker processes)."""

    split: str
    name: str
    image_path: str
    scan_path: str | None
    candidates: tuple[RawCandidate, ...]
    cfg: MatchConfig
    reason: str = ""  # why there are no candidates
    note: str = ""  # added to the evidence (e.g. no calibration file)
    scan_hash: str = ""  # the road scan's digest: an index hash claimed equal is checked against the bytes


@dataclass(frozen=True)
class Candidate:
    """A verified raw frame: scan evidence, full-resolution image evidence."""

    drive: str
    frame: int
    scan: str  # SCAN_IDENTICAL, SCAN_CLOSE, SCAN_UNKNOWN or SCAN_DIFFERS
    scan_detail: str
    ncc: float  # nan when the raw image is missing
    pixels_identical: bool
    thumb_score: float

    @property
    def label(self) -> str:
        """'<drive> <frame>'."""
        return f"{self.drive} {self.frame}"


def _top_thumbs(
    probes: Sequence[RoadProbe], fits: Sequence[tuple[list[str], str]], index: RawIndex, cfg: MatchConfig
) -> dict[int, list[tuple[int, float]]]:
    """Probe number -> its top_k (index row, fingerprint score), best first, among the rows of its fitting dates
    and image size (one matrix product per group of frames with the same dates and size)."""
    date_of_row = np.array([d.split("/", 1)[0] for d in index.drives], dtype=str)
    groups: dict[tuple[tuple[str, ...], tuple[int, int]], list[int]] = defaultdict(list)
    for i, (p, (names, _)) in enumerate(zip(probes, fits, strict=True)):
        if names:
            groups[(tuple(names), p.shape)].append(i)
    top: dict[int, list[tuple[int, float]]] = {}
    for (group_dates, shape), members in groups.items():
        rows = (
            np.flatnonzero(
                np.isin(date_of_row, group_dates) & (index.shapes[:, 0] == shape[0]) & (index.shapes[:, 1] == shape[1])
            )
            if len(index.drives)
            else np.zeros(0, np.int64)
        )
        if rows.size == 0:
            continue
        scores = np.stack([probes[i].thumb for i in members]) @ index.thumbs[rows].T  # (frames, rows)
        n_top = min(cfg.top_k, rows.size)
        for j, i in enumerate(members):
            best = np.argpartition(-scores[j], n_top - 1)[:n_top]
            best = best[np.argsort(-scores[j][best])]
            top[i] = [(int(rows[b]), float(scores[j][b])) for b in best]
    return top


def _frame_task(
    p: RoadProbe,
    fit: tuple[list[str], str],
    index: RawIndex,
    row_of: dict[tuple[str, int], int],
    thumb_hits: list[tuple[int, float]],
    cfg: MatchConfig,
) -> VerifyTask:
    """The verification task of one road frame: identical scans, same-size scans to compare, fingerprint hits."""
    names, why = fit
    if not names:
        reason = why if p.P2 is None else NO_CALIB_REASON + (f" ({why})" if why else "")
        return VerifyTask(p.split, p.name, p.image_path, p.scan_path, (), cfg, reason)
    in_dates = set(names)
    same_size = [k for k in index.scans_by_size.get(p.scan_size, []) if k[0].split("/", 1)[0] in in_dates]
    identical = [k for k in same_size if index.scan_hashes[k] == p.scan_hash] if p.scan_path else []
    found: dict[tuple[str, int], float] = {}
    for k in identical:
        found[k] = float("nan")
    if identical:  # nothing can outrank an identical scan but another one: verify those, show the best other
        others = [(r, s) for r, s in thumb_hits if (str(index.drives[r]), int(index.frames[r])) not in found]
        thumb_hits = others[:1]
    else:
        for k in same_size if p.scan_path else []:
            found[k] = float("nan")
    for r, s in thumb_hits:
        found[(str(index.drives[r]), int(index.frames[r]))] = s
    for k in identical:
        row = row_of.get(k)
        if row is not None:
            found[k] = float(index.thumbs[row] @ p.thumb)
    cands = []
    for (drive, frame), s in found.items():
        row = row_of.get((drive, frame))
        scan = index.scans.get((drive, frame))
        is_ident = (drive, frame) in identical
        cands.append(
            RawCandidate(
                drive,
                frame,
                None if row is None else str(index.paths[row]),
                None if scan is None else scan.path,
                is_ident,
                bool(p.scan_path) and scan is not None and not is_ident and not identical,
                s,
            )
        )
    reason = (
        ""
        if cands
        else (
            f"no raw image_02 frame of {p.shape[0]}x{p.shape[1]} on disk in the date "
            f"folder(s) searched ({', '.join(names)})"
        )
    )
    return VerifyTask(
        p.split,
        p.name,
        p.image_path,
        p.scan_path,
        tuple(cands),
        cfg,
        reason,
        why if p.P2 is None else "",
        p.scan_hash if p.scan_path else "",
    )


def select_candidates(
    probes: Sequence[RoadProbe], dates: Sequence[RawDate], index: RawIndex, cfg: MatchConfig
) -> list[VerifyTask]:
    """For every road frame: the raw frames with its scan's bytes, same-size scans to compare, and the top
    fingerprint matches, among the dates whose calibration fits (one matrix product per group of frames)."""
    row_of = index.row_of()
    fits = [candidate_dates(p, dates, cfg) for p in probes]
    top = _top_thumbs(probes, fits, index, cfg)
    return [_frame_task(p, fits[i], index, row_of, top.get(i, []), cfg) for i, p in enumerate(probes)]


def _bytes_still_identical(task: VerifyTask, c: RawCandidate) -> bool:
    """Whether the raw scan's bytes hash now to the road scan's digest (the index's hash may be of an older
    file: it is keyed by path, size and mtime, and a file can change with both restored)."""
    if c.scan_path is None or not task.scan_hash:
        return False
    try:
        return file_digest(c.scan_path) == task.scan_hash
    except OSError:
        return False


def _scan_evidence(task: VerifyTask, c: Any, road_scan: Any, road_tree: Any) -> tuple[str, str]:
    """(scan verdict, detail) of one candidate against the road frame's scan (``road_scan()`` reads it once)."""
    stale = ""
    if c.scan_identical:
        if _bytes_still_identical(task, c):
            return SCAN_IDENTICAL, "velodyne bytes identical"
        stale = "; the index's hash of this scan was stale: the file changed since it was indexed"
    if (c.check_scan or stale) and task.scan_path and c.scan_path is not None:
        try:
            scan, detail = compare_scans(road_scan(), read_velodyne_bin(c.scan_path), task.cfg, road_tree)
        except KittiFormatError as exc:
            return SCAN_UNKNOWN, f"raw scan unreadable: {exc}{stale}"
        return scan, detail + stale
    return SCAN_UNKNOWN, (
        "no road scan" if not task.scan_path else "no raw scan" if c.scan_path is None else "not compared"
    )


def _image_evidence(c: Any, road_img: np.ndarray, road_luma: np.ndarray) -> tuple[float, bool]:
    """(NCC of luma, identical pixels) of a candidate's image against the road frame's (NaN: not comparable)."""
    if c.image_path is None:
        return float("nan"), False
    try:
        raw_img = read_image(c.image_path)
    except KittiFormatError:
        return float("nan"), False
    if raw_img.shape != road_img.shape:
        return float("nan"), False
    same = bool(np.array_equal(raw_img, road_img))
    return (1.0 if same else ncc(road_luma, luma(raw_img))), same


def verify(task: VerifyTask) -> tuple[Candidate, ...]:
    """Compare the road frame with each candidate at full resolution: scan points, then image pixels and the NCC
    of luma over the whole image (luma: JPEG re-encoding blurs colour more than brightness).  Candidates found
    only through a same-size scan that turns out different are dropped."""
    if not task.candidates:
        return ()
    road_img = read_image(task.image_path)
    road_luma = luma(road_img)
    scans: list[np.ndarray] = []
    trees: list[Any] = []

    def road_scan() -> np.ndarray:  # read once per road frame, only if some candidate compares points
        if not scans:
            assert task.scan_path  # only asked for when the road frame has a scan
            scans.append(read_velodyne_bin(task.scan_path))
        return scans[0]

    def road_tree() -> Any:  # built once per road frame, only if some candidate needs it
        if not trees:
            from scipy.spatial import cKDTree

            trees.append(cKDTree(road_scan()[:, :3]))
        return trees[0]

    out = []
    for c in task.candidates:
        scan, detail = _scan_evidence(task, c, road_scan, road_tree)
        if scan == SCAN_DIFFERS and np.isnan(c.thumb_score):
            continue  # a same-size scan that is another scan, and not an image candidate either
        value, same = _image_evidence(c, road_img, road_luma)
        out.append(Candidate(c.drive, c.frame, scan, detail, value, same, c.thumb_score))
    return tuple(out)
