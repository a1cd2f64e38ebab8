"""Which raw drive and frame each KITTI road-benchmark frame was taken from (for ``adi-prep road --mapping``).

Nobody publishes the road-to-raw mapping, so it is recovered from the files themselves, strongest evidence first:

1. the Velodyne scan: identical bytes (a hash over raw scans of the same byte size), else the same points after
   float re-encoding (same count and max abs difference < ``scan_tol_m`` in file order, else nearest-neighbour
   distances with a k-d tree on a sample of points);
2. the image: a fingerprint index over the raw image_02 frames (a 16 x 48 grey thumbnail, zero mean, unit norm,
   searched by dot product), then normalised cross-correlation (NCC) over the whole image at full resolution for
   the top candidates;
3. the calibration as a filter: only date folders whose P_rect_02 and velodyne -> camera transform equal the road
   frame's P2 and Tr_velo_to_cam (to a tolerance), and whose images have the road image's size, are searched.

Every frame gets a verdict: ``matched`` (best candidate clearly ahead), ``ambiguous`` (the two best verified
candidates are too close to tell apart, or the scan and the image disagree) or ``unmatched`` (nothing on disk
passes: its raw drive is missing).  A match is never a guess: without scan agreement the image NCC must reach
``min_score`` and beat the runner-up's by a margin.

The index of raw fingerprints and scan hashes can be cached in an ``.npz`` file keyed by file path, byte size and
modification time, so that a second run reads only what changed.  Pure functions and dataclasses; the command
line (``adi-prep match-road``) adds progress bars and error messages.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import re
import time
import zipfile
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from adi_prep.readers.calib import RAW_CALIB_FILES, load_raw_calib
from adi_prep.readers.errors import KittiFormatError, KittiMissingError
from adi_prep.readers.images import read_image
from adi_prep.readers.raw import RawDrive, list_drives
from adi_prep.readers.road import SPLITS, RoadDataset, RoadFrame, write_road_mapping
from adi_prep.readers.velodyne import read_velodyne_bin

THUMB_SHAPE = (16, 48)  # (h, w) of the grey fingerprint thumbnail
INDEX_VERSION = 1  # bump when the fingerprint changes: older cache files are then ignored
_FRAME_FILE_RE = re.compile(r"^(\d{10})\.(png|bin)$")

# Scan evidence levels, strongest first.
SCAN_IDENTICAL = "identical"  # same bytes
SCAN_CLOSE = "close"  # same points within scan_tol_m (float re-encoding)
SCAN_UNKNOWN = "unknown"  # no road scan, no raw scan, or not compared (an identical scan exists elsewhere)
SCAN_DIFFERS = "differs"  # both scans exist and are different scans: this raw frame is not the source
_SCAN_TIER = {SCAN_IDENTICAL: 3, SCAN_CLOSE: 2, SCAN_UNKNOWN: 1, SCAN_DIFFERS: 0}

MATCHED, AMBIGUOUS, UNMATCHED = "matched", "ambiguous", "unmatched"
VERDICTS = (MATCHED, AMBIGUOUS, UNMATCHED)
NO_CALIB_REASON = "no raw drive with matching calibration on disk"

# A progress factory: (label, total) -> a context manager with .update(n) (click.progressbar fits).
ProgressFactory = Callable[[str, int], AbstractContextManager[Any]]


class _NullBar:
    """A progress bar that shows nothing."""

    def update(self, n: int) -> None:
        """Ignore progress."""


def _null_progress(label: str, total: int) -> AbstractContextManager[Any]:
    return nullcontext(_NullBar())


@dataclass(frozen=True)
class MatchConfig:
    """Thresholds of the matcher (module doc)."""

    min_score: float = 0.98  # image NCC a match needs when no scan agrees
    ambiguity_ratio: float = 3.0  # runner-up residual 1-NCC must exceed ratio * best residual + margin
    ambiguity_margin: float = 1e-4
    top_k: int = 5  # fingerprint candidates verified at full resolution
    scan_tol_m: float = 1e-3  # point coordinates of the same scan re-encoded differ by less
    scan_nn_fraction: float = 0.95  # share of sampled points within scan_tol_m for reordered/re-encoded scans
    scan_nn_samples: int = 2000
    scan_count_rel: float = 0.05  # scans whose point counts differ more are different scans
    calib_rtol: float = 1e-5  # element-wise |a - b| <= rtol |b| + atol on P2 and Tr_velo_to_cam
    calib_atol: float = 1e-6


# ---- fingerprints, scans, NCC ---------------------------------------------------------------------------------
def thumbnail(grey: np.ndarray, shape: tuple[int, int] = THUMB_SHAPE) -> np.ndarray:
    """(H, W) grey image -> flat float32 thumbnail of ``shape``, zero mean and unit norm (zeros if constant)."""
    small = cv2.resize(np.asarray(grey, dtype=np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    v = small.ravel() - small.mean()
    norm = float(np.linalg.norm(v))
    return (v / norm if norm > 0 else np.zeros_like(v)).astype(np.float32)


def fingerprint_image(path: str | Path) -> tuple[int, int, np.ndarray]:
    """Image file -> (height, width, thumbnail); an unreadable file raises KittiFormatError."""
    path = Path(path)
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        if not path.is_file():
            raise KittiMissingError(path, "image not found")
        raise KittiFormatError(path, "cannot be decoded as an image")
    return int(grey.shape[0]), int(grey.shape[1]), thumbnail(grey)


def file_digest(path: str | Path) -> str:
    """128-bit BLAKE2b hex digest of a file's bytes."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def luma(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB -> (H, W) float32 luma (BT.601 weights); (H, W) grey passes through as float32."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        return rgb.astype(np.float32)
    return rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two equal-shape images over every pixel and channel."""
    if a.shape != b.shape:
        raise ValueError(f"images of different shapes {a.shape} and {b.shape}")
    # float32 with BLAS dot products: 8x faster than float64 on a KITTI image, equal to ~1e-6 (margins are 1e-4)
    x = a.astype(np.float32).ravel()
    y = b.astype(np.float32).ravel()
    x -= x.mean(dtype=np.float64)
    y -= y.mean(dtype=np.float64)
    den = float(np.sqrt(float(np.dot(x, x)) * float(np.dot(y, y))))
    if den == 0.0:  # a constant image: correlated only with an identical one
        return 1.0 if np.array_equal(a, b) else 0.0
    return float(min(1.0, max(-1.0, float(np.dot(x, y)) / den)))


def compare_scans(
    road: np.ndarray, raw: np.ndarray, cfg: MatchConfig, road_tree: Callable[[], Any] | None = None
) -> tuple[str, str]:
    """(SCAN_CLOSE or SCAN_DIFFERS, detail) for two (M, 4) scans: the same points in file order within
    scan_tol_m, else the share of sampled raw points whose nearest road point is within scan_tol_m
    (``road_tree()`` returns a cKDTree over road[:, :3], so that a caller can build it once per road frame)."""
    n_road, n_raw = len(road), len(raw)
    if n_road == n_raw:
        if n_road == 0:
            return SCAN_CLOSE, "both scans empty"
        diff = float(np.abs(road[:, :3] - raw[:, :3]).max())
        if diff < cfg.scan_tol_m:
            return SCAN_CLOSE, f"velodyne points within {diff:.1e} m (same {n_road} points)"
    if min(n_road, n_raw) == 0 or abs(n_road - n_raw) > cfg.scan_count_rel * max(n_road, n_raw):
        return SCAN_DIFFERS, f"{n_raw} points vs the road scan's {n_road}"
    if road_tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(road[:, :3])
    else:
        tree = road_tree()
    rng = np.random.default_rng(0)
    sample = raw[rng.choice(n_raw, size=min(n_raw, cfg.scan_nn_samples), replace=False), :3]
    dist, _ = tree.query(sample, k=1, distance_upper_bound=cfg.scan_tol_m)
    frac = float(np.mean(dist <= cfg.scan_tol_m))
    detail = f"{frac:.1%} of sampled velodyne points within {cfg.scan_tol_m:g} m ({n_raw} vs {n_road} points)"
    return (SCAN_CLOSE if frac >= cfg.scan_nn_fraction else SCAN_DIFFERS), detail


# ---- raw side: dates, listings, index -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RawDate:
    """One raw date folder: camera-2 projection, velodyne -> camera 0 transform, rectified image size, drives."""

    name: str
    path: Path
    P2: np.ndarray  # 3x4 P_rect_02
    Tr_velo_to_cam: np.ndarray  # 3x4 [R|T] of calib_velo_to_cam.txt (the road files' Tr_velo_to_cam)
    image_size: tuple[int, int] | None  # (h, w) from S_rect_02, None when the key is missing
    drives: tuple[Path, ...]


def discover_raw_dates(raw_root: str | Path) -> tuple[list[RawDate], list[str]]:
    """The date folders under ``raw_root`` that hold raw drives and readable calibration, and problem lines for
    the ones skipped; a missing raw root raises KittiMissingError."""
    raw_root = Path(raw_root)
    if not raw_root.is_dir():
        raise KittiMissingError(raw_root, "raw root folder not found")
    if (raw_root / RAW_CALIB_FILES[0]).is_file():
        raise KittiFormatError(
            raw_root,
            "this is a date folder (it holds calib_cam_to_cam.txt); pass the folder "
            "above it as the raw root, as for `adi-prep road --raw-root`",
        )
    dates: list[RawDate] = []
    problems: list[str] = []
    for date_dir in sorted(p for p in raw_root.iterdir() if p.is_dir()):
        # _extract drives are unsynced and unrectified: never the source of a road frame, not worth indexing
        drives = tuple(d for d in list_drives(date_dir) if not d.name.endswith("_extract"))
        if not drives:
            continue
        try:
            calib = load_raw_calib(date_dir)
        except (KittiFormatError, OSError) as exc:
            problems.append(f"{exc} (its {len(drives)} drive(s) are not searched)")
            continue
        try:
            size: tuple[int, int] | None = calib.image_size(2)
        except KittiFormatError:
            size = None
        dates.append(RawDate(date_dir.name, date_dir, calib.P_rect_20, calib.T_cam0_velo_unrect[:3, :4], size, drives))
    return dates, problems


@dataclass(frozen=True)
class FileEntry:
    """One raw frame file with its cache key (absolute path, byte size, mtime in ns)."""

    drive: str  # drive folder relative to the raw root, POSIX
    frame: int
    path: str
    size: int
    mtime_ns: int


def list_frame_files(folder: Path, drive_rel: str, suffix: str) -> list[FileEntry]:
    """The ``%010d.<suffix>`` files of a sensor data folder with size and mtime (empty when it does not exist)."""
    if not folder.is_dir():
        return []
    out = []
    with os.scandir(folder) as entries:
        for entry in entries:
            m = _FRAME_FILE_RE.match(entry.name)
            if m is None or m.group(2) != suffix:
                continue
            st = entry.stat()
            out.append(FileEntry(drive_rel, int(m.group(1)), os.path.abspath(entry.path), st.st_size, st.st_mtime_ns))
    out.sort(key=lambda e: e.frame)
    return out


def list_raw_files(dates: Iterable[RawDate]) -> tuple[list[FileEntry], list[FileEntry]]:
    """(image_02 files, velodyne files) of every drive of ``dates``."""
    images: list[FileEntry] = []
    scans: list[FileEntry] = []
    for date in dates:
        for path in date.drives:
            drive = RawDrive(path)
            rel = f"{date.name}/{path.name}"
            images += list_frame_files(drive.data_dir("image_02"), rel, "png")
            scans += list_frame_files(drive.data_dir("velodyne"), rel, "bin")
    return images, scans


@dataclass
class IndexCache:
    """Fingerprints and scan hashes by file, keyed by (path, size, mtime_ns)."""

    images: dict[tuple[str, int, int], tuple[int, int, np.ndarray]] = field(default_factory=dict)
    scans: dict[tuple[str, int, int], str] = field(default_factory=dict)


def load_index_cache(path: str | Path) -> tuple[IndexCache, str | None]:
    """Read a cache file -> (cache, None), or (empty cache, why it was not used) when absent, stale or corrupt."""
    path = Path(path)
    if not path.is_file():
        return IndexCache(), None
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != INDEX_VERSION or tuple(z["thumb_shape"]) != THUMB_SHAPE:
                return IndexCache(), f"{path}: index cache of another version, rebuilt"
            cache = IndexCache()
            thumbs = z["img_thumb"].astype(np.float32)
            for p, s, m, hw, t in zip(
                z["img_path"], z["img_size"], z["img_mtime"], z["img_shape"], thumbs, strict=True
            ):
                cache.images[(str(p), int(s), int(m))] = (int(hw[0]), int(hw[1]), t)
            for p, s, m, h in zip(z["scan_path"], z["scan_size"], z["scan_mtime"], z["scan_hash"], strict=True):
                cache.scans[(str(p), int(s), int(m))] = str(h)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        return IndexCache(), f"{path}: unreadable index cache ({exc}), rebuilt"
    return cache, None


def save_index_cache(path: str | Path, cache: IndexCache) -> None:
    """Write a cache file atomically (thumbnails as float16: they only rank candidates)."""
    path = Path(path)
    img_keys = list(cache.images)
    scan_keys = list(cache.scans)
    n_thumb = THUMB_SHAPE[0] * THUMB_SHAPE[1]
    arrays: dict[str, Any] = {
        "version": np.array(INDEX_VERSION),
        "thumb_shape": np.array(THUMB_SHAPE),
        "img_path": np.array([k[0] for k in img_keys], dtype=str),
        "img_size": np.array([k[1] for k in img_keys], dtype=np.int64),
        "img_mtime": np.array([k[2] for k in img_keys], dtype=np.int64),
        "img_shape": np.array([cache.images[k][:2] for k in img_keys], dtype=np.int32).reshape(-1, 2),
        "img_thumb": np.array([cache.images[k][2] for k in img_keys], dtype=np.float16).reshape(-1, n_thumb),
        "scan_path": np.array([k[0] for k in scan_keys], dtype=str),
        "scan_size": np.array([k[1] for k in scan_keys], dtype=np.int64),
        "scan_mtime": np.array([k[2] for k in scan_keys], dtype=np.int64),
        "scan_hash": np.array([cache.scans[k] for k in scan_keys], dtype=str),
    }
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _key(e: FileEntry) -> tuple[str, int, int]:
    return (e.path, e.size, e.mtime_ns)


def _drop_stale(table: dict[tuple[str, int, int], Any], entries: Iterable[FileEntry]) -> None:
    """Remove cache rows of listed paths whose size or mtime changed (entries of other paths are kept)."""
    current = {e.path: _key(e) for e in entries}
    for key in [k for k in table if k[0] in current and current[k[0]] != k]:
        del table[key]


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one process per core: no thread pools inside


def worker_pool(workers: int) -> AbstractContextManager[Any]:
    """A pool of ``workers`` spawned processes, or a null context giving 1 when workers <= 1.  Spawned, not
    forked: forking a process that has run OpenCV's or BLAS's thread pools can deadlock the children."""
    if workers <= 1:
        return nullcontext(1)
    return multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)


Workers = Any  # an int (1: in this process; more: a pool for this call) or a pool from worker_pool()


def parallel_map(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    workers: Workers = 1,
    update: Callable[[int], None] | None = None,
    chunksize: int = 8,
) -> list[Any]:
    """[fn(x) for x in items] in order, in this process or over a worker pool (``workers``); ``update(1)`` per
    item; an exception in a worker is raised here."""
    update = update or (lambda n: None)
    if isinstance(workers, int):
        if workers <= 1 or len(items) < 2:
            out = []
            for x in items:
                out.append(fn(x))
                update(1)
            return out
        with worker_pool(min(workers, len(items))) as pool:
            return parallel_map(fn, items, pool, update, chunksize)
    out = []
    for r in workers.imap(fn, items, chunksize=max(1, min(chunksize, len(items) // 8 or 1))):
        out.append(r)
        update(1)
    return out


def _fingerprint_or_error(path: str) -> tuple[int, int, np.ndarray] | str:
    try:
        return fingerprint_image(path)
    except (KittiFormatError, OSError) as exc:
        return str(exc)


def _digest_or_error(path: str) -> str:
    try:
        return file_digest(path)
    except OSError as exc:
        return f"!{path}: {exc.strerror or exc}"


@dataclass(frozen=True, eq=False)
class RawIndex:
    """Fingerprints of raw image_02 frames (rows) and the raw scans with their hashes where computed."""

    drives: np.ndarray  # (N,) str, drive relative to the raw root
    frames: np.ndarray  # (N,) int64
    paths: np.ndarray  # (N,) str
    shapes: np.ndarray  # (N, 2) int32 (h, w)
    thumbs: np.ndarray  # (N, T) float32
    scans: dict[tuple[str, int], FileEntry]  # (drive, frame) -> scan file
    scan_hashes: dict[tuple[str, int], str]  # (drive, frame) -> digest, for scans whose size equals a road scan's
    scans_by_size: dict[int, list[tuple[str, int]]]  # byte size -> (drive, frame) of the hashed scans

    def row_of(self) -> dict[tuple[str, int], int]:
        """(drive, frame) -> row."""
        return {(str(d), int(f)): i for i, (d, f) in enumerate(zip(self.drives, self.frames, strict=True))}


@dataclass(frozen=True)
class IndexStats:
    """What indexing did: files seen, taken from the cache, computed, and unreadable files."""

    images: int
    images_cached: int
    scans: int
    scans_hashed: int
    scans_hash_cached: int
    problems: tuple[str, ...]


def build_raw_index(
    images: Sequence[FileEntry],
    scans: Sequence[FileEntry],
    road_scan_sizes: Iterable[int],
    cache: IndexCache,
    workers: Workers = 1,
    progress: ProgressFactory = _null_progress,
) -> tuple[RawIndex, IndexStats]:
    """Fingerprint the raw images and hash the raw scans of a road scan's byte size, reusing ``cache`` (updated
    in place with what was computed)."""
    problems: list[str] = []
    _drop_stale(cache.images, images)
    _drop_stale(cache.scans, scans)
    todo = [e for e in images if _key(e) not in cache.images]
    with progress("indexing raw images", len(todo)) as bar:
        results = parallel_map(_fingerprint_or_error, [e.path for e in todo], workers, bar.update)
    for e, r in zip(todo, results, strict=True):
        if isinstance(r, str):
            problems.append(f"{r} (frame left out of the index)")
        else:  # rounded as the cache file stores it, so that a cached run ranks exactly like this one
            cache.images[_key(e)] = (r[0], r[1], r[2].astype(np.float16).astype(np.float32))
    rows = [e for e in images if _key(e) in cache.images]
    n_thumb = THUMB_SHAPE[0] * THUMB_SHAPE[1]
    thumbs = (
        np.stack([cache.images[_key(e)][2] for e in rows]).astype(np.float32)
        if rows
        else np.zeros((0, n_thumb), np.float32)
    )
    sizes = set(int(s) for s in road_scan_sizes)
    want = [e for e in scans if e.size in sizes]
    todo_s = [e for e in want if _key(e) not in cache.scans]
    with progress("hashing raw scans", len(todo_s)) as bar:
        digests = parallel_map(_digest_or_error, [e.path for e in todo_s], workers, bar.update)
    for e, d in zip(todo_s, digests, strict=True):
        if d.startswith("!"):
            problems.append(d[1:])
        else:
            cache.scans[_key(e)] = d
    scan_hashes: dict[tuple[str, int], str] = {}
    by_size: dict[int, list[tuple[str, int]]] = defaultdict(list)
    for e in want:
        if _key(e) in cache.scans:
            scan_hashes[(e.drive, e.frame)] = cache.scans[_key(e)]
            by_size[e.size].append((e.drive, e.frame))
    index = RawIndex(
        drives=np.array([e.drive for e in rows], dtype=str),
        frames=np.array([e.frame for e in rows], np.int64),
        paths=np.array([e.path for e in rows], dtype=str),
        shapes=np.array([cache.images[_key(e)][:2] for e in rows], np.int32).reshape(-1, 2),
        thumbs=thumbs,
        scans={(e.drive, e.frame): e for e in scans},
        scan_hashes=scan_hashes,
        scans_by_size=dict(by_size),
    )
    stats = IndexStats(
        images=len(images),
        images_cached=len(images) - len(todo),
        scans=len(scans),
        scans_hashed=len(want),
        scans_hash_cached=len(want) - len(todo_s),
        problems=tuple(problems),
    )
    return index, stats


# ---- road side ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RoadProbe:
    """What the matcher knows of one road frame: fingerprint, scan size and hash, calibration."""

    split: str
    name: str
    image_path: str
    shape: tuple[int, int]  # (h, w)
    thumb: np.ndarray
    scan_path: str | None
    scan_size: int
    scan_hash: str
    P2: np.ndarray | None  # None: the frame has no calibration file
    Tr_velo_to_cam: np.ndarray | None


def road_frames(road_root: str | Path) -> list[RoadFrame]:
    """Every frame of the training and testing splits present under ``road_root`` (a data_road folder)."""
    road_root = Path(road_root)
    if not road_root.is_dir():
        raise KittiMissingError(road_root, "road benchmark folder not found")
    splits = [s for s in SPLITS if (road_root / s).is_dir()]
    if not splits:
        raise KittiMissingError(road_root, "no training/ or testing/ folder: not a data_road folder")
    frames = [f for s in splits for f in RoadDataset(road_root, s)]
    if not frames:
        raise KittiFormatError(road_root, "no road frames (<um|umm|uu>_%06d.png in <split>/image_2)")
    return frames


def road_scan_path(frame: RoadFrame, velodyne_root: str | Path | None = None) -> Path | None:
    """The frame's scan: ``<velodyne_root>/<split>/velodyne/<name>.bin`` when given and present, else the road
    reader's own places (data_road/<split>/velodyne, data_road_velodyne beside data_road)."""
    if velodyne_root is not None:
        p = Path(velodyne_root) / frame.split / "velodyne" / f"{frame.name}.bin"
        if p.is_file():
            return p
    return frame.velodyne_path


