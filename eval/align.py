"""Trajectory alignment for evaluation: SE(3) (Umeyama, no scale), Sim(3) (Umeyama with
scale, for monocular systems) and 4-dof (yaw + t).

All return the transform that maps the *estimate* onto the ground truth:
``p_gt ≈ s R @ p_est + t`` (s = 1 but for Sim(3)). Only used when an evaluation asks for alignment
(ARCHITECTURE.md "Metrics": none by default in both frame modes). This is the evaluation-only
closed form on associated positions; the robust 4-dof solver between agents'
frames (CM paper §V-B, quartic + RANSAC) lives in geometry/.
"""
from __future__ import annotations

import numpy as np


def _check(p_est: np.ndarray, p_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(p_est, dtype=float)
    b = np.asarray(p_gt, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"alignment needs two (N, 3) arrays, got {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError(f"alignment needs at least 2 associated poses, got {len(a)}")
    return a, b


def align_se3(p_est: np.ndarray, p_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (Umeyama 1991, without scale).

    p_est, p_gt (N, 3) associated positions -> (R (3, 3), t (3,)) minimizing
    sum ||p_gt - (R p_est + t)||^2.
    """
    R, t, _ = align_sim3(p_est, p_gt, with_scale=False)
    return R, t


def align_sim3(p_est: np.ndarray, p_gt: np.ndarray, with_scale: bool = True
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity transform (Umeyama 1991, eqs. 40-42).

    p_est, p_gt (N, 3) -> (R (3, 3), t (3,), s) minimizing sum ||p_gt - (s R p_est + t)||^2;
    ``with_scale=False`` fixes s = 1 (the rigid case).
    """
    a, b = _check(p_est, p_gt)
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    # Cross-covariance of the centred sets; SVD gives the optimal rotation, with the
    # sign fix so a reflection is never returned (Umeyama's S matrix).
    sigma = (b - mu_b).T @ (a - mu_a) / len(a)
    U, _, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = 1.0
    if with_scale:
        var_a = float(np.mean(np.sum((a - mu_a) ** 2, axis=1)))
        if not var_a > 0:
            raise ValueError("Sim(3) alignment needs estimated positions that are not all equal")
        s = float(np.trace(np.diag(np.linalg.svd(sigma, compute_uv=False)) @ S)) / var_a
    t = mu_b - s * R @ mu_a
    return R, t, s


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +z by ``yaw`` rad."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def align_4dof(p_est: np.ndarray, p_gt: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares yaw + translation (gravity-aligned frames; 4-dof unobservable
    directions of VIO).

    p_est, p_gt (N, 3) -> (yaw rad in (-pi, pi], t (3,)) minimizing
    sum ||p_gt - (Rz(yaw) p_est + t)||^2. Closed form: with centred a = p_est - mean,
    b = p_gt - mean, the cost's yaw part is -(cos y * sum(a_x b_x + a_y b_y) +
    sin y * sum(a_x b_y - a_y b_x)), minimized at y = atan2(S, C); then t = mean_gt -
    Rz mean_est (the z part of the cost does not depend on yaw).
    """
    a, b = _check(p_est, p_gt)
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    ac, bc = a - mu_a, b - mu_b
    C = float(np.sum(ac[:, 0] * bc[:, 0] + ac[:, 1] * bc[:, 1]))
    S = float(np.sum(ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0]))
    yaw = float(np.arctan2(S, C))
    t = mu_b - yaw_matrix(yaw) @ mu_a
    return yaw, t
