"""Camera model helpers: undistortion (OpenCV), radtan distortion and its Jacobians.

Observations are used in normalized coordinates.  Pixel noise sigma_px maps into
normalized coordinates through the distortion-and-intrinsics Jacobian J = dz_px/dz_n
(2x2 per point; for an undistorted pinhole J = diag(fx, fy), i.e. the noise is scaled by
1/f).  We *whiten* every observation with W = J / sigma_px, so all updates see unit
noise: r_w = W (z_n - h(x)), H_w = W H.
"""
from __future__ import annotations

import cv2
import numpy as np

from zenvio.sensors import CameraModel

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


def whitened_intrinsics_jacobian(cam: CameraModel, z_n: np.ndarray, sigma_px: float) -> np.ndarray:
    """(M,2,8) whitened Jacobian dh_dist/dzeta / sigma (CI-VIO eq 12) at z_n (M,2).

    z_n: the PREDICTED normalized projections (from the state), not the observations.
    Used with the raw-pixel residual of pixel_residual_system.  Equivalently, for the
    normalized residual W (undistort(uv; zeta_hat) - z_n) with W = J_dist / sigma, the
    implicit function theorem gives d undistort/d zeta = -J_dist^-1 dh_dist/dzeta
    (undistort_jacobian_intrinsics) and the J_dist^-1 cancels against W: the same block.
    Evaluated at the observation instead, dh/dfx = x_d would contain the pixel noise,
    which correlates H with r (errors-in-variables) and biases f upward by ~sigma^2/f per
    observation (measured: +30..45 px in 20 s of slow motion, NEES ~100 for 8 dof).
    """
    return distort_jacobian_intrinsics(cam, z_n) / sigma_px


def pixel_residual_system(cam: CameraModel, xn: np.ndarray, z_res: np.ndarray, z_lin: np.ndarray,
                          sigma_px: float):
    """Raw-pixel residual and pixel Jacobian used when intrinsics are calibrated online.

    xn (M,2): observations undistorted with ``cam`` (so distort(cam, xn) = the raw pixels
    uv exactly, cv2 tight criteria); z_res / z_lin (M,2): predicted normalized projections
    at the current estimate / the linearization point.  Returns r (M,2) = (uv - h_dist(
    zeta, z_res)) / sigma (CI-VIO eq 12) and W (M,2,2) = J_dist(z_lin) / sigma, to be used
    like the whitening: H = W dz_n/dx.  Why pixels here: the normalized whitening
    W = J_dist(xn_observed) depends on the noisy observation; with distortion that noise
    correlates with the zeta Jacobian and biases the focal length (measured +11 px in a
    20 s slow run with EuRoC-like distortion at f = 400); in pixels it is unbiased.
    With the option off the normalized path is used unchanged.
    """
    uv = distort(cam, xn)
    r = (uv - distort(cam, z_res)) / sigma_px
    return r, distort_jacobian(cam, z_lin) / sigma_px
