"""A camera + LiDAR + IMU rig's calibration in one naming scheme, read from and written to the formats users
have: the project's rig.yaml, KITTI's raw calibration files, ROS CameraInfo YAML (camera_calibration_parsers)
and Kalibr camchain YAML.

The record (``CameraRig``): image size, pinhole intrinsics K, distortion (model and coefficients, OpenCV order)
and the extrinsics as ``T_a_b`` (4x4, maps points from frame b into frame a): T_cam_lidar, T_lidar_imu,
T_cam_imu; any two give the third, and three given must agree. The pipeline projects LiDAR points with
K · T_cam_lidar[:3] into the undistorted image, which for a KITTI drive is exactly the devkit's
P_rect_02 · R_rect_00 · T_cam0_velo (reference.md §1): KITTI's rectified camera 2 is the pinhole K = P_rect_02[:, :3]
with T_cam_lidar = shift(K^-1 P_rect_02[:, 3]) · R_rect_00 · T_cam0_velo_unrect.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from adi_prep.base import rigid, so3
from adi_prep.readers.calib import RAW_CALIB_FILES, load_raw_calib, write_calib_file
from adi_prep.readers.errors import InputFormatError, read_kitti_text

#: distortion models and their coefficient counts (OpenCV order: k1 k2 p1 p2 [k3 [k4 k5 k6]]; fisheye k1..k4)
DISTORTION_MODELS = {"none": (0,), "plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
#: the formats `adi-prep calib convert` reads and writes
CALIB_FORMATS = ("rig", "kitti", "ros", "kalibr")
RIG_FORMAT = "rig/1"
#: extrinsics agree when they differ by less than this much (m, rad)
EXTRINSICS_TOL = (1e-3, 1e-4)


@dataclass(frozen=True)
class CameraRig:
    """One camera, a LiDAR and an IMU: intrinsics, distortion and the extrinsics known (None: not given)."""

    width: int
    height: int
    K: np.ndarray
    distortion_model: str = "none"
    D: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_cam_lidar: np.ndarray | None = None
    T_lidar_imu: np.ndarray | None = None
    T_cam_imu: np.ndarray | None = None
    name: str = "camera"

    def projection(self) -> np.ndarray:
        """The 3x4 LiDAR -> undistorted-pixel matrix K · T_cam_lidar[:3]."""
        if self.T_cam_lidar is None:
            raise ValueError("the rig has no T_cam_lidar: points cannot be projected")
        return self.K @ self.T_cam_lidar[:3]


def _disagreement(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two rigid transforms."""
    D = rigid.invert(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(so3.angle(D[:3, :3]))


def complete_extrinsics(rig: CameraRig, where: str) -> CameraRig:
    """The rig with its third extrinsic derived from two (T_cam_imu = T_cam_lidar · T_lidar_imu); three given
    must agree within EXTRINSICS_TOL."""
    cl, li, ci = rig.T_cam_lidar, rig.T_lidar_imu, rig.T_cam_imu
    if cl is not None and li is not None:
        derived = cl @ li
        if ci is not None:
            dt, dr = _disagreement(ci, derived)
            if dt > EXTRINSICS_TOL[0] or dr > EXTRINSICS_TOL[1]:
                raise InputFormatError(
                    where,
                    f"T_cam_imu disagrees with T_cam_lidar · T_lidar_imu by {dt * 1000:.1f} mm and "
                    f"{np.degrees(dr):.3f} deg: give two of the three",
                )
        return replace(rig, T_cam_imu=derived)
    if cl is not None and ci is not None:
        return replace(rig, T_lidar_imu=rigid.invert(cl) @ ci)
    if li is not None and ci is not None:
        return replace(rig, T_cam_lidar=ci @ rigid.invert(li))
    return rig


def check_rig(rig: CameraRig, where: str) -> CameraRig:
    """The rig checked (positive size and focal lengths, a known distortion model with its coefficient count,
    rigid extrinsics) and completed (complete_extrinsics)."""
    if rig.width <= 0 or rig.height <= 0:
        raise InputFormatError(where, f"image size {rig.width}x{rig.height} is not positive")
    K = np.asarray(rig.K, float)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]):
        raise InputFormatError(where, f"K is not a 3x3 pinhole matrix with positive focal lengths: {K.tolist()}")
    if rig.distortion_model not in DISTORTION_MODELS:
        raise InputFormatError(
            where, f"distortion model {rig.distortion_model!r} is not one of {sorted(DISTORTION_MODELS)}"
        )
    if len(rig.D) not in DISTORTION_MODELS[rig.distortion_model]:
        raise InputFormatError(
            where,
            f"{rig.distortion_model} takes {DISTORTION_MODELS[rig.distortion_model]} coefficients, got {len(rig.D)}",
        )
    for name in ("T_cam_lidar", "T_lidar_imu", "T_cam_imu"):
        T = getattr(rig, name)
        if T is None:
            continue
        T = np.asarray(T, float)
        ok = (
            T.shape == (4, 4)
            and np.allclose(T[3], [0, 0, 0, 1])
            and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
        )
        if not ok or np.linalg.det(T[:3, :3]) <= 0:
            raise InputFormatError(where, f"{name} is not a rigid 4x4 transform")
    return complete_extrinsics(rig, where)


