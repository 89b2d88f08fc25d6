"""Small vectorized SO(3) helpers for the hub's least-squares (batched over a leading axis).

Rotation vectors / matrices follow scipy's convention. ``Jr`` is the right Jacobian of
SO(3): Exp(phi + dphi) ~= Exp(phi) Exp(Jr(phi) dphi).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) matrices."""
    phi = np.asarray(phi, float)
    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))


def log_so3(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices -> (..., 3) rotation vectors."""
    R = np.asarray(R, float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) right Jacobian Jr(phi)."""
    phi = np.asarray(phi, float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    K2 = K @ K
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) - a * K + b * K2


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) inverse right Jacobian."""
    phi = np.asarray(phi, float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    K2 = K @ K
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    c = np.where(
        small,
        1.0 / 12.0 + th**2 / 720.0,
        1.0 / ths**2 - (1 + np.cos(ths)) / (2 * ths * np.sin(np.where(small, 1.0, ths))),
    )
    return np.eye(3) + 0.5 * K + c * K2
