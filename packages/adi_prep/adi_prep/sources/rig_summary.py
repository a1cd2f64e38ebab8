"""`adi-prep inspect` of a rig folder: what it holds and what `adi-prep rig` would use (sources.rig)."""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

import numpy as np

from adi_prep.readers.errors import InputFormatError

if TYPE_CHECKING:
    from adi_prep.sources.rig import RigSource


def _span(t_ns: np.ndarray) -> str:
    """'N over S s (R Hz)' of a series of stamps."""
    if len(t_ns) < 2:
        return f"{len(t_ns)}"
    s = (int(t_ns[-1]) - int(t_ns[0])) / 1e9
    return f"{len(t_ns)} over {s:.2f} s ({(len(t_ns) - 1) / s:.1f} Hz)" if s > 0 else f"{len(t_ns)}"


def _navigation_lines(src: RigSource) -> tuple[list[str], list[str]]:
    """The navigation files found and the pose sources they allow."""
    nav = src.navigation()
    lines, uses = [], []
    if "given" in nav.given:
        g = nav.given["given"]
        lines.append(f"  poses.txt: {_span(np.asarray(g.t_ns))} poses T_world<-imu")
        uses.append("given")
    if nav.imu_gnss is not None:
        r = nav.imu_gnss
        lines.append(f"  imu.csv: {_span(r.t_imu_ns)} samples; gnss.csv: {_span(r.t_fix_ns)} fixes")
        uses += ["filter", "smoother"]
    if not lines:
        lines.append("  no navigation files (poses.txt, imu.csv + gnss.csv): only the standard ADI (--adi standard)")
    return lines, uses


def describe_rig(src: RigSource) -> tuple[str, list[str]]:
    """A rig folder's summary text and the problems found (a fatal one is listed as the only problem)."""
    rig = src.rig
    lines = [f"rig folder {src.location}", f"  camera {rig.name}: {rig.width}x{rig.height}, "
             f"distortion {rig.distortion_model}{' (undistorted on reading)' if rig.distortion_model != 'none' else ''}"
             + (", rectification given (P_rect, R_rect)" if src.rectification is not None else "")]  # fmt: skip
    known = [k for k in ("T_cam_lidar", "T_lidar_imu", "T_cam_imu") if getattr(rig, k) is not None]
    lines.append(f"  extrinsics: {', '.join(known)}")
    try:
        frames = src.frames()
        nav_lines, uses = _navigation_lines(src)
        problems = src.problems() + src.navigation().problems
    except InputFormatError as exc:
        lines.append(f"  cannot be used: {exc}")
        return "\n".join(lines), [str(exc)]
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    suffixes = Counter(f.scan.rsplit(".", 1)[-1] for f in frames if f.scan is not None)
    p = src.pairing()
    lines.append(f"  scans: {_span(t)}; formats {dict(suffixes)}")
    lines.append(
        f"  images paired by time: {len({f.image for f in frames})} used, largest |dt| {p['pair_max_dt_ms']:.3f} ms, "
        f"mean {p['pair_mean_dt_ms']:.3f} ms (tolerance {p['pair_tolerance_ms']:g} ms)"
    )
    lines.append(f"  labels: {sum(f.label is not None for f in frames)} of {len(frames)} frames")
    lines += nav_lines
    lines.append(f"  pose sources: {', '.join(uses) if uses else 'none'}")
    lines += [f"  problem: {q}" for q in problems]
    return "\n".join(lines), problems