# ---- KITTI raw calibration files (a date folder) -------------------------------------------------------------


def rig_from_kitti(date_dir: str | Path, cam: int = 2) -> CameraRig:
    """Camera ``cam`` of a KITTI date folder as the rectified pinhole the devkit projects into."""
    calib = load_raw_calib(date_dir)
    P = calib.P_rect(cam)
    K = P[:, :3].copy()
    shift = np.eye(4)
    shift[:3, 3] = np.linalg.solve(K, P[:, 3])
    T_cam_lidar = shift @ calib.R_rect_00 @ calib.T_cam0_velo_unrect
    h, w = calib.image_size(cam)
    rig = CameraRig(w, h, K, "none", np.zeros(0), T_cam_lidar, calib.T_velo_imu, None, f"kitti_cam{cam}")
    return check_rig(rig, str(date_dir))


def write_kitti(rig: CameraRig, date_dir: str | Path) -> list[Path]:
    """The three KITTI calibration files of a rig, for images already undistorted: the camera becomes the
    rectified camera 2 (P_rect_02 = [K | 0], R_rect_00 = I, calib_velo_to_cam = T_cam_lidar). KITTI's layout
    names four cameras; a one-camera rig is written as each of them."""
    if rig.T_cam_lidar is None or rig.T_lidar_imu is None:
        raise ValueError("KITTI calibration files need T_cam_lidar and T_lidar_imu (or T_cam_imu) of the rig")
    date_dir = Path(date_dir)
    date_dir.mkdir(parents=True, exist_ok=True)
    P = np.hstack([rig.K, np.zeros((3, 1))])
    cam: dict[str, Any] = {"calib_time": "written by adi-prep calib convert", "corner_dist": 0.0}
    for i in range(4):
        cam.update({
            f"S_0{i}": [rig.width, rig.height], f"K_0{i}": rig.K, f"D_0{i}": np.zeros(5), f"R_0{i}": np.eye(3),
            f"T_0{i}": np.zeros(3), f"S_rect_0{i}": [rig.width, rig.height], f"R_rect_0{i}": np.eye(3),
            f"P_rect_0{i}": P,
        })  # fmt: skip
    paths = [date_dir / f for f in RAW_CALIB_FILES]
    write_calib_file(paths[0], cam)
    write_calib_file(paths[1], {"R": rig.T_cam_lidar[:3, :3], "T": rig.T_cam_lidar[:3, 3]})
    write_calib_file(paths[2], {"R": rig.T_lidar_imu[:3, :3], "T": rig.T_lidar_imu[:3, 3]})
    return paths


# ---- YAML formats --------------------------------------------------------------------------------------------


def _load_yaml(path: Path) -> dict:
    """A YAML file's top-level mapping; a YAML syntax error or another top level names the file."""
    from ruamel.yaml import YAML, YAMLError

    text = read_kitti_text(path, "calibration YAML")
    if text.startswith("%YAML:1.0"):  # OpenCV FileStorage header (old camera_calibration output)
        text = text.split("\n", 1)[1]
    try:
        data = YAML(typ="safe", pure=True).load(text)
    except YAMLError as exc:
        raise InputFormatError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputFormatError(path, "the YAML's top level is not a mapping")
    return data


