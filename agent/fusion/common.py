"""Common-VIO-feature measurement systems across robots (CI-VIO §IV-C, §IV-D, eqs 18, 23).

A common feature is seen by this robot i (observations at its window clones) and by
other robots o (observations at their window clones, whose estimates and covariance
they shared). Everything here is pure geometry on numpy arrays; the covariance owner
(agent.estimator.state) and the CI-EKF (agent.fusion.ci) apply the result.

Error convention (protocol/sensors.py): R_ItoG = Exp(dtheta) R_ItoG_hat (left/global),
clone error [dtheta, dp] (6).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.estimator.features import jacobians, predict, triangulate


@dataclass
class View:
    """One robot's observations of one feature.

    R_ItoG (M, 3, 3), p_IinG (M, 3): the observing IMU poses (clone estimates);
    xn (M, 2) normalized undistorted observations; W (M, 2, 2) whitening (unit noise
    after W); R_CtoI (3, 3), p_CinI (3,): that robot's camera-IMU extrinsics;
    clone_index (M,) int: which of that robot's clones each observation is at (columns
    6*clone_index : 6*clone_index+6 of its clone-error vector).
    """

    R_ItoG: np.ndarray
    p_IinG: np.ndarray
    xn: np.ndarray
    W: np.ndarray
    R_CtoI: np.ndarray
    p_CinI: np.ndarray
    clone_index: np.ndarray

    def __len__(self) -> int:
        return len(self.xn)


def triangulate_views(views: list[View], iters: int = 8, min_depth: float = 0.1,
                      max_depth: float = 60.0) -> np.ndarray | None:
    """p_FinG (3,) from every view's observations together (None if degenerate).

    Robots may differ in extrinsics, so the stacked problem is posed on camera poses
    (R_CtoG, p_CinG) with identity extrinsics; the anchor is the first view's first camera.
    """
    R_C, p_C, xn, W = [], [], [], []
    for v in views:
        R_C.append(v.R_ItoG @ v.R_CtoI)
        p_C.append(v.p_IinG + v.R_ItoG @ v.p_CinI)
        xn.append(v.xn)
        W.append(v.W)
    return triangulate(np.concatenate(R_C), np.concatenate(p_C), np.concatenate(xn),
                       np.concatenate(W), np.eye(3), np.zeros(3), iters, min_depth, max_depth)


def view_system(view: View, p_FinG: np.ndarray):
    """Whitened linearized system of one view (eq 15 / one block row of eq 23).

    Returns H_x (2M, 6 K) over that robot's clone errors (K = max clone_index + 1),
    H_f (2M, 3), r (2M,) = W (z - h(x_hat, p_FinG)), depth (M,) in the cameras.
    """
    M = len(view)
    _, p_FinC, z = predict(view.R_ItoG, view.p_IinG, p_FinG, view.R_CtoI, view.p_CinI)
    r = np.einsum("mij,mj->mi", view.W, view.xn - z).reshape(-1)
    H_th, H_p, H_f, _, _ = jacobians(view.R_ItoG, view.p_IinG, p_FinG, view.R_CtoI, view.p_CinI)
    K = int(np.max(view.clone_index)) + 1
    H_x = np.zeros((2 * M, 6 * K))
    Hth = view.W @ H_th
    Hp = view.W @ H_p
    for m, c in enumerate(np.asarray(view.clone_index, int)):
        H_x[2 * m:2 * m + 2, 6 * c:6 * c + 3] += Hth[m]
        H_x[2 * m:2 * m + 2, 6 * c + 3:6 * c + 6] += Hp[m]
    return H_x, (view.W @ H_f).reshape(-1, 3), r, p_FinC[:, 2]


def robust_triangulate_views(views: list[View], gate: float, min_obs: tuple[int, ...] | None = None,
                             max_drops: int = 3, **tri_kwargs):
    """triangulate_views, dropping single gross outliers (a wrong pixel on the right track).

    After each triangulation the observation with the largest whitened residual is dropped
    if its squared norm exceeds ``gate`` (2-dof), as long as every view keeps
    ``min_obs[v]`` observations (default 2). Returns (p_FinG or None, views kept, drops).
    """
    views = list(views)
    need = min_obs or tuple(2 for _ in views)
    for drops in range(max_drops + 1):
        pf = triangulate_views(views, **tri_kwargs)
        if pf is None:
            return None, views, drops
        worst = (-1.0, -1, -1)
        for vi, v in enumerate(views):
            _, _, z = predict(v.R_ItoG, v.p_IinG, pf, v.R_CtoI, v.p_CinI)
            e = np.einsum("mij,mj->mi", v.W, v.xn - z)
            e2 = np.sum(e * e, axis=1)
            m = int(np.argmax(e2))
            if e2[m] > worst[0]:
                worst = (float(e2[m]), vi, m)
        e2, vi, m = worst
        if e2 <= gate or drops == max_drops:
            return pf, views, drops
        v = views[vi]
        if len(v) <= need[vi]:
            return None, views, drops   # an outlier we cannot drop: do not use the feature
        keep = np.arange(len(v)) != m
        views[vi] = View(v.R_ItoG[keep], v.p_IinG[keep], v.xn[keep], v.W[keep], v.R_CtoI, v.p_CinI,
                         np.asarray(v.clone_index)[keep])
    return pf, views, max_drops


def chi2_of(r: np.ndarray, S: np.ndarray) -> float:
    """r^T S^-1 r (inf if S is singular): the gate value of a residual r (m,) with
    innovation covariance S (m, m)."""
    try:
        return float(r @ np.linalg.solve(S, r))
    except np.linalg.LinAlgError:
        return np.inf


def pad_cols(H: np.ndarray, n: int) -> np.ndarray:
    """H (m, k) with zero columns appended up to (m, n), k <= n (H itself if k == n)."""
    if H.shape[1] == n:
        return H
    out = np.zeros((H.shape[0], n))
    out[:, :H.shape[1]] = H
    return out