def probe_road_frames(
    frames: Sequence[RoadFrame],
    velodyne_root: str | Path | None = None,
    workers: Workers = 1,
    progress: ProgressFactory = _null_progress,
) -> list[RoadProbe]:
    """Read calibration, fingerprint and scan hash of every road frame; a malformed file raises KittiFormatError,
    a missing calibration file leaves P2 None (the dates are then chosen by image size alone)."""
    # small text files, read here so that a malformed one names itself before any long work
    calibs = [f.calib if f.calib_path.is_file() else None for f in frames]
    scan_paths = [road_scan_path(f, velodyne_root) for f in frames]
    for p in scan_paths:
        if p is not None and p.stat().st_size % 16:
            raise KittiFormatError(p, f"size {p.stat().st_size} bytes is not a multiple of 16 (4 float32 per point)")
    with progress("reading road frames", len(frames)) as bar:
        prints = parallel_map(fingerprint_image, [str(f.image_path) for f in frames], workers, bar.update)
    with progress("hashing road scans", sum(p is not None for p in scan_paths)) as bar:
        digests = parallel_map(_road_digest, [str(p) for p in scan_paths if p is not None], workers, bar.update)
    digest_iter = iter(digests)
    out = []
    for f, calib, sp, (h, w, thumb) in zip(frames, calibs, scan_paths, prints, strict=True):
        out.append(
            RoadProbe(
                f.split,
                f.name,
                str(f.image_path),
                (h, w),
                thumb,
                None if sp is None else str(sp),
                sp.stat().st_size if sp is not None else -1,
                next(digest_iter) if sp else "",
                None if calib is None else calib.P2,
                None if calib is None else calib.Tr_velo_to_cam,
            )
        )
    return out