def _dump_yaml(data: dict, path: Path) -> None:
    """Write a mapping as block YAML, short numeric lists in flow style."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe", pure=True)
    yaml.default_flow_style = None
    with open(path, "w") as f:
        yaml.dump(data, f)


def _matrix(value: Any, shape: tuple[int, ...], what: str, path: Path) -> np.ndarray:
    """A YAML list (nested or flat, or ROS's {rows, cols, data}) as a float array of a given shape."""
    if isinstance(value, dict) and "data" in value:
        value = value["data"]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputFormatError(path, f"{what} is not a list of numbers") from None
    if arr.size != int(np.prod(shape)) or not np.isfinite(arr).all():
        raise InputFormatError(
            path, f"{what} has {arr.size} values, a {'x'.join(map(str, shape))} matrix needs {int(np.prod(shape))}"
        )
    return arr.reshape(shape)


def _key(data: dict, key: str, path: Path, what: str = "") -> Any:
    """data[key], or an error naming the file and the missing key."""
    if key not in data:
        raise InputFormatError(path, f"no '{key}'{' in ' + what if what else ''}")
    return data[key]


def _list(a: np.ndarray) -> list:
    """A numpy array as nested Python floats (for YAML)."""
    return np.asarray(a, float).tolist()


def read_rig_yaml(path: str | Path) -> CameraRig:
    """The project's rig.yaml (docs/own_data.md)."""
    path = Path(path)
    data = _load_yaml(path)
    if data.get("format") != RIG_FORMAT:
        raise InputFormatError(path, f"not a rig.yaml (format: {data.get('format')!r}, expected {RIG_FORMAT!r})")
    cam = _key(data, "camera", path)
    dist = cam.get("distortion", {"model": "none", "coefficients": []})
    ext = data.get("extrinsics", {}) or {}
    T = {k: _matrix(v, (4, 4), k, path) for k, v in ext.items() if k in ("T_cam_lidar", "T_lidar_imu", "T_cam_imu")}
    unknown = sorted(set(ext) - set(T))
    if unknown:
        raise InputFormatError(path, f"unknown extrinsics {unknown} (T_cam_lidar, T_lidar_imu, T_cam_imu)")
    rig = CameraRig(
        int(_key(cam, "width", path, "camera")),
        int(_key(cam, "height", path, "camera")),
        _matrix(_key(cam, "K", path, "camera"), (3, 3), "camera.K", path),
        str(dist.get("model", "none")),
        np.asarray(dist.get("coefficients", []), float),
        name=str(cam.get("name", "camera")),
        **T,
    )
    return check_rig(rig, str(path))


@dataclass(frozen=True)
class Rectification:
    """A rectified rig's projection (rig.yaml ``rectification``): images already rectified, points projected with
    P_rect · R_rect · T_cam_lidar as the devkit does (reference.md §1); a KITTI drive keeps its exact numbers."""

    P_rect: np.ndarray  # (3, 4)
    R_rect: np.ndarray  # (3, 3)


def read_rectification(path: str | Path) -> Rectification | None:
    """The optional ``rectification: {P_rect: 3x4, R_rect: 3x3}`` of a rig.yaml (None when absent); a rig with it
    must have no distortion (its images are rectified already)."""
    path = Path(path)
    data = _load_yaml(path)
    rect = data.get("rectification")
    if rect is None:
        return None
    if not isinstance(rect, dict):
        raise InputFormatError(path, "rectification is not a mapping with P_rect and R_rect")
    P = _matrix(_key(rect, "P_rect", path, "rectification"), (3, 4), "rectification.P_rect", path)
    R = _matrix(_key(rect, "R_rect", path, "rectification"), (3, 3), "rectification.R_rect", path)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) <= 0:
        raise InputFormatError(path, "rectification.R_rect is not a rotation")
    dist = (data.get("camera") or {}).get("distortion") or {}
    if str(dist.get("model", "none")) != "none":
        raise InputFormatError(path, "a rectification is given for images with distortion: rectified images have none")
    return Rectification(P, R)


#: the frames a rig folder's poses.txt may hold poses of (rig.yaml ``poses_frame``)
POSES_FRAMES = ("imu", "lidar")


def read_poses_frame(path: str | Path) -> str:
    """rig.yaml's ``poses_frame``: whose poses T_world<-frame a rig folder's poses.txt holds (imu by default)."""
    path = Path(path)
    frame = str(_load_yaml(path).get("poses_frame", "imu"))
    if frame not in POSES_FRAMES:
        raise InputFormatError(path, f"poses_frame {frame!r} is not one of {POSES_FRAMES}")
    return frame


