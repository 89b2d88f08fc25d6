"""Common-VIO-feature measurement systems across robots (CI-VIO §IV-C, §IV-D, eqs 18, 23).

A common feature is seen by this robot i (observations at its window clones) and by
other robots o (observations at their window clones, whose estimates and covariance
they shared). Everything here is pure geometry on numpy arrays; the covariance owner
(zenvio.agent.estimator.state) and the CI-EKF (zenvio.agent.fusion.ci) apply the result.

Error convention (zenvio.sensors, core/sensors.py): R_ItoG = Exp(dtheta) R_ItoG_hat (left/global),
clone error [dtheta, dp] (6).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenvio.agent.estimator.features import jacobians, predict, project_jacobian, triangulate
from zenvio.geometry.so3 import skew

_EYE3 = np.eye(3)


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


# ---------------------------------------------------------------------- batched (one numpy pass)
def _flatten(view_sets: list[list[View]]):
    """Every observation of every view of every feature, concatenated (view order kept).

    Returns per observation R_ItoG (N,3,3), p_IinG (N,3), R_CtoI (N,3,3), p_CinI (N,3),
    xn (N,2), W (N,2,2), feature index (N,), view index in its feature (N,), index in its
    view (N,); and per feature its observation count (F,).
    """
    views = [v for vs in view_sets for v in vs]
    n_v = np.array([len(v) for v in views], dtype=np.int64)
    R = np.concatenate([v.R_ItoG for v in views])
    p = np.concatenate([v.p_IinG for v in views])
    Rci = np.repeat(np.stack([v.R_CtoI for v in views]), n_v, axis=0)
    pci = np.repeat(np.stack([v.p_CinI for v in views]), n_v, axis=0)
    xn = np.concatenate([v.xn for v in views])
    W = np.concatenate([v.W for v in views])
    per_feat = np.array([len(vs) for vs in view_sets], dtype=np.int64)
    fv = np.repeat(np.arange(len(view_sets)), per_feat)            # feature of each view
    vi = np.arange(len(views)) - np.repeat(np.cumsum(per_feat) - per_feat, per_feat)
    f_obs = np.repeat(fv, n_v)
    v_obs = np.repeat(vi, n_v)
    m_obs = np.arange(len(R)) - np.repeat(np.cumsum(n_v) - n_v, n_v)
    n_f = np.bincount(f_obs, minlength=len(view_sets))
    return R, p, Rci, pci, xn, W, f_obs, v_obs, m_obs, n_f


def _padded_slots(f_obs: np.ndarray, n_f: np.ndarray):
    """(feature, slot) of every flattened observation in an (F, max obs) padded layout."""
    start = np.cumsum(n_f) - n_f
    return f_obs, np.arange(len(f_obs)) - start[f_obs]


def triangulate_views_batch(view_sets: list[list[View]], iters: int = 8, min_depth: float = 0.1,
                            max_depth: float = 60.0):
    """triangulate_views for F features in one numpy pass.

    view_sets: per feature its views (the first view's first camera is the anchor).
    Returns p_FinG (F,3) and ok (F,) bool (False where triangulate_views returns None).
    Same steps and tests as features.triangulate (linear least-squares init, its depth and
    conditioning checks, anchored inverse-depth Gauss-Newton with the same per-feature
    convergence test, range and in-front checks); results agree with it to rounding.
    """
    return _triangulate_flat(_flatten(view_sets), iters, min_depth, max_depth)[:2]


def _triangulate_flat(flat: tuple, iters: int, min_depth: float, max_depth: float):
    """triangulate_views_batch on the arrays of _flatten: per-observation terms on the flat
    arrays, per-feature sums (normal equations, cost) by np.add.reduceat over each
    feature's contiguous observations, 3x3 solves batched over features.

    Returns p_FinG (F,3), ok (F,) and every observation's camera-frame point at p_FinG
    (N,3) (predict with the observing robot's extrinsics: identity on camera poses)."""
    R, p, Rci, pci, xn, W, f_obs, _, _, n_f = flat
    F = len(n_f)
    start = np.cumsum(n_f) - n_f
    # Camera poses as triangulate_views forms them (R_CtoG = R_ItoG R_CtoI, p_CinG).
    Rc = R @ Rci
    pc = p + (R @ pci[..., None])[..., 0]
    RcT = Rc.transpose(0, 2, 1)                                      # R_GtoC (N,3,3)
    RA, pA0 = Rc[start], pc[start]                                   # anchor camera (F,3,3), (F,3)
    R_AtoC = RcT @ RA[f_obs]                                         # (N,3,3)
    p_AinC = (RcT @ (pA0[f_obs] - pc)[..., None])[..., 0]            # (N,3)
    # Linear initial guess [b]x (R p + t) = 0 in least squares; the conditioning test of
    # features.triangulate on the singular values of A = sqrt(eigenvalues of A^T A).
    Bx = skew(np.concatenate([xn, np.ones((len(xn), 1))], axis=1))
    A = Bx @ R_AtoC
    y = -(Bx @ p_AinC[..., None])
    # [A^T A | A^T y] of every observation in one product, summed per feature.
    Ay = np.concatenate([A, y], axis=2)                              # (N,3,4)
    G0 = np.add.reduceat(A.transpose(0, 2, 1) @ Ay, start)           # (F,3,4)
    AtA, Aty = G0[..., :3], G0[..., 3]
    ev = np.linalg.eigvalsh(AtA)
    s_min, s_max = np.sqrt(np.maximum(ev[:, 0], 0.0)), np.sqrt(np.maximum(ev[:, 2], 0.0))
    ok = ~((s_min < 1e-9 * s_max) | (s_max / np.maximum(s_min, 1e-300) > 1e4))
    p_A = np.linalg.solve(np.where(ok[:, None, None], AtA, _EYE3), np.where(ok[:, None], Aty, 0.0)[..., None])[..., 0]
    ok &= (p_A[:, 2] > min_depth) & (p_A[:, 2] < max_depth)
    z0 = np.where(ok, p_A[:, 2], 1.0)
    x = np.where(ok[:, None], np.stack([p_A[:, 0] / z0, p_A[:, 1] / z0, 1.0 / z0], axis=1), [0.0, 0.0, 1.0])
    # h = rho p_FinC = R_AtoC [alpha, beta, 1] + rho p_AinC = dh x + R_AtoC[:, 2] (linear in x).
    # d z / d x = (dh[:2] - z dh[2]) / h_z (eq 13 through dh), with W dh[:2] fixed.
    dh = np.concatenate([R_AtoC[:, :, :2], p_AinC[:, :, None]], axis=2)   # (N,3,3)
    h0 = R_AtoC[:, :, 2]
    W_dh = W @ dh[:, :2, :]
    dh2 = dh[:, None, 2, :]                                          # (N,1,3)
    WXN = (W @ xn[..., None])[..., 0]
    # [J | res] per observation (N,2,4), scattered into a zero-padded (F, 2 max obs, 4) block
    # per feature (padding rows stay zero): one batched Gram gives [J^T J, J^T r; ., cost].
    Je = np.empty((len(xn), 2, 4))
    fi, si = _padded_slots(f_obs, n_f)
    Jp = np.zeros((F, int(n_f.max()), 2, 4))
    Jf = Jp.reshape(F, -1, 4)
    JfT = Jf.transpose(0, 2, 1)
    run = ok.copy()
    cost_prev = np.full(F, np.inf)
    for _ in range(iters):
        if not run.any():
            break
        h = (dh @ x[f_obs][..., None])[..., 0] + h0
        behind = run & np.logical_or.reduceat(h[:, 2] <= 0, start)
        if behind.any():
            ok &= ~behind
            run &= ~behind
        all_run = run.all()
        hz = h[:, 2] if all_run else np.where(run[f_obs], h[:, 2], 1.0)
        z = h[:, :2] / hz[:, None]
        Wz = (W @ z[..., None])[..., 0]
        np.divide(W_dh - Wz[:, :, None] * dh2, hz[:, None, None], out=Je[..., :3])
        np.subtract(WXN, Wz, out=Je[..., 3])                         # res = W (xn - z)
        Jp[fi, si] = Je
        G = JfT @ Jf                                                 # (F,4,4)
        cost = G[:, 3, 3]
        JtJ = G[:, :3, :3] + 1e-9 * _EYE3
        Jtr = G[:, :3, 3]
        if not all_run:
            JtJ = np.where(run[:, None, None], JtJ, _EYE3)
            Jtr = np.where(run[:, None], Jtr, 0.0)
        try:
            dx = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            dx = np.zeros((F, 3))
            for f in np.flatnonzero(run):
                try:
                    dx[f] = np.linalg.solve(JtJ[f], Jtr[f])
                except np.linalg.LinAlgError:   # features.triangulate returns None here
                    ok[f] = run[f] = False
        if all_run:
            x = x + dx
            conv = (np.abs(cost_prev - cost) < 1e-6 * np.maximum(cost, 1e-12)) & (np.abs(dx) < 1e-8).all(axis=1)
            cost_prev = cost
        else:
            x = np.where(run[:, None], x + dx, x)
            conv = (np.abs(cost_prev - cost) < 1e-6 * np.maximum(cost, 1e-12)) & (np.abs(dx) < 1e-8).all(axis=1)
            cost_prev = np.where(run, cost, cost_prev)
        run &= ~conv
    ok &= (x[:, 2] > 1.0 / max_depth) & (x[:, 2] < 1.0 / min_depth)
    rho = np.where(ok, x[:, 2], 1.0)
    p_FinA = np.stack([x[:, 0], x[:, 1], np.ones(F)], axis=1) / rho[:, None]
    p_FinG = (RA @ p_FinA[..., None])[..., 0] + pA0
    # Every observing camera must see it in front (predict with identity extrinsics).
    p_FinC = (RcT @ (p_FinG[f_obs] - pc)[..., None])[..., 0]
    ok &= ~np.logical_or.reduceat(p_FinC[:, 2] < min_depth, start)
    return p_FinG, ok, p_FinC


def robust_triangulate_views_batch(view_sets: list[list[View]], gate: float, max_drops: int = 3,
                                   **tri_kwargs) -> list:
    """robust_triangulate_views (min_obs 2 per view) for F features, each round of
    triangulations in one triangulate_views_batch pass.

    Returns per feature (p_FinG (3,) or None, views kept, drops), as the per-feature call.
    """
    cur = [list(vs) for vs in view_sets]
    drops = [0] * len(cur)
    out: list = [None] * len(cur)
    active = [f for f in range(len(cur))]
    flat = _flatten(cur) if cur else None
    while active:
        pf, ok, p_FinC = _triangulate_flat(flat, tri_kwargs.get("iters", 8), tri_kwargs.get("min_depth", 0.1),
                                           tri_kwargs.get("max_depth", 60.0))
        _, _, _, _, xn, W, f_obs, v_obs, m_obs, n_f = flat
        # Whitened residual of every observation at its feature's estimate (the camera-frame
        # points the triangulation's in-front test already formed).
        z = p_FinC[:, :2] / np.where(p_FinC[:, 2:3] != 0.0, p_FinC[:, 2:3], 1.0)
        e = (W @ (xn - z)[..., None])[..., 0]
        e2 = np.sum(e * e, axis=1)
        fi, si = _padded_slots(f_obs, n_f)
        E = np.full((len(active), int(n_f.max())), -np.inf)
        E[fi, si] = e2
        worst = np.argmax(E, axis=1)                  # first largest, in view order
        start = np.cumsum(n_f) - n_f
        nxt, nxt_j, dropped = [], [], []
        for j, f in enumerate(active):
            if not ok[j]:
                out[f] = (None, cur[f], drops[f])
                continue
            k = start[j] + worst[j]
            if e2[k] <= gate or drops[f] == max_drops:
                out[f] = (pf[j], cur[f], drops[f])
                continue
            vi, m = int(v_obs[k]), int(m_obs[k])
            v = cur[f][vi]
            if len(v) <= 2:
                out[f] = (None, cur[f], drops[f])   # an outlier we cannot drop
                continue
            keep = np.arange(len(v)) != m
            cur[f] = cur[f][:vi] + [View(v.R_ItoG[keep], v.p_IinG[keep], v.xn[keep], v.W[keep], v.R_CtoI,
                                         v.p_CinI, np.asarray(v.clone_index)[keep])] + cur[f][vi + 1:]
            drops[f] += 1
            nxt.append(f)
            nxt_j.append(j)
            dropped.append(k)
        active = nxt
        if active:
            flat = _drop_observations(flat, nxt_j, dropped)
    return out


def _drop_observations(flat: tuple, feats: list[int], dropped: list[int]) -> tuple:
    """The _flatten arrays of the features ``feats`` (increasing) alone, each without its
    observation ``dropped[j]`` (flat index): what _flatten gives on their rebuilt views."""
    R, p, Rci, pci, xn, W, f_obs, v_obs, m_obs, n_f = flat
    keep_f = np.zeros(len(n_f), bool)
    keep_f[feats] = True
    keep = keep_f[f_obs]
    keep[dropped] = False
    m_new = m_obs.copy()
    for k in dropped:   # later observations of the same view move up one slot
        m_new[(f_obs == f_obs[k]) & (v_obs == v_obs[k]) & (m_obs > m_obs[k])] -= 1
    renum = np.cumsum(keep_f) - 1
    return (R[keep], p[keep], Rci[keep], pci[keep], xn[keep], W[keep], renum[f_obs[keep]], v_obs[keep],
            m_new[keep], n_f[feats] - 1)


def view_systems(views: list[View], p_FinG: np.ndarray) -> list:
    """view_system of many views in one numpy pass; p_FinG (V,3), one point per view.

    Returns per view (H_x (2M, 6K), H_f (2M, 3), r (2M,), depth (M,)) as view_system.
    """
    R, p, Rci, pci, xn, W, v_obs, _, m_obs, n_v = _flatten([[v] for v in views])
    pf = np.asarray(p_FinG, float)[v_obs]
    d = pf - p
    p_FinI = (d[:, None, :] @ R)[:, 0, :]
    p_FinC = ((p_FinI - pci)[:, None, :] @ Rci)[:, 0, :]
    z = p_FinC[:, :2] / p_FinC[:, 2:3]
    r = np.einsum("mij,mj->mi", W, xn - z)
    Hp = project_jacobian(p_FinC)
    R_GtoC = Rci.transpose(0, 2, 1) @ R.transpose(0, 2, 1)
    HpR = Hp @ R_GtoC
    WHpR = W @ HpR
    Hth = W @ (HpR @ skew(pf - p))
    Hp_w = W @ -HpR
    # Every view's H_x (M, 2, K, 6) block laid out back to back in one buffer, filled by
    # one scatter: observation m of view j at clone c fills [m, :, c, 0:3] and [m, :, c, 3:6].
    ci = np.concatenate([np.asarray(v.clone_index, np.int64) for v in views])
    start = np.cumsum(n_v) - n_v
    K_v = np.maximum.reduceat(ci, start) + 1                            # clones per view
    size = 12 * n_v * K_v                                               # 2M rows x 6K columns
    base = np.cumsum(size) - size
    K_o = K_v[v_obs]
    # flat index of [m, row, c, col] in view j: base_j + ((m * 2 + row) * K_j + c) * 6 + col
    first = base[v_obs] + (m_obs * 2 * K_o + ci) * 6                    # (N,) row 0, col 0
    idx = first[:, None, None] + (np.arange(2) * 6)[None, :, None] * K_o[:, None, None] + np.arange(6)
    buf = np.zeros(int(size.sum()))
    buf[idx] = np.concatenate([Hth, Hp_w], axis=2)                      # (N,2,6)
    out = []
    for j in range(len(views)):
        s, M, K, b = int(start[j]), int(n_v[j]), int(K_v[j]), int(base[j])
        out.append((buf[b:b + 12 * M * K].reshape(2 * M, 6 * K), WHpR[s:s + M].reshape(-1, 3),
                    r[s:s + M].reshape(-1), p_FinC[s:s + M, 2]))
    return out
