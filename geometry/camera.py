"""The camera model, once: pinhole + radial-tangential distortion (OpenCV k1 k2 p1 p2, k3 = 0).

Every part of zenvio that maps between pixels and normalized image coordinates uses these
functions: the simulator's projection, the estimator's observations, the keyframes an agent
publishes, the keyframe database and the hub's merge problems. The camera's parameters are
zenvio.sensors.CameraModel.

``undistort`` has one rule for observations (``OBSERVATION_CRITERIA``: iterate until the
step is below 1e-12 or 30 iterations); OpenCV's default stops after 5 iterations without
checking convergence, which with EuRoC-like distortion (k1 = -0.28) leaves ~0.1 px at the
image corners.
"""
from __future__ import annotations

import cv2
import numpy as np

from zenvio.sensors import CameraModel

OBSERVATION_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)


def distort(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2) distorted pixels (radial-tangential k1 k2 p1 p2)."""
    k1, k2, p1, p2 = cam.distortion
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=1)


def distort_jacobian(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2,2) d pixel / d normalized."""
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
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) with z > 0 (== cv2.projectPoints)."""
    return distort(cam, p_FinC[:, :2] / p_FinC[:, 2:3])


def undistort(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(M,2) distorted pixels -> (M,2) normalized undistorted coordinates
    (cv2.undistortPoints; exact without distortion)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    if not any(cam.distortion):
        out = uv.reshape(-1, 2).copy()
        out[:, 0] = (out[:, 0] - cam.cx) / cam.fx
        out[:, 1] = (out[:, 1] - cam.cy) / cam.fy
        return out
    xn = cv2.undistortPoints(uv, cam.K, cam.dist_coeffs, None, None, None, OBSERVATION_CRITERIA)
    return xn.reshape(-1, 2)




def undistort_coarse(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(M,2) pixels -> (M,2) normalized with OpenCV's default 5 iterations: only for the
    simulator's bounds and spawning rays (which carry margins, and whose worlds must stay
    as they were generated), never for an observation."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(uv, cam.K, cam.dist_coeffs).reshape(-1, 2)

# ---------------------------------------------------------------------- intrinsics
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")


def intrinsics_vector(cam: CameraModel) -> np.ndarray:
    """(8,) zeta = (fx, fy, cx, cy, k1, k2, p1, p2) of a radtan camera (px, px, px, px, -)."""
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], dtype=float)


def camera_from_intrinsics(cam: CameraModel, zeta: np.ndarray) -> CameraModel:
    """A copy of ``cam`` (same image size) with the intrinsics zeta (8,)."""
    z = [float(v) for v in zeta]
    return CameraModel(cam.width, cam.height, z[0], z[1], z[2], z[3], tuple(z[4:8]))


def distort_jacobian_intrinsics(cam: CameraModel, xn: np.ndarray) -> np.ndarray:
    """(M,2) normalized -> (M,2,8) d pixel / d zeta of h_dist (CI-VIO eq 12, radtan)."""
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