def read_gnss_lever_arm(path: str | Path) -> tuple[float, float, float]:
    """rig.yaml's ``gnss_lever_arm``: IMU -> GNSS antenna (m) in the IMU axes (x fwd, y left, z up); 0 if absent."""
    path = Path(path)
    value = _load_yaml(path).get("gnss_lever_arm")
    if value is None:
        return (0.0, 0.0, 0.0)
    x, y, z = _matrix(value, (3,), "gnss_lever_arm", path)
    return (float(x), float(y), float(z))


def write_rig_yaml(
    rig: CameraRig,
    path: str | Path,
    rectification: Rectification | None = None,
    gnss_lever_arm: tuple[float, float, float] | None = None,
) -> Path:
    """rig.yaml of a rig (the extrinsics it knows; a rectification and the GNSS lever arm where given)."""
    data: dict[str, Any] = {
        "format": RIG_FORMAT,
        "camera": {
            "name": rig.name,
            "width": rig.width,
            "height": rig.height,
            "model": "pinhole",
            "K": _list(rig.K),
            "distortion": {"model": rig.distortion_model, "coefficients": _list(rig.D)},
        },
        "extrinsics": {k: _list(getattr(rig, k)) for k in _independent_extrinsics(rig)},
    }
    if rectification is not None:
        data["rectification"] = {"P_rect": _list(rectification.P_rect), "R_rect": _list(rectification.R_rect)}
    if gnss_lever_arm is not None:
        data["gnss_lever_arm"] = [float(v) for v in gnss_lever_arm]
    _dump_yaml(data, Path(path))
    return Path(path)


def _independent_extrinsics(rig: CameraRig) -> list[str]:
    """The extrinsics to write: two when the rig knows all three (the third is derived on reading)."""
    known = [k for k in ("T_cam_lidar", "T_lidar_imu", "T_cam_imu") if getattr(rig, k) is not None]
    return known[:2]


def read_ros_camera_info(path: str | Path) -> CameraRig:
    """A ROS CameraInfo YAML (camera_calibration_parsers: image_width, camera_matrix, distortion_model ...);
    intrinsics only, ROS has no extrinsics there."""
    path = Path(path)
    data = _load_yaml(path)
    D = _flat(data, "distortion_coefficients", path)
    model = str(data.get("distortion_model", "plumb_bob")) if np.any(D) else "none"
    if model == "none":
        D = np.zeros(0)
    rig = CameraRig(
        int(_key(data, "image_width", path)),
        int(_key(data, "image_height", path)),
        _matrix(_key(data, "camera_matrix", path), (3, 3), "camera_matrix", path),
        model,
        D,
        name=str(data.get("camera_name", "camera")),
    )
    return check_rig(rig, str(path))


def _flat(data: dict, key: str, path: Path) -> np.ndarray:
    """A list of any length (or ROS's {rows, cols, data}) as a flat float array."""
    value = _key(data, key, path)
    if isinstance(value, dict):
        value = value.get("data", [])
    try:
        return np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputFormatError(path, f"{key} is not a list of numbers") from None


def write_ros_camera_info(rig: CameraRig, path: str | Path) -> Path:
    """A ROS CameraInfo YAML of the rig's camera (R = I, P = [K | 0])."""
    D = rig.D if rig.distortion_model != "none" else np.zeros(5)
    data = {
        "image_width": rig.width,
        "image_height": rig.height,
        "camera_name": rig.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": _list(rig.K.reshape(-1))},
        "distortion_model": "plumb_bob" if rig.distortion_model == "none" else rig.distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": _list(D)},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": _list(np.eye(3).reshape(-1))},
        "projection_matrix": {"rows": 3, "cols": 4, "data": _list(np.hstack([rig.K, np.zeros((3, 1))]).reshape(-1))},
    }
    _dump_yaml(data, Path(path))
    return Path(path)


#: Kalibr distortion names -> (the record's model, coefficients mapped to OpenCV order)
_KALIBR_TO_MODEL = {"radtan": "plumb_bob", "equidistant": "equidistant", "none": "none"}


