"""Feature measurement model (CI-VIO eqs 12-15), triangulation and Jacobians.

Model (eq 14, frames renamed): p_FinI = R_GtoI (p_FinG - p_IinG),
p_FinC = R_CtoI^T (p_FinI - p_CinI), z_n = [x/z, y/z] (eq 13); the distortion h_dist
(eq 12) is undone on the observation (camera.undistort) and its Jacobian whitens noise
(with online intrinsics the residual is in raw pixels instead: camera.pixel_residual_system).

Jacobians with the left/global error (R_ItoG = Exp(dth) R_ItoG_hat):
  d p_FinC / d dth_I  = R_ItoC R_GtoI [p_FinG - p_IinG]x
  d p_FinC / d dp_I   = -R_ItoC R_GtoI
  d p_FinC / d p_FinG = R_ItoC R_GtoI
  d p_FinC / d dphi   = R_ItoC [p_FinI - p_CinI]x     (R_CtoI = Exp(dphi) R_CtoI_hat)
  d p_FinC / d p_CinI = -R_ItoC
"""
from __future__ import annotations

import numpy as np

from zenvio.geometry.so3 import skew


def project_jacobian(p_FinC: np.ndarray) -> np.ndarray:
    """(M,3) -> (M,2,3) d z_n / d p_FinC (eq 13)."""
    x, y, z = p_FinC[:, 0], p_FinC[:, 1], p_FinC[:, 2]
    iz = 1.0 / z
    J = np.zeros((len(p_FinC), 2, 3))
    J[:, 0, 0] = iz
    J[:, 1, 1] = iz
    J[:, 0, 2] = -x * iz * iz
    J[:, 1, 2] = -y * iz * iz
    return J


def predict(R_ItoG, p_IinG, p_FinG, R_CtoI, p_CinI):
    """Camera-frame points and normalized projections.

    R_ItoG (M,3,3), p_IinG (M,3) per observation; p_FinG (3,) or (M,3).
    Returns p_FinI (M,3), p_FinC (M,3), z (M,2).
    """
    d = p_FinG - p_IinG
    p_FinI = (d[:, None, :] @ R_ItoG)[:, 0, :]             # R_GtoI d
    p_FinC = (p_FinI - p_CinI) @ R_CtoI                     # R_CtoI^T (.)
    z = p_FinC[:, :2] / p_FinC[:, 2:3]
    return p_FinI, p_FinC, z


def jacobians(R_ItoG, p_IinG, p_FinG, R_CtoI, p_CinI):
    """Per-observation Jacobians (M,2,3) of z_n w.r.t. dth_I, dp_I, p_FinG, dphi, dp_CinI."""
    p_FinI, p_FinC, _ = predict(R_ItoG, p_IinG, p_FinG, R_CtoI, p_CinI)
    Hp = project_jacobian(p_FinC)                           # (M,2,3)
    R_ItoC = R_CtoI.T
    R_GtoC = R_ItoC @ R_ItoG.transpose(0, 2, 1)             # (M,3,3)
    HpR = Hp @ R_GtoC
    H_f = HpR
    H_p = -HpR
    H_th = HpR @ skew(np.broadcast_to(p_FinG, p_IinG.shape) - p_IinG)
    HpRic = Hp @ R_ItoC
    H_phi = HpRic @ skew(p_FinI - p_CinI)
    H_pc = -HpRic
    return H_th, H_p, H_f, H_phi, H_pc


def triangulate(R_ItoG, p_IinG, xn, W, R_CtoI, p_CinI, iters=8, min_depth=0.1,
                max_depth=60.0, max_baseline_ratio=np.inf):
    """Anchored inverse-depth Gauss-Newton triangulation of one feature.

    Poses of the observing IMU clones R_ItoG (M,3,3), p_IinG (M,3); observations xn (M,2)
    normalized, whitening W (M,2,2).  Anchor = first observation's camera; unknowns
    (alpha, beta, rho) with p_FinA = [alpha, beta, 1] / rho.  Initial guess: linear
    (DLT-style) least squares.  Returns p_FinG (3,) or None if degenerate / out of range.
    """
    M = len(xn)
    R_CtoG = R_ItoG @ R_CtoI                                # (M,3,3)
    p_CinG = p_IinG + R_ItoG @ p_CinI
    RA = R_CtoG[0]
    # Pose of the anchor in each camera: R_AtoCi, p_AinCi.
    R_AtoC = np.einsum("mji,jk->mik", R_CtoG, RA)
    p_AinC = np.einsum("mji,mj->mi", R_CtoG, p_CinG[0] - p_CinG)
    # Linear initial guess: [b]x (R p + t) = 0.
    b = np.concatenate([xn, np.ones((M, 1))], axis=1)
    Bx = skew(b)
    A = (Bx @ R_AtoC).reshape(-1, 3)
    y = -(Bx @ p_AinC[:, :, None]).reshape(-1)
    try:
        p_A, *_ = np.linalg.lstsq(A, y, rcond=None)
    except np.linalg.LinAlgError:
        return None
    if not (min_depth < p_A[2] < max_depth):
        return None
    # Conditioning: reject near-degenerate geometry (no parallax).
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0] or sv[0] / max(sv[-1], 1e-300) > 1e4:
        return None
    x = np.array([p_A[0] / p_A[2], p_A[1] / p_A[2], 1.0 / p_A[2]])
    cost_prev = np.inf
    for _ in range(iters):
        h = R_AtoC @ np.array([x[0], x[1], 1.0]) + x[2] * p_AinC   # (M,3), = rho p_FinC
        if np.any(h[:, 2] <= 0):
            return None
        z = h[:, :2] / h[:, 2:3]
        res = np.einsum("mij,mj->mi", W, xn - z).reshape(-1)
        dh = np.stack([R_AtoC[:, :, 0], R_AtoC[:, :, 1], p_AinC], axis=2)  # (M,3,3)
        Jz = project_jacobian(h) @ dh                             # (M,2,3)
        J = (W @ Jz).reshape(-1, 3)
        cost = res @ res
        JtJ = J.T @ J
        try:
            dx = np.linalg.solve(JtJ + 1e-9 * np.eye(3), J.T @ res)
        except np.linalg.LinAlgError:
            return None
        x = x + dx
        if abs(cost_prev - cost) < 1e-6 * max(cost, 1e-12) and np.max(np.abs(dx)) < 1e-8:
            break
        cost_prev = cost
    if not (1.0 / max_depth < x[2] < 1.0 / min_depth):
        return None
    p_FinA = np.array([x[0], x[1], 1.0]) / x[2]
    p_FinG = RA @ p_FinA + p_CinG[0]
    # Every observing camera must see it in front.
    _, p_FinC, _ = predict(R_ItoG, p_IinG, p_FinG, R_CtoI, p_CinI)
    if np.any(p_FinC[:, 2] < min_depth):
        return None
    # Parallax: depth over the longest baseline from the anchor camera.
    if np.linalg.norm(p_FinA) >= max_baseline_ratio * np.max(np.linalg.norm(p_AinC, axis=1)):
        return None
    return p_FinG
