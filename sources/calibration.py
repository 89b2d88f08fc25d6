"""Calibration files of real datasets: ASL ``sensor.yaml`` (EuRoC, TUM-VI) and Kalibr
camchain-imucam YAML, read into zenvio.sensors types.

Every bad file is a ValueError naming the file and the key (a missing key, a wrong shape,
YAML that does not parse); a missing file is a FileNotFoundError naming the path. The
``%YAML:1.0`` first line of OpenCV-written files, which PyYAML rejects, is dropped, and
OpenCV's ``!!opencv-matrix`` tag reads as a plain mapping.

Frames: ASL's ``T_BS`` is the sensor S in the body frame B (T_StoB: p_B = R p_S + t);
Kalibr's ``T_cam_imu`` is the IMU in the camera frame (T_ItoC).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import yaml

from zenvio.sensors import CameraModel, ImuNoise

# distortion_model as written by ASL sensor.yaml and Kalibr -> CameraModel.model
_DISTORTION_MODELS = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant"}
# A calibrated rotation deviates from orthonormal by rounding only (EuRoC: ~1e-9); more is
# a wrong matrix, not rounding.
_ROTATION_TOL = 1e-4


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads OpenCV's ``!!opencv-matrix`` as a mapping (rows, cols, data)."""


_Loader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                        lambda loader, node: loader.construct_mapping(node, deep=True))


def load_yaml(path: str | Path) -> dict:
    """A YAML file as a dict, OpenCV's ``%YAML:1.0`` first line dropped.

    Raises FileNotFoundError (no such file), ValueError naming the file (YAML that does
    not parse, or whose top level is not a mapping).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.startswith("%YAML:"):
        # OpenCV's FileStorage writes "%YAML:1.0", not YAML's "%YAML 1.0" directive.
        # Keep the line count so PyYAML's line numbers stay those of the file.
        text = "\n" + text.split("\n", 1)[1] if "\n" in text else ""
    try:
        doc = yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(doc, dict):  # bad file content: a ValueError, as lifecycle.dispatch reports
        raise ValueError(f"{path}: expected a YAML mapping at the top level, got {type(doc).__name__}")
    return doc


def get_key(doc: dict, key: str, path: Path, where: str = ""):
    """``doc[key]``, or a ValueError naming the file and the (dotted) key."""
    if not isinstance(doc, dict) or key not in doc:
        raise ValueError(f"{path}: missing key {where + key!r}")
    return doc[key]


def numbers(value, n: int | None, path: Path, key: str) -> np.ndarray:
    """A flat list of finite numbers (n of them if given) as a float array, else ValueError."""
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key}: expected numbers, got {value!r}") from None
    if n is not None and a.size != n:
        raise ValueError(f"{path}: {key}: expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {key}: non-finite value in {value!r}")
    return a


def number(doc: dict, key: str, path: Path, positive: bool = True, where: str = "") -> float:
    """One finite (and, if asked, positive) number ``doc[key]``, else ValueError."""
    v = get_key(doc, key, path, where)
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {where + key}: expected a number, got {v!r}") from None
    if not math.isfinite(x) or (positive and x <= 0.0):
        raise ValueError(f"{path}: {where + key}: expected a {'positive ' if positive else ''}finite number, got {v!r}")
    return x


def transform(value, path: Path, key: str) -> np.ndarray:
    """A 4x4 rigid transform from an ASL mapping (rows, cols, data) or a list of 4 rows.

    The rotation block must be orthonormal up to rounding; it is returned projected onto
    SO(3), so that downstream products stay rotations.
    """
    if isinstance(value, dict):
        data = get_key(value, "data", path, key + ".")
        rows, cols = value.get("rows", 4), value.get("cols", 4)
        if (rows, cols) != (4, 4):
            raise ValueError(f"{path}: {key}: expected a 4x4 matrix, got rows {rows!r}, cols {cols!r}")
        value = data
    T = numbers(value, 16, path, key).reshape(4, 4)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{path}: {key}: last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > _ROTATION_TOL or np.linalg.det(R) <= 0.0:
        raise ValueError(f"{path}: {key}: the rotation block is not a rotation "
                         f"(|R^T R - I| = {err:.2g}, det {np.linalg.det(R):.4g})")
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _camera_model(path: Path, where: str, camera_model, distortion_model, coeffs_key: str, coeffs,
                  intrinsics, resolution) -> CameraModel:
    if camera_model != "pinhole":
        raise ValueError(f"{path}: {where}camera_model: {camera_model!r} is not supported (pinhole only)")
    if distortion_model not in _DISTORTION_MODELS:
        raise ValueError(f"{path}: {where}distortion_model: {distortion_model!r}, expected one of "
                         f"{', '.join(_DISTORTION_MODELS)}")
    fx, fy, cx, cy = numbers(intrinsics, 4, path, where + "intrinsics")
    res = numbers(resolution, 2, path, where + "resolution")
    if np.any(res <= 0) or np.any(res != np.round(res)):
        raise ValueError(f"{path}: {where}resolution: expected two positive integers [width, height], "
                         f"got {resolution!r}")
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{path}: {where}intrinsics: focal lengths must be positive, got {intrinsics!r}")
    dist = numbers(coeffs, 4, path, where + coeffs_key)
    return CameraModel(int(res[0]), int(res[1]), float(fx), float(fy), float(cx), float(cy),
                       tuple(float(d) for d in dist), _DISTORTION_MODELS[distortion_model])


@dataclass(frozen=True)
class AslCamera:
    """A camera's ASL sensor.yaml: model, T_CtoB (4, 4) (its T_BS), rate_hz (None if absent)."""

    model: CameraModel
    T_CtoB: np.ndarray
    rate_hz: float | None


