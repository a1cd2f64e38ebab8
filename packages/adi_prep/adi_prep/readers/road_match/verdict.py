"""The verdict for one road frame from its verified candidates: matched, ambiguous or unmatched."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from adi_prep.readers.road_match.candidates import Candidate
from adi_prep.readers.road_match.config import (
    AMBIGUOUS,
    MATCHED,
    SCAN_CLOSE,
    SCAN_DIFFERS,
    SCAN_IDENTICAL,
    SCAN_TIER,
    SCAN_UNKNOWN,
    UNMATCHED,
    MatchConfig,
)


@dataclass(frozen=True)
class FrameMatch:
    """The verdict for one road frame, with its evidence."""

    split: str
    name: str
    verdict: str  # MATCHED, AMBIGUOUS or UNMATCHED
    drive: str | None  # set when matched
    frame: int | None
    score: float | None  # image NCC of the match (None without a raw image)
    evidence: str  # one line
    candidates: tuple[Candidate, ...] = ()

    def comment(self) -> str:
        """The mapping file's comment line for this frame (without the leading '# ')."""
        if self.verdict == MATCHED:
            return f"{self.split} {self.name}: matched ({_fmt_score(self.score)}): {self.evidence}"
        return f"{self.split} {self.name}: {self.verdict}: {self.evidence}"


def _fmt_score(score: float | None) -> str:
    return "score n/a" if score is None else f"score {score:.4f}"


def _rank(c: Candidate) -> tuple[int, float]:
    # identical pixels are NCC 1 and rank no higher: a decoy may equal a re-encoded road image better than its source
    return (SCAN_TIER[c.scan], -1.0 if np.isnan(c.ncc) else c.ncc)


def _image_text(c: Candidate) -> str:
    if c.pixels_identical:
        return "image pixels identical"
    return "no raw image" if np.isnan(c.ncc) else f"image NCC {c.ncc:.4f}"


def _short(c: Candidate) -> str:
    scan = {
        SCAN_IDENTICAL: "velodyne identical",
        SCAN_CLOSE: "velodyne close",
        SCAN_DIFFERS: "velodyne differs",
        SCAN_UNKNOWN: "",
    }[c.scan]
    return f"{c.label} ({', '.join(x for x in (scan, _image_text(c)) if x)})"


def too_close(best: Candidate, other: Candidate, cfg: MatchConfig) -> bool:
    """Whether ``other`` is indistinguishable from ``best``: same scan level, and residual 1 - NCC below
    ambiguity_ratio * best's + ambiguity_margin (or no image to tell them apart)."""
    if SCAN_TIER[best.scan] != SCAN_TIER[other.scan]:
        return False
    if np.isnan(best.ncc) or np.isnan(other.ncc):
        return True
    return (1.0 - other.ncc) < cfg.ambiguity_ratio * (1.0 - best.ncc) + cfg.ambiguity_margin


def decide(
    split: str, name: str, candidates: Sequence[Candidate], cfg: MatchConfig, reason: str = "", note: str = ""
) -> FrameMatch:
    """The verdict from verified candidates: the best by (scan level, NCC) if it passes and is
    clearly ahead of the runner-up; otherwise ambiguous or unmatched with the reason (``note`` is appended)."""
    m = _decide(split, name, candidates, cfg, reason)
    return (
        m
        if not note
        else FrameMatch(m.split, m.name, m.verdict, m.drive, m.frame, m.score, f"{m.evidence}; {note}", m.candidates)
    )


def _ambiguous(split: str, name: str, why: str, candidates: Sequence[Candidate]) -> FrameMatch:
    """An AMBIGUOUS verdict with its reason and the candidates it weighed."""
    return FrameMatch(split, name, AMBIGUOUS, None, None, None, why, tuple(candidates))


def _decide(split: str, name: str, candidates: Sequence[Candidate], cfg: MatchConfig, reason: str) -> FrameMatch:
    def unmatched(why: str) -> FrameMatch:
        return FrameMatch(split, name, UNMATCHED, None, None, None, why, tuple(candidates))

    if not candidates:
        return unmatched(reason or "no raw candidate")
    strong = (SCAN_IDENTICAL, SCAN_CLOSE)
    accepted = sorted(
        (
            c
            for c in candidates
            if c.scan in strong or (c.scan == SCAN_UNKNOWN and (c.pixels_identical or c.ncc >= cfg.min_score))
        ),
        key=_rank,
        reverse=True,
    )
    if not accepted:
        with_img = [c for c in candidates if not np.isnan(c.ncc)]
        if not with_img:
            return unmatched("no raw candidate with an image or an agreeing scan")
        b = max(with_img, key=lambda c: c.ncc)
        if b.pixels_identical and b.scan == SCAN_DIFFERS:  # the same image file: its drive is on disk
            return _ambiguous(
                split,
                name,
                f"scan and image disagree: {b.label} has image pixels identical but its velodyne scan differs "
                f"({b.scan_detail}); one of the two scans was changed",
                candidates,
            )
        why = [f"NCC {b.ncc:.4f}" + (f" < min score {cfg.min_score:g}" if b.ncc < cfg.min_score else "")]
        if b.scan == SCAN_DIFFERS:
            why.append(f"its velodyne scan differs ({b.scan_detail})")
        return unmatched(
            f"best image candidate {b.label} has {' and '.join(why)}; its raw drive is probably not on disk"
        )
    best = accepted[0]
    if best.scan in strong and not best.pixels_identical and not np.isnan(best.ncc) and best.ncc < cfg.min_score:
        return _ambiguous(
            split,
            name,
            f"scan and image disagree: {best.label} has {best.scan_detail} but image NCC "
            f"{best.ncc:.4f} < min score {cfg.min_score:g}",
            accepted,
        )
    # rivals among every candidate the scans do not rule out, also those below min score: a runner-up close to the
    # best makes the best unsafe even when it alone passes
    rivals = [
        c
        for c in sorted(candidates, key=_rank, reverse=True)
        if c is not best and c.scan != SCAN_DIFFERS and too_close(best, c, cfg)
    ]
    if rivals:
        shown = [best, *rivals][:5]
        more = len(rivals) + 1 - len(shown)
        return FrameMatch(
            split,
            name,
            AMBIGUOUS,
            None,
            None,
            None,
            f"{len(rivals) + 1} candidates too close to tell apart: "
            + ", ".join(_short(c) for c in shown)
            + (f" and {more} more" if more > 0 else ""),
            tuple(accepted),
        )
    parts = [best.scan_detail if best.scan in strong else "", _image_text(best)]
    runner = next((c for c in sorted(candidates, key=_rank, reverse=True) if c is not best), None)
    if runner is not None:
        parts.append(f"runner-up {_short(runner)}")
    score = None if np.isnan(best.ncc) else best.ncc
    return FrameMatch(
        split, name, MATCHED, best.drive, best.frame, score, "; ".join(p for p in parts if p), tuple(accepted)
    )