def _road_digest(path: str) -> str:
    try:
        return file_digest(path)
    except OSError as exc:
        raise KittiFormatError(path, f"cannot be read ({exc.strerror or exc})") from None


def _close(a: np.ndarray, b: np.ndarray, cfg: MatchConfig) -> bool:
    return bool(np.all(np.abs(a - b) <= cfg.calib_rtol * np.abs(b) + cfg.calib_atol))


def candidate_dates(probe: RoadProbe, dates: Sequence[RawDate], cfg: MatchConfig) -> tuple[list[str], str]:
    """Names of the dates whose calibration and image size fit the road frame, and why the others do not (a frame
    without calibration file: every date with its image size)."""
    fit, why = [], []
    if probe.P2 is None or probe.Tr_velo_to_cam is None:
        fit = [d.name for d in dates if d.image_size in (None, probe.shape)]
        h, w = probe.shape
        return fit, (
            "the frame has no calibration file: dates chosen by image size alone"
            if fit
            else f"the frame has no calibration file and no raw date folder has {h}x{w} images"
        )
    for d in dates:
        if not _close(probe.P2, d.P2, cfg):
            continue
        if not _close(probe.Tr_velo_to_cam, d.Tr_velo_to_cam, cfg):
            why.append(f"{d.name}: P_rect_02 matches but the velodyne -> camera transform differs")
        elif d.image_size is not None and d.image_size != probe.shape:
            why.append(
                f"{d.name}: calibration matches but its images are {d.image_size[0]}x{d.image_size[1]}, "
                f"the road image is {probe.shape[0]}x{probe.shape[1]}"
            )
        else:
            fit.append(d.name)
    return fit, "; ".join(why)


