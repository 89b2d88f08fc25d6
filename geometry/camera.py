"""The camera model, once: pinhole + lens distortion, in two models (zenvio.sensors.CameraModel).

``model`` "radtan": radial-tangential, OpenCV k1 k2 p1 p2 (k3 = 0), as EuRoC.
``model`` "equidistant": Kannala-Brandt fisheye, k1 k2 k3 k4 as OpenCV's fisheye module and
Kalibr (TUM-VI): r = |(x, y)|, theta = atan(r),
theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), distorted
normalized = (theta_d / r) (x, y) (the identity as r -> 0), then K.

Every part of zenvio that maps between pixels and normalized image coordinates uses these
functions: the simulator's projection, the estimator's observations, the keyframes an agent
publishes, the keyframe database and the hub's merge problems.

``undistort`` has one rule for observations (``OBSERVATION_CRITERIA``: iterate until the
step is below 1e-12 or 30 iterations); OpenCV's default stops after 5 iterations without
checking convergence, which with EuRoC-like distortion (k1 = -0.28) leaves ~0.1 px at the
image corners. For the equidistant model the iteration is Newton's on theta
(``cv2.fisheye.undistortPoints`` with the same criteria: distort . undistort is exact to
~1e-13 px, as a Newton iteration of our own, and ~7x faster on 200 points); a pixel
outside the model's domain (no theta in [0, pi/2) makes it) undistorts to NaN.

Online intrinsics calibration (``intrinsics_vector``, ``camera_from_intrinsics``,
``distort_jacobian_intrinsics``, ``undistort_jacobian_intrinsics``) is radtan only.
"""
from __future__ import annotations

import cv2
import numpy as np

from zenvio.sensors import CAMERA_MODELS, CameraModel

OBSERVATION_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)


def _is_equidistant(cam: CameraModel) -> bool:
    if cam.model == "equidistant":
        return True
    if cam.model != "radtan":
        raise ValueError(f"camera model {cam.model!r}: expected one of {', '.join(CAMERA_MODELS)}")
    return False


def distort(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2) distorted pixels (the camera's model, module docstring)."""
    if _is_equidistant(cam):
        return _distort_equidistant(cam, xn)
    k1, k2, p1, p2 = cam.distortion
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=1)


def distort_jacobian(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2,2) d pixel / d normalized."""
    if _is_equidistant(cam):
        return _distort_jacobian_equidistant(cam, xn)
    k1, k2, p1, p2 = cam.distortion
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + k1 * r2 + k2 * r2 * r2
    drad = 2 * k1 + 4 * k2 * r2                     # d rad / d r2 * 2 (times x or y below)
    J = np.empty((len(xn), 2, 2))
    J[:, 0, 0] = rad + x * drad * x + 2 * p1 * y + p2 * 6 * x
    J[:, 0, 1] = x * drad * y + 2 * p1 * x + p2 * 2 * y
    J[:, 1, 0] = y * drad * x + p1 * 2 * x + 2 * p2 * y
    J[:, 1, 1] = rad + y * drad * y + p1 * 6 * y + 2 * p2 * x
    J[:, 0, :] *= cam.fx
    J[:, 1, :] *= cam.fy
    return J


def project(cam: CameraModel, p_FinC: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) with z > 0 (== cv2.projectPoints,
    cv2.fisheye.projectPoints for the equidistant model)."""
    return distort(cam, p_FinC[:, :2] / p_FinC[:, 2:3])