@dataclass(frozen=True)
class AslImu:
    """The IMU's ASL sensor.yaml: noise densities, T_ItoB (4, 4) (its T_BS), rate_hz (None if absent)."""

    noise: ImuNoise
    T_ItoB: np.ndarray
    rate_hz: float | None


def _rate(doc: dict, path: Path) -> float | None:
    return number(doc, "rate_hz", path) if "rate_hz" in doc else None


def read_asl_camera(path: str | Path) -> AslCamera:
    """An ASL camera ``sensor.yaml`` (camera_model pinhole, intrinsics [fu, fv, cu, cv],
    resolution [w, h], distortion_model radial-tangential | equidistant,
    distortion_coefficients (4), T_BS, rate_hz)."""
    path = Path(path)
    doc = load_yaml(path)
    g = partial(get_key, doc, path=path)
    model = _camera_model(path, "", g("camera_model"), g("distortion_model"), "distortion_coefficients",
                          g("distortion_coefficients"), g("intrinsics"), g("resolution"))
    return AslCamera(model, transform(g("T_BS"), path, "T_BS"), _rate(doc, path))


def read_asl_imu(path: str | Path) -> AslImu:
    """An ASL IMU ``sensor.yaml`` (gyroscope_noise_density, gyroscope_random_walk,
    accelerometer_noise_density, accelerometer_random_walk in Kalibr units; T_BS; rate_hz)."""
    path = Path(path)
    doc = load_yaml(path)
    noise = ImuNoise(gyro_white=number(doc, "gyroscope_noise_density", path),
                     gyro_walk=number(doc, "gyroscope_random_walk", path),
                     accel_white=number(doc, "accelerometer_noise_density", path),
                     accel_walk=number(doc, "accelerometer_random_walk", path))
    return AslImu(noise, transform(get_key(doc, "T_BS", path), path, "T_BS"), _rate(doc, path))


@dataclass(frozen=True)
class KalibrCamera:
    """One camera of a Kalibr camchain-imucam file: model, T_ItoC (4, 4) (its T_cam_imu),
    timeshift_s (its timeshift_cam_imu: t_imu = t_cam + shift; 0 if absent)."""

    model: CameraModel
    T_ItoC: np.ndarray
    timeshift_s: float


def read_kalibr_camera(path: str | Path, camera: str = "cam0") -> KalibrCamera:
    """Camera ``camera`` of a Kalibr camchain-imucam YAML (camera_model, intrinsics,
    distortion_model radtan | equidistant, distortion_coeffs, resolution, T_cam_imu,
    timeshift_cam_imu)."""
    path = Path(path)
    doc = load_yaml(path)
    cam = get_key(doc, camera, path)
    if not isinstance(cam, dict):
        raise ValueError(f"{path}: {camera}: expected a mapping, got {cam!r}")
    w = camera + "."
    g = partial(get_key, cam, path=path, where=w)
    dm = g("distortion_model")
    if dm == "none":
        # Kalibr's undistorted pinhole: no coefficients.
        dm, coeffs = "radtan", cam.get("distortion_coeffs") or [0.0] * 4
    else:
        coeffs = g("distortion_coeffs")
    model = _camera_model(path, w, g("camera_model"), dm, "distortion_coeffs", coeffs,
                          g("intrinsics"), g("resolution"))
    shift = number(cam, "timeshift_cam_imu", path, positive=False, where=w) if "timeshift_cam_imu" in cam else 0.0
    return KalibrCamera(model, transform(g("T_cam_imu"), path, w + "T_cam_imu"), shift)