# ---- candidates and verification ------------------------------------------------------------------------------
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


def select_candidates(
    probes: Sequence[RoadProbe], dates: Sequence[RawDate], index: RawIndex, cfg: MatchConfig
) -> list[VerifyTask]:
    """For every road frame: the raw frames with its scan's bytes, same-size scans to compare, and the top
    fingerprint matches, among the dates whose calibration fits (one matrix product per group of frames)."""
    row_of = index.row_of()
    fits = [candidate_dates(p, dates, cfg) for p in probes]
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
    tasks = []
    for i, p in enumerate(probes):
        names, why = fits[i]
        if not names:
            reason = why if p.P2 is None else NO_CALIB_REASON + (f" ({why})" if why else "")
            tasks.append(VerifyTask(p.split, p.name, p.image_path, p.scan_path, (), cfg, reason))
            continue
        in_dates = set(names)
        same_size = [k for k in index.scans_by_size.get(p.scan_size, []) if k[0].split("/", 1)[0] in in_dates]
        identical = [k for k in same_size if index.scan_hashes[k] == p.scan_hash] if p.scan_path else []
        found: dict[tuple[str, int], float] = {}
        for k in identical:
            found[k] = float("nan")
        thumb_hits = top.get(i, [])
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
        tasks.append(
            VerifyTask(
                p.split, p.name, p.image_path, p.scan_path, tuple(cands), cfg, reason, why if p.P2 is None else ""
            )
        )
    return tasks


