"""The estimator's observation noise: whitening, and the raw-pixel residual of online intrinsics.

Observations are used in normalized coordinates (zenvio.geometry.camera).  Pixel noise
sigma_px maps into normalized coordinates through the distortion-and-intrinsics Jacobian
J = dz_px/dz_n (2x2 per point; for an undistorted pinhole J = diag(fx, fy), i.e. the noise
is scaled by 1/f).  We *whiten* every observation with W = J / sigma_px, so all updates see
unit noise: r_w = W (z_n - h(x)), H_w = W H.
"""
from __future__ import annotations

import numpy as np

from zenvio.geometry.camera import distort, distort_jacobian, distort_jacobian_intrinsics
from zenvio.sensors import CameraModel


def whitening(cam: CameraModel, xn: np.ndarray, sigma_px: float) -> np.ndarray:
    """(M,2,2) W with W^T W = inverse covariance of a normalized observation."""
    return distort_jacobian(cam, xn) / sigma_px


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
