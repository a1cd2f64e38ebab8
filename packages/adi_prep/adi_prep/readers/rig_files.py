"""The files of a rig folder besides rig.yaml (docs/own_data_rig.md): scans as KITTI .bin, PCD or PLY, stamps in
file names, poses.txt in KITTI or TUM form, imu.csv and gnss.csv. Every bad file raises InputFormatError naming
the file (and the line) and what is wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adi_prep.readers.errors import InputFormatError, KittiMissingError, read_kitti_text
from adi_prep.readers.poses import read_poses_txt
from adi_prep.readers.velodyne import read_velodyne_bin

SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: the IMU file's columns: stamp (ns), angular rate (rad/s), specific force (m/s^2), REP 103 axes (x fwd, y left, z up)
IMU_COLUMNS = ("t_ns", "gx", "gy", "gz", "ax", "ay", "az")
#: the GNSS file's required columns (variances in m^2 along east, north, up); optional: status, cov_en, cov_eu, cov_nu
GNSS_COLUMNS = ("t_ns", "lat_deg", "lon_deg", "alt_m", "var_e", "var_n", "var_u")
GNSS_OPTIONAL = ("status", "cov_en", "cov_eu", "cov_nu")


def parse_stamp_ns(text: str, path: str | Path, what: str = "stamp") -> int:
    """A time as integer nanoseconds, or as decimal seconds with up to 9 decimals, parsed exactly (no float)."""
    s = text.strip()
    whole, _, frac = s.partition(".")
    digits = whole[1:] if whole[:1] in "+-" else whole
    if not digits.isdigit() or (frac and not frac.isdigit()) or len(frac) > 9:
        raise InputFormatError(path, f"{what} {text!r} is not a time in ns or in seconds with at most 9 decimals")
    if not frac and "." not in s:
        return int(s)
    sign = -1 if whole.startswith("-") else 1
    return sign * (int(digits) * 1_000_000_000 + int(frac.ljust(9, "0") or "0"))


def check_increasing(t_ns: np.ndarray, path: str | Path, what: str) -> None:
    """Stamps must increase strictly: an unsorted or duplicate stamp names its line (1-based, after a header)."""
    d = np.diff(np.asarray(t_ns, dtype=np.int64))
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        i = int(bad[0])
        kind = "duplicate" if d[i] == 0 else "unsorted"
        raise InputFormatError(path, f"{kind} {what}: entry {i + 2} ({t_ns[i + 1]}) after {t_ns[i]}")


# ---- scans ---------------------------------------------------------------------------------------------------


def _intensity(values: np.ndarray, path: Path) -> np.ndarray:
    """Intensity as 0..1: integer fields scaled by their type's maximum, float fields taken as they are (0..1)."""
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.float32) / np.float32(np.iinfo(values.dtype).max)
    v = values.astype(np.float32)
    finite = v[np.isfinite(v)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise InputFormatError(
            path, f"float intensity outside 0..1 ({finite.min():g}..{finite.max():g}): scale it to 0..1 (KITTI)"
        )
    return v


def _xyzi(fields: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """(N, 4) float32 from named columns; x, y, z required, intensity (or reflectivity) optional (0 without)."""
    missing = [k for k in ("x", "y", "z") if k not in fields]
    if missing:
        raise InputFormatError(path, f"the point cloud has no {'/'.join(missing)} field (fields: {sorted(fields)})")
    n = len(fields["x"])
    inten = next((fields[k] for k in ("intensity", "reflectivity", "i") if k in fields), None)
    out = np.empty((n, 4), dtype=np.float32)
    for j, k in enumerate(("x", "y", "z")):
        out[:, j] = fields[k]
    out[:, 3] = 0.0 if inten is None else _intensity(np.asarray(inten), path)
    if not np.isfinite(out[:, :3]).all():
        raise InputFormatError(path, f"{int((~np.isfinite(out[:, :3]).all(1)).sum())} point(s) with non-finite x/y/z")
    return out


def _fields(path: Path) -> dict[str, np.ndarray]:
    """The named per-point columns of a .pcd or .ply file."""
    if path.suffix.lower() == ".pcd":
        from pypcd4 import PointCloud

        try:
            pc = PointCloud.from_path(path)
            return {name: pc.numpy((name,))[:, 0] for name in pc.fields}
        except Exception as exc:  # pypcd4 raises assorted types (ValueError, pydantic's, struct errors) on bad files
            raise InputFormatError(path, f"not a readable PCD file ({type(exc).__name__}: {exc})") from None
    from plyfile import PlyData

    try:
        vertex = PlyData.read(str(path))["vertex"]
        return {p.name: np.asarray(vertex[p.name]) for p in vertex.properties}
    except KeyError:
        raise InputFormatError(path, "the PLY file has no 'vertex' element") from None
    except Exception as exc:  # plyfile raises PlyParseError, ValueError, struct errors on bad files
        raise InputFormatError(path, f"not a readable PLY file ({type(exc).__name__}: {exc})") from None


def read_point_time_field(path: str | Path) -> np.ndarray | None:
    """(N,) float64 of a .pcd / .ply scan's ``time`` field (s relative to the scan's stamp); None for a .bin scan
    or a cloud without one."""
    path = Path(path)
    if path.suffix.lower() not in (".pcd", ".ply"):
        return None
    t = _fields(path).get("time")
    if t is None:
        return None
    t = np.asarray(t, dtype=np.float64)
    if not np.isfinite(t).all():
        raise InputFormatError(path, "non-finite per-point time")
    return t


def read_scan_file(path: str | Path) -> np.ndarray:
    """A scan as (N, 4) float32 x, y, z, intensity by its suffix: KITTI .bin, .pcd (pypcd4) or .ply (plyfile)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_velodyne_bin(path)
    if not path.is_file():
        raise KittiMissingError(path, "scan not found")
    if suffix in (".pcd", ".ply"):
        return _xyzi(_fields(path), path)
    raise InputFormatError(path, f"scan suffix {suffix!r} is not one of {SCAN_SUFFIXES}")


def write_scan_file(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 4) x, y, z, intensity as .bin, binary .pcd or binary little-endian .ply (float32, exact)."""
    from adi_prep.readers.velodyne import write_velodyne_bin

    path = Path(path)
    pts = np.ascontiguousarray(points, dtype=np.float32)
    names = ("x", "y", "z", "intensity")
    if path.suffix == ".bin":
        write_velodyne_bin(path, pts)
    elif path.suffix == ".pcd":
        from pypcd4 import Encoding, PointCloud

        PointCloud.from_points(pts, names, (np.float32,) * 4).save(path, encoding=Encoding.BINARY)
    elif path.suffix == ".ply":
        from plyfile import PlyData, PlyElement

        vertex = np.empty(len(pts), dtype=[(n, "<f4") for n in names])
        for j, n in enumerate(names):
            vertex[n] = pts[:, j]
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(path))
    else:
        raise ValueError(f"scan suffix must be one of {SCAN_SUFFIXES}, got {path.suffix!r}")


# ---- stamped file names -------------------------------------------------------------------------------------


def stamped_files(folder: Path, suffixes: tuple[str, ...], what: str) -> tuple[np.ndarray, list[Path]]:
    """The files of a folder named <t_ns>.<suffix>, sorted by stamp; a name that is not a stamp or two files
    with the same stamp name the file."""
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    stamps: dict[int, Path] = {}
    for p in sorted(files):
        if p.suffix.lower() not in suffixes:
            raise InputFormatError(p, f"{what} suffix {p.suffix!r} is not one of {suffixes}")
        if not p.stem.isdigit():
            raise InputFormatError(p, f"{what} file name {p.stem!r} is not a time stamp in nanoseconds")
        t = int(p.stem)
        if t in stamps:
            raise InputFormatError(p, f"duplicate {what} stamp {t}: {stamps[t].name} has it too")
        stamps[t] = p
    order = sorted(stamps)
    return np.array(order, dtype=np.int64), [stamps[t] for t in order]


# ---- poses.txt --------------------------------------------------------------------------------------------------


def _tum_rows(path: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """TUM lines 't x y z qx qy qz qw' -> stamps (ns) and (M, 4, 4) poses (quaternion Hamilton, scalar last)."""
    from scipy.spatial.transform import Rotation

    t = np.empty(len(lines), dtype=np.int64)
    vals = np.empty((len(lines), 7))
    for i, line in enumerate(lines):
        tok = line.split()
        if len(tok) != 8:
            raise InputFormatError(path, f"line {i + 1}: expected 8 numbers (t x y z qx qy qz qw), found {len(tok)}")
        t[i] = parse_stamp_ns(tok[0], path, f"line {i + 1}: time")
        try:
            vals[i] = np.array(tok[1:], dtype=float)
        except ValueError:
            raise InputFormatError(path, f"line {i + 1}: not a list of numbers") from None
        q = np.linalg.norm(vals[i, 3:])
        if not np.isfinite(vals[i]).all() or abs(q - 1.0) > 1e-3:
            raise InputFormatError(path, f"line {i + 1}: non-finite values or a quaternion of norm {q:.6f} (not 1)")
    check_increasing(t, path, "pose stamp")
    T = np.tile(np.eye(4), (len(lines), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(vals[:, 3:]).as_matrix()
    T[:, :3, 3] = vals[:, :3]
    return t, T


def read_rig_poses(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """poses.txt: KITTI form (12 numbers a line, one pose per scan: stamps None) or TUM form (8 numbers a line:
    stamps in ns and the poses); the form is that of the first line, and every line must have it."""
    path = Path(path)
    lines = [ln for ln in read_kitti_text(path, "poses file").splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise InputFormatError(path, "no poses")
    n = len(lines[0].split())
    if n == 12:
        return None, read_poses_txt(path)
    if n == 8:
        return _tum_rows(path, lines)
    raise InputFormatError(path, f"line 1: {n} numbers; KITTI poses have 12 (3x4), TUM poses 8 (t x y z qx qy qz qw)")


# ---- imu.csv and gnss.csv --------------------------------------------------------------------------------------


def _read_csv(path: Path, required: tuple[str, ...], optional: tuple[str, ...]) -> tuple[np.ndarray, dict]:
    """A CSV with a header line: the t_ns column as exact int64, the other named columns as float64."""
    lines = [ln for ln in read_kitti_text(path, "CSV file").splitlines() if ln.strip()]
    if not lines:
        raise InputFormatError(path, "empty file (a header line and one row per record expected)")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputFormatError(path, f"header has no column {', '.join(missing)} (needs {', '.join(required)})")
    if len(lines) < 2:
        raise InputFormatError(path, "no records after the header")
    cols = {c: header.index(c) for c in (*required, *optional) if c in header}
    t = np.empty(len(lines) - 1, dtype=np.int64)
    out = {c: np.empty(len(lines) - 1) for c in cols if c != "t_ns"}
    for i, line in enumerate(lines[1:]):
        tok = line.split(",")
        if len(tok) != len(header):
            raise InputFormatError(path, f"line {i + 2}: {len(tok)} fields, the header has {len(header)}")
        t[i] = parse_stamp_ns(tok[cols["t_ns"]], path, f"line {i + 2}: t_ns")
        for c, arr in out.items():
            try:
                arr[i] = float(tok[cols[c]])
            except ValueError:
                raise InputFormatError(path, f"line {i + 2}: {c} {tok[cols[c]].strip()!r} is not a number") from None
    check_increasing(t, path, "t_ns")
    return t, out


def read_imu_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """imu.csv -> stamps (ns), gyro (K, 3) rad/s and accel (K, 3) m/s^2 (REP 103 axes)."""
    path = Path(path)
    t, c = _read_csv(path, IMU_COLUMNS, ())
    gyro = np.stack([c["gx"], c["gy"], c["gz"]], -1)
    accel = np.stack([c["ax"], c["ay"], c["az"]], -1)
    if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
        raise InputFormatError(path, "non-finite IMU values")
    return t, gyro, accel


def read_gnss_csv(path: str | Path) -> dict[str, np.ndarray]:
    """gnss.csv -> t_ns, lat_deg, lon_deg, alt_m, cov_enu (F, 3, 3) m^2 and status (0 where not given)."""
    path = Path(path)
    t, c = _read_csv(path, GNSS_COLUMNS, GNSS_OPTIONAL)
    cov = np.zeros((len(t), 3, 3))
    for j, k in enumerate("enu"):
        cov[:, j, j] = c[f"var_{k}"]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        key = f"cov_{'enu'[a]}{'enu'[b]}"
        if key in c:
            cov[:, a, b] = cov[:, b, a] = c[key]
    finite = np.isfinite(cov).all(axis=(1, 2))
    if (np.linalg.eigvalsh(cov[finite]) <= 0).any():
        raise InputFormatError(path, "a fix's covariance is not positive definite (var_e/var_n/var_u > 0)")
    status = c["status"].astype(int) if "status" in c else np.zeros(len(t), dtype=int)
    return {"t_ns": t, "lat_deg": c["lat_deg"], "lon_deg": c["lon_deg"], "alt_m": c["alt_m"], "cov_enu": cov,
            "status": status}  # fmt: skip