def verify(task: VerifyTask) -> tuple[Candidate, ...]:
    """Compare the road frame with each candidate at full resolution: scan points, then image pixels and the NCC
    of luma over the whole image (luma: JPEG re-encoding blurs colour more than brightness).  Candidates found
    only through a same-size scan that turns out different are dropped."""
    cfg = task.cfg
    if not task.candidates:
        return ()
    road_img = read_image(task.image_path)
    road_luma = luma(road_img)
    road_scan = (
        read_velodyne_bin(task.scan_path) if task.scan_path and any(c.check_scan for c in task.candidates) else None
    )
    trees: list[Any] = []

    def road_tree() -> Any:  # built once per road frame, only if some candidate needs it
        if not trees:
            from scipy.spatial import cKDTree

            assert road_scan is not None  # only asked for when a candidate checks the scan
            trees.append(cKDTree(road_scan[:, :3]))
        return trees[0]

    out = []
    for c in task.candidates:
        if c.scan_identical:
            scan, detail = SCAN_IDENTICAL, "velodyne bytes identical"
        elif c.check_scan and road_scan is not None and c.scan_path is not None:
            try:
                scan, detail = compare_scans(road_scan, read_velodyne_bin(c.scan_path), cfg, road_tree)
            except KittiFormatError as exc:
                scan, detail = SCAN_UNKNOWN, f"raw scan unreadable: {exc}"
        else:
            scan, detail = (
                SCAN_UNKNOWN,
                ("no road scan" if not task.scan_path else "no raw scan" if c.scan_path is None else "not compared"),
            )
        if scan == SCAN_DIFFERS and np.isnan(c.thumb_score):
            continue  # a same-size scan that is another scan, and not an image candidate either
        value, same = float("nan"), False
        if c.image_path is not None:
            try:
                raw_img = read_image(c.image_path)
            except KittiFormatError:
                raw_img = None
            if raw_img is not None and raw_img.shape == road_img.shape:
                same = bool(np.array_equal(raw_img, road_img))
                value = 1.0 if same else ncc(road_luma, luma(raw_img))
        out.append(Candidate(c.drive, c.frame, scan, detail, value, same, c.thumb_score))
    return tuple(out)