def read_kalibr_camchain(path: str | Path, camera: str = "cam0") -> CameraRig:
    """One camera of a Kalibr camchain YAML (camera_model pinhole; intrinsics [fu, fv, pu, pv]; radtan
    [k1, k2, r1, r2] = OpenCV's [k1, k2, p1, p2], equidistant [k1..k4]; T_cam_imu when calibrated with an IMU)."""
    path = Path(path)
    data = _load_yaml(path)
    cam = _key(data, camera, path)
    if cam.get("camera_model", "pinhole") != "pinhole":
        raise InputFormatError(path, f"{camera}: camera_model {cam.get('camera_model')!r} is not read (only pinhole)")
    fu, fv, pu, pv = _matrix(_key(cam, "intrinsics", path, camera), (4,), f"{camera}.intrinsics", path)
    dist = str(cam.get("distortion_model", "none"))
    if dist not in _KALIBR_TO_MODEL:
        raise InputFormatError(path, f"{camera}: distortion_model {dist!r} is not one of {sorted(_KALIBR_TO_MODEL)}")
    D = np.asarray(cam.get("distortion_coeffs", []), float)
    w, h = _matrix(_key(cam, "resolution", path, camera), (2,), f"{camera}.resolution", path)
    T = _matrix(cam["T_cam_imu"], (4, 4), f"{camera}.T_cam_imu", path) if "T_cam_imu" in cam else None
    K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1.0]])
    rig = CameraRig(int(w), int(h), K, _KALIBR_TO_MODEL[dist], D, T_cam_imu=T, name=camera)
    return check_rig(rig, str(path))


def write_kalibr_camchain(rig: CameraRig, path: str | Path) -> Path:
    """A Kalibr camchain YAML with the rig's camera as cam0 (plumb_bob with k3 = 0 as radtan)."""
    model = {"plumb_bob": "radtan", "equidistant": "equidistant", "none": "radtan"}.get(rig.distortion_model)
    D = rig.D if rig.distortion_model != "none" else np.zeros(4)
    if model is None or (rig.distortion_model == "plumb_bob" and len(D) == 5 and D[4] != 0):
        raise ValueError(f"Kalibr has no model for {rig.distortion_model} with coefficients {D.tolist()}")
    cam: dict[str, Any] = {
        "camera_model": "pinhole",
        "intrinsics": [float(rig.K[0, 0]), float(rig.K[1, 1]), float(rig.K[0, 2]), float(rig.K[1, 2])],
        "distortion_model": model,
        "distortion_coeffs": _list(D[:4]),
        "resolution": [rig.width, rig.height],
    }
    if rig.T_cam_imu is not None:
        cam["T_cam_imu"] = _list(rig.T_cam_imu)
    _dump_yaml({"cam0": cam}, Path(path))
    return Path(path)


def detect_format(path: str | Path) -> str:
    """Which calibration format a path holds: a folder with KITTI's files, or a YAML of one of the others."""
    path = Path(path)
    if path.is_dir():
        if (path / RAW_CALIB_FILES[0]).is_file():
            return "kitti"
        raise InputFormatError(path, f"a folder without {RAW_CALIB_FILES[0]}: not KITTI calibration")
    data = _load_yaml(path)
    if data.get("format") == RIG_FORMAT:
        return "rig"
    if "camera_matrix" in data:
        return "ros"
    if any(isinstance(v, dict) and "intrinsics" in v for v in data.values()):
        return "kalibr"
    raise InputFormatError(path, f"not a rig.yaml, ROS CameraInfo or Kalibr camchain YAML (keys: {sorted(data)[:8]})")


def read_rig(path: str | Path, fmt: str | None = None, camera: str = "2") -> CameraRig:
    """A rig from any of CALIB_FORMATS (detected when fmt is None); ``camera``: KITTI's camera number or
    Kalibr's camera name."""
    fmt = fmt or detect_format(path)
    if fmt == "kitti":
        return rig_from_kitti(path, int(camera) if camera.isdigit() else 2)
    if fmt == "rig":
        return read_rig_yaml(path)
    if fmt == "ros":
        return read_ros_camera_info(path)
    if fmt == "kalibr":
        return read_kalibr_camchain(path, camera if not camera.isdigit() else "cam0")
    raise ValueError(f"format must be one of {CALIB_FORMATS}, got {fmt!r}")


def write_rig(rig: CameraRig, path: str | Path, fmt: str) -> list[Path]:
    """Write a rig in one of CALIB_FORMATS (kitti: a folder of three files; the others: one YAML file)."""
    if fmt == "kitti":
        return write_kitti(rig, path)
    writers = {"rig": write_rig_yaml, "ros": write_ros_camera_info, "kalibr": write_kalibr_camchain}
    if fmt not in writers:
        raise ValueError(f"format must be one of {CALIB_FORMATS}, got {fmt!r}")
    return [writers[fmt](rig, path)]
