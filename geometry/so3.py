"""SO(3) helpers shared by the estimator, fusion and hub (vectorized over leading axes).

Rotation matrices; the orientation error is the project's LEFT/global perturbation
R_ItoG = Exp(dtheta) @ R_ItoG_hat (zenvio.sensors, core/sensors.py).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_EPS = 1e-7


def skew(v: np.ndarray) -> np.ndarray:
    """(...,3) -> (...,3,3) cross-product matrix: skew(a) @ b == a x b."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _coeffs(phi: np.ndarray):
    th2 = np.sum(phi * phi, axis=-1)
    th = np.sqrt(th2)
    small = th < _EPS
    ths = np.where(small, 1.0, th)
    return th, th2, ths, small


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: (...,3) rotation vector -> (...,3,3) rotation matrix."""
    phi = np.asarray(phi, dtype=float)
    th, th2, ths, small = _coeffs(phi)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """(...,3,3) rotation matrix -> (...,3) rotation vector (angle in [0, pi])."""

    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    out = Rotation.from_matrix(flat).as_rotvec()
    return out.reshape(R.shape[:-2] + (3,))


def jl_so3(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(phi) = int_0^1 Exp(s phi) ds, (...,3) -> (...,3,3)."""
    phi = np.asarray(phi, dtype=float)
    th, th2, ths, small = _coeffs(phi)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / (ths ** 3))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def gamma2_so3(phi: np.ndarray) -> np.ndarray:
    """Gamma_2(phi) = int_0^1 int_0^s Exp(u phi) du ds, (...,3) -> (...,3,3).

    Closed form used for the exact position integral under constant body rates.
    """
    phi = np.asarray(phi, dtype=float)
    th, th2, ths, small = _coeffs(phi)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / (ths ** 3))
    c = np.where(small, 1.0 / 24.0 - th2 / 720.0,
                 (th2 + 2.0 * np.cos(ths) - 2.0) / (2.0 * ths ** 4))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return 0.5 * eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def quat_to_rot(q_xyzw: np.ndarray) -> np.ndarray:
    """Hamilton xyzw (scipy) -> rotation matrix."""

    return Rotation.from_quat(np.asarray(q_xyzw, dtype=float)).as_matrix()


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) -> Hamilton xyzw (scipy convention), w >= 0.

    Shepperd's method (largest-pivot branch), a plain-numpy replacement for
    scipy's from_matrix on the per-frame hot path; the test compares with scipy.
    """
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    d = (R[0, 0], R[1, 1], R[2, 2], tr)
    k = int(np.argmax(d))
    q = np.empty(4)
    if k == 3:
        s = 2.0 * np.sqrt(1.0 + tr)
        q[:] = ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s)
    else:
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m])
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[m] = (R[m, i] + R[i, m]) / s
        q[3] = (R[m, j] - R[j, m]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def prefix_product(M: np.ndarray) -> np.ndarray:
    """Inclusive cumulative matrix product C[k] = M[0] @ ... @ M[k], (N,3,3).

    Hillis-Steele scan: log2(N) batched matmuls instead of a Python loop.
    """
    C = np.array(M, dtype=float, copy=True)
    n = len(C)
    shift = 1
    while shift < n:
        C[shift:] = C[:-shift] @ C[shift:]
        shift *= 2
    return C


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian, Exp(phi + dphi) ~= Exp(phi) Exp(Jr(phi) dphi); Jr(phi) = Jl(-phi)."""
    return jl_so3(-np.asarray(phi, dtype=float))


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) inverse of ``right_jacobian``."""
    phi = np.asarray(phi, dtype=float)
    th, th2, ths, small = _coeffs(phi)
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                 1.0 / (ths * ths) - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + 0.5 * K + c[..., None, None] * (K @ K)
