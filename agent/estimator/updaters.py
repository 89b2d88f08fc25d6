"""MSCKF (CI-VIO §IV-A, eqs 15-17) and FEJ SLAM-feature (§IV-B) updates: every feature of
one frame in one batched numpy pass.

Padded to the longest track: padded observations get zero whitening, so they add zero rows
that change neither triangulation, nullspace projection, chi2 (dof counted from real rows)
nor the update. Updaters build whitened (H_order, H, r) and hand them to
zenvio.agent.estimator.state, the one owner of the covariance; chi-square gating at 95 %
(times a configurable multiplier). The per-feature references these equal live beside the
tests (tests/unit/reference_updaters.py); SLAM-feature initialization is in slam_init.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.features import project_jacobian
from zenvio.agent.estimator.whitening import pixel_residual_system, whitened_intrinsics_jacobian
from zenvio.geometry.so3 import skew

_CHI2_95 = chi2.ppf(0.95, np.arange(1, 1001))


def chi2_threshold(dof: int, multiplier: float) -> float:
    return multiplier * float(_CHI2_95[min(dof, 1000) - 1])


@dataclass
class Track:
    """Observations of one feature track: clone times, normalized xy, whitening; raw
    distorted pixels uv only when intrinsics are calibrated online (re-undistorted with
    the current intrinsics before each use, Estimator._refresh_tracks_inplace)."""

    times: list
    xn: list
    W: list
    uv: list | None = None


def compress(H, r):
    """Measurement compression: H = Q1 R1 -> (R1, Q1^T r) when rows exceed columns."""
    if H.shape[0] <= H.shape[1]:
        return H, r
    Q1, R1 = np.linalg.qr(H, mode="reduced")
    return R1, Q1.T @ r



# a single observation's whitened residual beyond the 99.9 % 2-dof gate is a gross outlier
OBS_GATE = float(chi2.ppf(0.999, 2))
_EYE3 = np.eye(3)


def _pad(tracks: dict, col_of_time: dict):
    ids = list(tracks)
    F = len(ids)
    M = max(len(tracks[i].times) for i in ids)
    CI = np.zeros((F, M), dtype=np.int64)
    XN = np.zeros((F, M, 2))
    W = np.zeros((F, M, 2, 2))
    mask = np.zeros((F, M), bool)
    for f, i in enumerate(ids):
        tr = tracks[i]
        m = len(tr.times)
        CI[f, :m] = [col_of_time[t] for t in tr.times]
        XN[f, :m] = tr.xn
        W[f, :m] = tr.W
        mask[f, :m] = True
    return ids, CI, XN, W, mask


def _triangulate_once(Rc, pc, CI, XN, W, mask, R_CtoI, p_CinI, opts):
    """Linear init + Gauss-Newton for F padded features (anchor = first observation).

    Returns p_FinG (F,3), valid (F,), per-observation whitened squared residual e2 (F,M).
    """
    F, M = CI.shape
    R_IC = Rc[CI]                                              # (F,M,3,3) observing clones
    R_CtoG = R_IC @ R_CtoI                                     # (F,M,3,3)
    p_CinG = pc[CI] + R_IC @ p_CinI                            # (F,M,3)
    RA = R_CtoG[:, 0]                                          # (F,3,3)
    R_GtoC = R_CtoG.transpose(0, 1, 3, 2)
    R_AtoC = R_GtoC @ RA[:, None]                              # (F,M,3,3)
    p_AinC = (R_GtoC @ (p_CinG[:, :1] - p_CinG)[..., None])[..., 0]
    b = np.concatenate([XN, np.ones((F, M, 1))], axis=2)
    Bx = skew(b) * mask[..., None, None]
    A = (Bx @ R_AtoC).reshape(F, 3 * M, 3)
    y = -(Bx @ p_AinC[..., None]).reshape(F, 3 * M)
    AtA = A.transpose(0, 2, 1) @ A
    Aty = (A.transpose(0, 2, 1) @ y[..., None])[..., 0]
    ev = np.linalg.eigvalsh(AtA)
    valid = (ev[:, 0] > 1e-8 * ev[:, 2]) & (ev[:, 0] > 1e-16)   # some parallax
    AtA_safe = AtA + np.where(valid, 0.0, 1.0)[:, None, None] * _EYE3
    pA = np.linalg.solve(AtA_safe, Aty[..., None])[..., 0]
    valid &= (pA[:, 2] > opts.triangulation_min_depth_m) & (pA[:, 2] < opts.triangulation_max_depth_m)
    z0 = np.where(valid, pA[:, 2], 1.0)
    x = np.stack([pA[:, 0] / z0, pA[:, 1] / z0, 1.0 / z0], axis=1)
    # h = rho p_FinC = R_AtoC [alpha, beta, 1] + rho p_AinC = dh x + R_AtoC[:, 2]: linear in
    # x = (alpha, beta, rho), so each iteration is one batched product.
    dh = np.concatenate([R_AtoC[..., :2], p_AinC[..., None]], axis=3)   # (F,M,3,3)
    h0 = R_AtoC[..., 2]                                        # (F,M,3)
    WXN = (W @ XN[..., None])[..., 0]                          # (F,M,2)

    def residual(x):
        h = (dh @ x[:, None, :, None])[..., 0] + h0
        hz = h[..., 2]
        bad = (mask & (hz <= 1e-9)).any(axis=1)
        hz = np.where(mask & (hz > 1e-9), hz, 1.0)
        z = h[..., :2] / hz[..., None]
        Wz = (W @ z[..., None])[..., 0]
        return hz, WXN - Wz, bad, Wz                           # e = W (XN - z)

    # d z / d x = (dh[:2] - z dh[2]) / h_z (eq 13 through dh); W dh[:2] is fixed over the
    # iterations, so each one needs only W z (not the (2,3) projection Jacobian products).
    # J and e go into one (2M, 4) matrix whose Gram gives J^T J and J^T e together.
    W_dh = W @ dh[..., :2, :]                                  # (F,M,2,3)
    dh2 = dh[..., None, 2, :]                                  # (F,M,1,3)
    Je = np.empty((F, M, 2, 4))
    for _ in range(opts.max_triangulation_iters):
        hz, e, bad, Wz = residual(x)
        np.divide(W_dh - Wz[..., None] * dh2, hz[..., None, None], out=Je[..., :3])
        Je[..., 3] = e
        Jr = Je.reshape(F, 2 * M, 4)
        G = Jr.transpose(0, 2, 1)[:, :3] @ Jr                 # [J^T J | J^T e] (F,3,4)
        JtJ = G[..., :3] + 1e-12 * _EYE3
        Jte = G[..., 3:]
        # Rows already given up on may have diverged (JtJ ~ 1e26, or inf): solve an
        # identity system for them, so one of them cannot make the batch solve singular.
        live = valid & ~bad & np.isfinite(G).all(axis=(1, 2))
        valid &= live | bad
        all_live = live.all()
        if not all_live:
            JtJ = np.where(live[:, None, None], JtJ, _EYE3)
            Jte = np.where(live[:, None, None], Jte, 0.0)
        try:
            dx = np.linalg.solve(JtJ, Jte)[..., 0]
        except np.linalg.LinAlgError:
            # A row with degenerate geometry (normal matrix singular in floating point):
            # solve row by row and give up on the singular ones only (room seed 3).
            dx = np.zeros((F, 3))
            for f in np.flatnonzero(live):
                try:
                    dx[f] = np.linalg.solve(JtJ[f], Jte[f])[:, 0]
                except np.linalg.LinAlgError:
                    live[f] = valid[f] = False
                    all_live = False
        x = x + (dx if all_live else np.where(live[:, None], dx, 0.0))
    _, e, bad, _ = residual(x)
    valid &= ~bad
    e2 = np.where(mask, np.sum(e * e, axis=2), 0.0)
    rho = x[:, 2]
    valid &= (rho > 1.0 / opts.triangulation_max_depth_m) & (rho < 1.0 / opts.triangulation_min_depth_m)
    rs = np.where(valid, rho, 1.0)
    p_FinA = np.stack([x[:, 0], x[:, 1], np.ones(F)], 1) / rs[:, None]
    p_FinG = (RA @ p_FinA[..., None])[..., 0] + p_CinG[:, 0]
    pc_all = (R_GtoC @ (p_FinG[:, None] - p_CinG)[..., None])[..., 0]
    valid &= ~np.any(mask & (pc_all[..., 2] < opts.triangulation_min_depth_m), axis=1)
    # Parallax: depth over the longest baseline from the anchor camera.
    baseline = np.max(np.where(mask, np.linalg.norm(p_AinC, axis=2), 0.0), axis=1)
    valid &= np.linalg.norm(p_FinA, axis=1) < opts.max_baseline_ratio * baseline
    return p_FinG, valid, e2


def triangulate_batch(Rc, pc, CI, XN, W, mask, R_CtoI, p_CinI, opts, stats):
    """Anchored inverse-depth Gauss-Newton for F features at once, with the per-
    observation gross-outlier gate of updaters.robust_triangulate (drop the worst
    observation if it fails a 99.9 % 2-dof gate, re-triangulate; at most twice).

    Rc (C,3,3), pc (C,3) current clone poses; CI (F,M) clone index per observation.
    Returns p_FinG (F,3), valid (F,), and the arrays with dropped observations removed.
    """
    CI, XN, W, mask = CI.copy(), XN.copy(), W.copy(), mask.copy()
    F = len(CI)
    pf, valid, e2 = _triangulate_once(Rc, pc, CI, XN, W, mask, R_CtoI, p_CinI, opts)
    redo = np.arange(F)        # features triangulated in the last round
    for it in range(2):
        worst = np.argmax(e2[redo], axis=1)
        drop = valid[redo] & (e2[redo, worst] > OBS_GATE * opts.chi2_multiplier) \
            & (mask[redo].sum(1) > opts.min_track_length)
        if not drop.any():
            break
        stats["outlier_obs"] = stats.get("outlier_obs", 0) + int(drop.sum())
        for f, k in zip(redo[drop], worst[drop]):
            # Remove observation `worst` by shifting the rest left (keeps padding at the end).
            for arr in (CI, XN, W, mask):
                arr[f, k:-1] = arr[f, k + 1:].copy()
            mask[f, -1] = False
            W[f, -1] = 0.0
            CI[f, -1] = CI[f, 0]
        # Only the features that lost an observation change: each feature's rows of the
        # padded problem are independent of the others', so re-solve those alone.
        redo = redo[drop]
        pf[redo], valid[redo], e2[redo] = _triangulate_once(Rc, pc, CI[redo], XN[redo], W[redo], mask[redo],
                                                            R_CtoI, p_CinI, opts)
    return pf, valid, mask, W, CI, XN


def _system(st, Rl, pl, Rcur, pcur, CI, XN, W, mask, pf_lin, pf_res, C):
    """Whitened batched system: H_x (F,2M,6C[+6][+8]), H_f (F,2M,3), r (F,2M).

    Column order: clones, extrinsics (if calibrated), intrinsics (if calibrated).
    """
    F, M = CI.shape
    R_CtoI, p_CinI = st.R_CtoI, st.p_CinI
    R_ItoC = R_CtoI.T
    # Residual at the current estimates.
    d = pf_res[:, None] - pcur[CI]
    pI = (d[..., None, :] @ Rcur[CI])[..., 0, :]
    pC = (pI - p_CinI) @ R_CtoI
    pz = np.where(np.abs(pC[..., 2]) > 1e-9, pC[..., 2], 1.0)
    z = pC[..., :2] / pz[..., None]
    r = (W @ (XN - z)[..., None])[..., 0].reshape(F, 2 * M)
    # Jacobians at the linearization point.
    dl = pf_lin[:, None] - pl[CI]
    RlT = Rl[CI].transpose(0, 1, 3, 2)                         # R_GtoI (F,M,3,3)
    pIl = (RlT @ dl[..., None])[..., 0]
    pCl = (pIl - p_CinI) @ R_CtoI
    pCl[..., 2] = np.where(np.abs(pCl[..., 2]) > 1e-9, pCl[..., 2], 1.0)
    Hp = project_jacobian(pCl.reshape(-1, 3)).reshape(F, M, 2, 3)
    if st.intr_var is not None:
        # Online intrinsics: raw-pixel residual and pixel Jacobians at the prediction
        # (camera.pixel_residual_system: no noise-dependent W, unbiased zeta).
        zl = pCl[..., :2] / pCl[..., 2:3]
        r, W = pixel_residual_system(st.camera, XN.reshape(-1, 2), z.reshape(-1, 2),
                                     zl.reshape(-1, 2), st.pixel_sigma)
        r = (r.reshape(F, M, 2) * mask[..., None]).reshape(F, 2 * M)
        W = W.reshape(F, M, 2, 2) * mask[..., None, None]
    WHp = W @ Hp
    WHpR = WHp @ (R_ItoC @ RlT)                                # (F,M,2,3)
    Hf = WHpR
    Hth = WHpR @ skew(dl)
    extra = 6 if st.extr_var is not None else 0
    nx = 6 * C + extra
    Hx = np.zeros((F, M, 2, C, 6))
    fi = np.broadcast_to(np.arange(F)[:, None], (F, M))
    mi = np.broadcast_to(np.arange(M)[None, :], (F, M))
    Hx[fi, mi, :, CI, 0:3] = Hth
    Hx[fi, mi, :, CI, 3:6] = -WHpR
    Hx = Hx.reshape(F, M, 2, 6 * C)
    if extra:
        WHpRic = WHp @ R_ItoC
        He = np.concatenate([WHpRic @ skew(pIl - p_CinI), -np.broadcast_to(WHpRic, (F, M, 2, 3))], axis=3)
        Hx = np.concatenate([Hx, He], axis=3)
    if st.intr_var is not None:
        # Padded observations (mask False) must add zero rows: mask the block.
        # At the predicted projection of the linearization point (whitening.py docstring).
        Hz = whitened_intrinsics_jacobian(st.camera, zl.reshape(-1, 2), st.pixel_sigma)
        Hz = Hz.reshape(F, M, 2, 8) * mask[..., None, None]
        Hx = np.concatenate([Hx, Hz], axis=3)
        nx += 8
    return Hx.reshape(F, 2 * M, nx), Hf.reshape(F, 2 * M, 3), r


def _calib_vars(st) -> list:
    """Calibration variables in the column order of _system."""
    return [v for v in (st.extr_var, st.intr_var) if v is not None]


def _clone_arrays(st, use_fej):
    cl = list(st.clones.values())
    Rc = np.stack([c.R_ItoG for c in cl])
    pc = np.stack([c.p_IinG for c in cl])
    if use_fej:
        Rl = np.stack([c.R_fej for c in cl])
        pl = np.stack([c.p_fej for c in cl])
    else:
        Rl, pl = Rc, pc
    return cl, Rc, pc, Rl, pl


def msckf_update_inplace(st, tracks: dict, opts, stats) -> list:
    """Batched MSCKF update (eqs 15-17) of all given tracks. Returns used ids."""
    if not tracks:
        return []
    cl, Rc, pc, Rl, pl = _clone_arrays(st, opts.use_fej)
    col_of_time = {c.t: k for k, c in enumerate(cl)}
    C = len(cl)
    ids, CI, XN, W, mask = _pad(tracks, col_of_time)
    pf, valid, mask, W, CI, XN = triangulate_batch(Rc, pc, CI, XN, W, mask, st.R_CtoI, st.p_CinI,
                                                   opts, stats)
    stats["triangulation_failed"] += int((~valid).sum())
    if not valid.any():
        return []
    sel = np.flatnonzero(valid)
    CI, XN, W, mask, pf = CI[sel], XN[sel], W[sel], mask[sel], pf[sel]
    Hx, Hf, r = _system(st, Rl, pl, Rc, pc, CI, XN, W, mask, pf, pf, C)
    Q, _ = np.linalg.qr(Hf, mode="complete")
    Q2T = Q[:, :, 3:].transpose(0, 2, 1)
    Hx = Q2T @ Hx
    r = (Q2T @ r[..., None])[..., 0]
    order = [c.var for c in cl] + _calib_vars(st)
    cols = st.cols(order)
    Pxx = sh.marginal(st, cols)
    S = Hx @ Pxx @ Hx.transpose(0, 2, 1)
    S[:, np.arange(S.shape[1]), np.arange(S.shape[1])] += 1.0
    c2 = np.einsum("fi,fi->f", r, np.linalg.solve(S, r[..., None])[..., 0])
    dof = 2 * mask.sum(1) - 3
    thr = opts.chi2_multiplier * _CHI2_95[np.minimum(dof, len(_CHI2_95)) - 1]   # chi2_threshold per row
    ok = c2 <= thr
    stats["rejected_chi2"] += int((~ok).sum())
    if not ok.any():
        return []
    H = Hx[ok].reshape(-1, Hx.shape[2])
    rr = r[ok].reshape(-1)
    keep = np.any(H != 0.0, axis=1) | (rr != 0.0)
    H, rr = compress(H[keep], rr[keep])
    sh.ekf_update_inplace(st, order, H, rr)
    return [ids[k] for k in sel[ok]]


def slam_update_inplace(st, obs: dict, opts, stats) -> list:
    """Batched FEJ update of SLAM features seen in the newest clone. Returns rejected ids."""
    if not obs:
        return []
    cl = list(st.clones.values())
    newest = cl[-1]
    ids = list(obs)
    F = len(ids)
    feats = [st.slam[i] for i in ids]
    XN = np.stack([obs[i].xn[0] for i in ids])[:, None]
    W = np.stack([obs[i].W[0] for i in ids])[:, None]
    mask = np.ones((F, 1), bool)
    CI = np.zeros((F, 1), dtype=np.int64)
    Rc = newest.R_ItoG[None]
    pc = newest.p_IinG[None]
    Rl = (newest.R_fej if opts.use_fej else newest.R_ItoG)[None]
    pl = (newest.p_fej if opts.use_fej else newest.p_IinG)[None]
    pf_res = np.stack([f.p_FinG for f in feats])
    pf_lin = np.stack([f.p_fej for f in feats]) if opts.use_fej else pf_res
    Hx, Hf, r = _system(st, Rl, pl, Rc, pc, CI, XN, W, mask, pf_lin, pf_res, 1)
    # Depth check at the current estimate.
    d = pf_res - newest.p_IinG
    pC = ((d @ newest.R_ItoG) - st.p_CinI) @ st.R_CtoI
    front = pC[:, 2] > 0
    base = [newest.var] + _calib_vars(st)
    bcols = st.cols(base)
    fcols = np.stack([np.arange(f.var.idx, f.var.idx + 3) for f in feats])
    I = np.concatenate([np.broadcast_to(bcols, (F, len(bcols))), fcols], axis=1)
    Pb = sh.marginal_blocks(st, I)
    Hfull = np.concatenate([Hx, Hf], axis=2)                   # (F,2,nb+3)
    S = Hfull @ Pb @ Hfull.transpose(0, 2, 1) + np.eye(2)
    c2 = np.einsum("fi,fi->f", r, np.linalg.solve(S, r[..., None])[..., 0])
    ok = front & (c2 <= chi2_threshold(2, opts.chi2_multiplier))
    stats["rejected_chi2"] += int((front & ~ok).sum())
    rejected = [ids[k] for k in np.flatnonzero(~ok)]
    if ok.any():
        sel = np.flatnonzero(ok)
        nb = len(bcols)
        order = base + [feats[k].var for k in sel]
        H = np.zeros((2 * len(sel), nb + 3 * len(sel)))
        for j, k in enumerate(sel):
            H[2 * j:2 * j + 2, :nb] = Hx[k]
            H[2 * j:2 * j + 2, nb + 3 * j:nb + 3 * j + 3] = Hf[k]
        sh.ekf_update_inplace(st, order, H, r[sel].reshape(-1))
    return rejected