def undistort(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(M,2) distorted pixels -> (M,2) normalized undistorted coordinates: the one rule for
    observations (cv2.undistortPoints / cv2.fisheye.undistortPoints with
    OBSERVATION_CRITERIA; exact without distortion)."""
    equidistant = _is_equidistant(cam)
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    if equidistant:
        return _undistort_equidistant(cam, uv.reshape(-1, 2))
    if not any(cam.distortion):
        out = uv.reshape(-1, 2).copy()
        out[:, 0] = (out[:, 0] - cam.cx) / cam.fx
        out[:, 1] = (out[:, 1] - cam.cy) / cam.fy
        return out
    xn = cv2.undistortPoints(uv, cam.K, cam.dist_coeffs, None, None, None, OBSERVATION_CRITERIA)
    return xn.reshape(-1, 2)


def undistort_coarse(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(M,2) pixels -> (M,2) normalized with OpenCV's default iterations: only for the
    simulator's bounds and spawning rays (which carry margins, and whose worlds must stay
    as they were generated), never for an observation."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if _is_equidistant(cam):
        return cv2.fisheye.undistortPoints(uv, cam.K, cam.dist_coeffs).reshape(-1, 2)
    return cv2.undistortPoints(uv, cam.K, cam.dist_coeffs).reshape(-1, 2)


# ---------------------------------------------------------------------- equidistant
# Below r = 1e-4 the Jacobian's (1/r) ds/dr takes its series (first two terms: the next
# is O(r^4) ~ 1e-16, and it multiplies x x / r^2 <= 1): the closed form divides by r^2.
_SERIES_R = 1e-4
# A pixel whose undistortion does not distort back to it within this has no inverse
# (exact inverses come back within ~1e-13 px).
_INVERSE_TOL_PX = 1e-6


def _theta_poly(k, theta):
    """(theta_d / theta, d theta_d / d theta) of the Kannala-Brandt polynomial."""
    k1, k2, k3, k4 = k
    t2 = theta * theta
    return (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))),
            1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4))))


def _scale(cam: CameraModel, xn: np.ndarray):
    """r (M,), theta (M,), s = theta_d / r (M,; 1 at r = 0)."""
    x, y = xn[:, 0], xn[:, 1]
    r = np.hypot(x, y)
    theta = np.arctan(r)
    pos = r > 0
    atan_ratio = np.divide(theta, r, out=np.ones_like(r), where=pos)  # atan(r) / r
    return r, theta, atan_ratio * _theta_poly(cam.distortion, theta)[0]


def _distort_equidistant(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    _, _, s = _scale(cam, xn)
    return np.stack([cam.fx * (s * xn[:, 0]) + cam.cx, cam.fy * (s * xn[:, 1]) + cam.cy], axis=1)


def _distort_jacobian_equidistant(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """d (s x, s y) / d (x, y) = s I + g (x, y)(x, y)^T with g = (1/r) ds/dr
    = (theta_d'(theta) / (1 + r^2) - s) / r^2, then K."""
    x, y = xn[:, 0], xn[:, 1]
    r, theta, s = _scale(cam, xn)
    k1, k2, _, _ = cam.distortion
    r2 = r * r
    small = r < _SERIES_R
    dpoly = _theta_poly(cam.distortion, theta)[1]
    closed = np.divide(dpoly / (1.0 + r2) - s, r2, out=np.zeros_like(r), where=~small)
    # s = 1 + (k1 - 1/3) r^2 + (1/5 - k1 + k2) r^4 + O(r^6)
    series = 2.0 * (k1 - 1.0 / 3.0) + 4.0 * (0.2 - k1 + k2) * r2
    g = np.where(small, series, closed)
    J = np.empty((len(xn), 2, 2))
    J[:, 0, 0] = s + g * x * x
    J[:, 0, 1] = g * x * y
    J[:, 1, 0] = J[:, 0, 1]
    J[:, 1, 1] = s + g * y * y
    J[:, 0, :] *= cam.fx
    J[:, 1, :] *= cam.fy
    return J


def _undistort_equidistant(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """cv2.fisheye.undistortPoints (Newton's iteration on theta) with OBSERVATION_CRITERIA.

    A pixel the model cannot have made (theta_d beyond theta_d(pi/2), or past the first
    maximum of a non-monotonic polynomial: OpenCV then answers with a ray pointing the
    other way, or -1e6 where its iteration fails) gets NaN, so that nobody uses it: a
    result is kept only if it distorts back to its pixel (within _INVERSE_TOL_PX).
    """
    xn = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, None, None, None,
                                     OBSERVATION_CRITERIA).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(_distort_equidistant(cam, xn) - uv).max(axis=1) <= _INVERSE_TOL_PX)
    if bad.any():
        xn[bad] = np.nan
    return xn


# ---------------------------------------------------------------------- intrinsics
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")


def _require_radtan(cam: CameraModel, what: str) -> None:
    if _is_equidistant(cam):
        raise ValueError(f"{what}: online intrinsics calibration supports the radtan camera model only, "
                         f"not {cam.model!r}")


def intrinsics_vector(cam: CameraModel) -> np.ndarray:
    """(8,) zeta = (fx, fy, cx, cy, k1, k2, p1, p2) of a radtan camera (px, px, px, px, -)."""
    _require_radtan(cam, "intrinsics_vector")
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], dtype=float)


def camera_from_intrinsics(cam: CameraModel, zeta: np.ndarray) -> CameraModel:
    """A copy of the radtan ``cam`` (same image size) with the intrinsics zeta (8,)."""
    _require_radtan(cam, "camera_from_intrinsics")
    z = [float(v) for v in zeta]
    return CameraModel(cam.width, cam.height, z[0], z[1], z[2], z[3], tuple(z[4:8]))


def distort_jacobian_intrinsics(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2,8) d pixel / d zeta of h_dist (CI-VIO eq 12, radtan)."""
    _require_radtan(cam, "distort_jacobian_intrinsics")
    k1, k2, p1, p2 = cam.distortion
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    rad = 1.0 + k1 * r2 + k2 * r4
    xy2 = 2 * x * y
    xd = x * rad + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + p2 * xy2
    J = np.zeros((len(xn), 2, 8))
    J[:, 0, 0] = xd
    J[:, 1, 1] = yd
    J[:, 0, 2] = 1.0
    J[:, 1, 3] = 1.0
    J[:, 0, 4] = cam.fx * x * r2
    J[:, 0, 5] = cam.fx * x * r4
    J[:, 0, 6] = cam.fx * xy2
    J[:, 0, 7] = cam.fx * (r2 + 2 * x * x)
    J[:, 1, 4] = cam.fy * y * r2
    J[:, 1, 5] = cam.fy * y * r4
    J[:, 1, 6] = cam.fy * (r2 + 2 * y * y)
    J[:, 1, 7] = cam.fy * xy2
    return J


def undistort_jacobian_intrinsics(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized (= undistort(cam, uv)) -> (M,2,8) d undistort(uv; zeta) / d zeta.

    Implicit function theorem on h_dist(zeta, xn) = uv at fixed uv:
    d xn / d zeta = -J_dist^-1 d h_dist / d zeta.
    """
    return -np.linalg.solve(distort_jacobian(cam, xn), distort_jacobian_intrinsics(cam, xn))
