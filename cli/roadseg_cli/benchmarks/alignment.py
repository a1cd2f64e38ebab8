"""`make bench` section: the label-free alignment check on the shared real drive 2011_09_26_0052.

Every pose source the project offers (filter and smoother, 21 and 15 states) against the drive's raw OXTS, K = 1
and 2, per speed class (docs/alignment.md). Needs ``../shared/kitti_raw_0052.tar.xz`` (or $ROADSEG_SHARED);
without it the section says so and is skipped.
"""

from __future__ import annotations

import os
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ARCHIVE = "kitti_raw_0052.tar.xz"
DRIVE = Path("kitti_raw_0052") / "2011_09_26" / "2011_09_26_drive_0052_sync"


def shared_folder() -> Path:
    """$ROADSEG_SHARED, else the shared/ folder beside the repository."""
    env = os.environ.get("ROADSEG_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[3].parent / "shared"


def bench_alignment(quick: bool) -> dict[str, Any]:
    """Ratios to raw OXTS of every source on the real drive (quick: K = 2 and the default smoother only)."""
    from adi_prep.geometry.alignment import AlignmentConfig
    from adi_prep.geometry.drive_alignment import DriveCheck, check_drive
    from adi_prep.navigation.ins_gnss import NavConfig
    from adi_prep.readers.raw import RawDrive

    archive = shared_folder() / ARCHIVE
    if not archive.is_file():
        return {"skipped": f"{archive} not found"}
    auto, plain = NavConfig(), NavConfig(filter_states="15")
    sources: tuple = (("smoother", "smoother", auto),)
    if not quick:
        sources += (("filter", "filter", auto), ("smoother-15", "smoother", plain), ("filter-15", "filter", plain))
    with tempfile.TemporaryDirectory() as tmp:
        with tarfile.open(archive) as tar:
            tar.extractall(tmp, filter="data")
        t0 = time.perf_counter()
        lags = (2,) if quick else (1, 2)
        rep, _ = check_drive(
            RawDrive(Path(tmp) / DRIVE), DriveCheck(sources=sources, config=AlignmentConfig(lags=lags))
        )
        seconds = time.perf_counter() - t0
    summary = {
        name: {str(k): {c: s.as_dict() for c, s in by.items()} for k, by in per.items()}
        for name, per in rep.summary.items()
    }
    return {"drive": str(DRIVE), "seconds": seconds, "summary": summary, "problems": rep.problems}


def markdown_lines(res: dict[str, Any] | None) -> list[str]:
    """The section's table: each source's mean-residual ratio to raw OXTS per lag and speed class."""
    if not res:
        return []
    if "skipped" in res:
        return ["", f"Scan alignment on real 2011_09_26_0052: skipped ({res['skipped']})"]
    lines = [
        "",
        f"Scan alignment on real 2011_09_26_0052 (ratio to raw OXTS, lower is better; {res['seconds']:.0f} s):",
        "",
        "| source | K | all | moving | slow | standstill |",
        "|---|---|---|---|---|---|",
    ]
    for name, per in res["summary"].items():
        if name == "oxts":
            continue
        for k, by in per.items():
            cells = " | ".join(
                f"{by[c]['ratio']:.3f} [{by[c]['low']:.2f}, {by[c]['high']:.2f}]" if c in by else "-"
                for c in ("all", "moving", "slow", "standstill")
            )
            lines.append(f"| {name} | {k} | {cells} |")
    return lines
