"""Initialization from a static IMU interval: gravity alignment and a bias guess."""
from __future__ import annotations

import numpy as np


def gravity_aligned_rotation(accel_mean: np.ndarray) -> np.ndarray:
    """R_ItoG with yaw 0 such that R_ItoG @ accel_mean points along +z (specific force)."""
    z = accel_mean / np.linalg.norm(accel_mean)          # G's z axis expressed in I
    # x axis: I's x projected orthogonal to z (yaw = 0 convention).
    e = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = e - z * (e @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_GtoI = np.stack([x, y, z], axis=1)                   # columns: G axes in I
    return R_GtoI.T


def static_initialize(t, gyro, accel, t_end: float, window_s: float, gyro_thresh: float,
                      gravity: float):
    """Initialize from samples in [t_end - window_s, t_end] if the device was still.

    Returns (R_ItoG, bg, ba, cov15) or None (not enough data or moving).  Biases: bg =
    mean gyro; ba = 0 (inseparable from tilt with a static window).  The prior fixes yaw
    and position tightly (they are the frame's definition) and leaves roll/pitch, velocity
    and biases uncertain.
    """
    if len(t) < 10 or t[0] > t_end - window_s:
        return None
    m = (t >= t_end - window_s) & (t <= t_end)
    if m.sum() < 10:
        return None
    g_mean = gyro[m].mean(axis=0)
    a_mean = accel[m].mean(axis=0)
    if np.linalg.norm(gyro[m] - g_mean, axis=1).max() > gyro_thresh:
        return None
    if np.std(np.linalg.norm(accel[m], axis=1)) > 0.1 * gravity:
        return None
    R = gravity_aligned_rotation(a_mean)
    cov = np.diag([0.02 ** 2, 0.02 ** 2, 1e-6 ** 2] + [1e-6 ** 2] * 3 + [0.02 ** 2] * 3
                  + [0.01 ** 2] * 3 + [0.1 ** 2] * 3)
    return R, g_mean, np.zeros(3), cov
