"""Camera model helpers: undistortion (OpenCV), radtan distortion and its Jacobian.

Observations are used in normalized coordinates.  Pixel noise sigma_px maps into
normalized coordinates through the distortion-and-intrinsics Jacobian J = dz_px/dz_n
(2x2 per point; for an undistorted pinhole J = diag(fx, fy), i.e. the noise is scaled by
1/f).  We *whiten* every observation with W = J / sigma_px, so all updates see unit
noise: r_w = W (z_n - h(x)), H_w = W H.
"""
from __future__ import annotations

import cv2
import numpy as np

from protocol.sensors import CameraModel

# Default OpenCV undistortion stops after 5 iterations without checking convergence;
# with EuRoC-like distortion (k1 = -0.28) that leaves ~0.1 px error at the corners.
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)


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


def undistort(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(M,2) distorted pixels -> (M,2) normalized coordinates (cv2.undistortPoints)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    if not any(cam.distortion):
        out = uv.reshape(-1, 2).copy()
        out[:, 0] = (out[:, 0] - cam.cx) / cam.fx
        out[:, 1] = (out[:, 1] - cam.cy) / cam.fy
        return out
    xn = cv2.undistortPoints(uv, cam.K, cam.dist_coeffs, None, None, None, _CRITERIA)
    return xn.reshape(-1, 2)


def whitening(cam: CameraModel, xn: np.ndarray, sigma_px: float) -> np.ndarray:
    """(M,2,2) W with W^T W = inverse covariance of a normalized observation."""
    return distort_jacobian(cam, xn) / sigma_px