# ---- decisions ------------------------------------------------------------------------------------------------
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
    return (_SCAN_TIER[c.scan], -1.0 if np.isnan(c.ncc) else c.ncc)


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
    if _SCAN_TIER[best.scan] != _SCAN_TIER[other.scan]:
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
        why = [f"NCC {b.ncc:.4f}" + (f" < min score {cfg.min_score:g}" if b.ncc < cfg.min_score else "")]
        if b.scan == SCAN_DIFFERS:
            why.append(f"its velodyne scan differs ({b.scan_detail})")
        return unmatched(
            f"best image candidate {b.label} has {' and '.join(why)}; its raw drive is probably not on disk"
        )
    best = accepted[0]
    if best.scan in strong and not best.pixels_identical and not np.isnan(best.ncc) and best.ncc < cfg.min_score:
        return FrameMatch(
            split,
            name,
            AMBIGUOUS,
            None,
            None,
            None,
            f"scan and image disagree: {best.label} has {best.scan_detail} but image NCC "
            f"{best.ncc:.4f} < min score {cfg.min_score:g}",
            tuple(accepted),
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


# ---- the whole run --------------------------------------------------------------------------------------------
@dataclass
class MatchReport:
    """Verdicts for every road frame, the index statistics and the problems met."""

    matches: list[FrameMatch]
    index: IndexStats
    problems: list[str]
    cache_path: Path | None
    cache_note: str | None  # why an existing cache was not used
    timings: dict[str, float]

    def counts(self) -> dict[str, int]:
        """Number of frames per verdict."""
        return {v: sum(m.verdict == v for m in self.matches) for v in VERDICTS}

    def entries(self) -> list[tuple[str, str, str, int]]:
        """Mapping entries (split, frame name, drive, frame index) of the matched frames."""
        return [
            (m.split, m.name, m.drive, m.frame)
            for m in self.matches
            if m.verdict == MATCHED and m.drive is not None and m.frame is not None
        ]

    def summary(self) -> str:
        """'summary: N road frames: a matched, b ambiguous, c unmatched'."""
        c = self.counts()
        return (
            f"summary: {len(self.matches)} road frames: {c[MATCHED]} matched, {c[AMBIGUOUS]} ambiguous, "
            f"{c[UNMATCHED]} unmatched"
        )

    def shared_sources(self) -> list[str]:
        """Raw frames that more than one road frame was matched to (worth a look)."""
        by: dict[tuple[str, int], list[str]] = defaultdict(list)
        for m in self.matches:
            if m.verdict == MATCHED and m.drive is not None and m.frame is not None:
                by[(m.drive, m.frame)].append(f"{m.split} {m.name}")
        return [f"{d} {f} is the match of {', '.join(v)}" for (d, f), v in sorted(by.items()) if len(v) > 1]


def match_road(
    road_root: str | Path,
    raw_root: str | Path,
    velodyne_root: str | Path | None = None,
    cfg: MatchConfig = MatchConfig(),
    workers: int = 1,
    cache_path: str | Path | None = None,
    progress: ProgressFactory = _null_progress,
) -> MatchReport:
    """Find the raw source of every road frame (module doc); bad input raises KittiFormatError naming the file."""
    t0 = time.perf_counter()
    if velodyne_root is not None and not Path(velodyne_root).is_dir():
        raise KittiMissingError(velodyne_root, "road velodyne folder not found")
    frames = road_frames(road_root)
    dates, problems = discover_raw_dates(raw_root)
    with worker_pool(workers) as pool:  # one pool for the whole run: spawning costs ~0.5 s a process
        return _match_road(frames, dates, problems, velodyne_root, cfg, pool, cache_path, progress, t0)


def _match_road(
    frames: list[RoadFrame],
    dates: list[RawDate],
    problems: list[str],
    velodyne_root: str | Path | None,
    cfg: MatchConfig,
    workers: Workers,
    cache_path: str | Path | None,
    progress: ProgressFactory,
    t0: float,
) -> MatchReport:
    timings: dict[str, float] = {}
    probes = probe_road_frames(frames, velodyne_root, workers, progress)
    timings["road_s"] = time.perf_counter() - t0
    wanted = sorted({n for p in probes for n in candidate_dates(p, dates, cfg)[0]})
    search = [d for d in dates if d.name in wanted]
    t1 = time.perf_counter()
    images, scans = list_raw_files(search)
    timings["list_s"] = time.perf_counter() - t1
    cache, note = load_index_cache(cache_path) if cache_path is not None else (IndexCache(), None)
    t2 = time.perf_counter()
    index, stats = build_raw_index(
        images, scans, {p.scan_size for p in probes if p.scan_path}, cache, workers, progress
    )
    timings["index_s"] = time.perf_counter() - t2
    if cache_path is not None and (
        stats.images_cached < stats.images
        or stats.scans_hash_cached < stats.scans_hashed
        or note is not None
        or not Path(cache_path).is_file()
    ):
        save_index_cache(cache_path, cache)
    problems += list(stats.problems)
    t3 = time.perf_counter()
    tasks = select_candidates(probes, search, index, cfg)
    with progress("verifying candidates", len(tasks)) as bar:
        verified = parallel_map(verify, tasks, workers, bar.update, chunksize=2)
    matches = [decide(t.split, t.name, v, cfg, t.reason, t.note) for t, v in zip(tasks, verified, strict=True)]
    timings["match_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0
    return MatchReport(matches, stats, problems, None if cache_path is None else Path(cache_path), note, timings)


def write_match_file(path: str | Path, report: MatchReport, header: Sequence[str] = ()) -> None:
    """Write the mapping (``write_road_mapping`` entries) with a '#' evidence line before each frame's entry, the
    ambiguous / unmatched frames as comments, and the summary last."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    write_road_mapping(tmp, report.entries())  # validates the entries, writes the sorted lines
    lines = tmp.read_text().splitlines()
    entry_lines = {tuple(line.split()[:2]): line for line in lines if line and not line.startswith("#")}
    out = [line for line in lines if line.startswith("#")] + [f"# {h}" for h in header]
    for m in sorted(report.matches, key=lambda m: (m.split, m.name)):
        out.append(f"# {m.comment()}")
        if m.verdict == MATCHED:
            out.append(entry_lines[(m.split, m.name)])
    out += [f"# note: {s}" for s in report.shared_sources()]
    out.append(f"# {report.summary()}")
    tmp.write_text("\n".join(out) + "\n")
    os.replace(tmp, path)
