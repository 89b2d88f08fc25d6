"""Delayed SLAM-feature initialization (OpenVINS-style, CI-VIO §IV-B) from one long track.

One feature at a time, as it becomes a SLAM feature: the whitened stacked system of its
observations (eq 15), a robust triangulation, and the split into an invertible part (the
feature's initial value and cross-covariances) and a gated nullspace update.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import qr

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.features import jacobians, predict, triangulate
from zenvio.agent.estimator.state import State, Var
from zenvio.agent.estimator.updaters import OBS_GATE, Track, chi2_threshold
from zenvio.agent.estimator.whitening import pixel_residual_system, whitened_intrinsics_jacobian


def _poses(st: State, times, use_fej: bool):
    cl = [st.clones[t] for t in times]
    if use_fej:
        R = np.stack([c.R_fej for c in cl])
        p = np.stack([c.p_fej for c in cl])
    else:
        R = np.stack([c.R_ItoG for c in cl])
        p = np.stack([c.p_IinG for c in cl])
    Rc = np.stack([c.R_ItoG for c in cl])
    pc = np.stack([c.p_IinG for c in cl])
    return cl, R, p, Rc, pc


def feature_system(st: State, track: Track, p_FinG_lin: np.ndarray, p_FinG_res: np.ndarray,
                   use_fej: bool):
    """Whitened stacked system of one feature over its observations (eq 15).

    Jacobians at the linearization point (FEJ clones if use_fej, p_FinG_lin); residual at
    the current estimates and p_FinG_res.  Returns (H_order, H_x (2M, nx), H_f (2M,3), r).
    """
    cl, R_lin, p_lin, R_cur, p_cur = _poses(st, track.times, use_fej)
    xn = np.asarray(track.xn)
    W = np.asarray(track.W)
    M = len(cl)
    _, p_FinC, z = predict(R_cur, p_cur, p_FinG_res, st.R_CtoI, st.p_CinI)
    r = np.einsum("mij,mj->mi", W, xn - z).reshape(-1)
    H_th, H_p, H_f, H_phi, H_pc = jacobians(R_lin, p_lin, p_FinG_lin, st.R_CtoI, st.p_CinI)
    if st.intr_var is not None:
        # Online intrinsics: raw-pixel residual, pixel Jacobians at the prediction.
        z_lin = predict(R_lin, p_lin, p_FinG_lin, st.R_CtoI, st.p_CinI)[2]
        r, W = pixel_residual_system(st.camera, xn, z, z_lin, st.pixel_sigma)
        r = r.reshape(-1)
    order: list[Var] = [c.var for c in cl]
    extra = 6 if st.extr_var is not None else 0
    n_in = 8 if st.intr_var is not None else 0
    H_x = np.zeros((2 * M, 6 * M + extra + n_in))
    Hth = W @ H_th
    Hp = W @ H_p
    for m in range(M):
        H_x[2 * m:2 * m + 2, 6 * m:6 * m + 3] = Hth[m]
        H_x[2 * m:2 * m + 2, 6 * m + 3:6 * m + 6] = Hp[m]
    if extra:
        order.append(st.extr_var)
        H_x[:, 6 * M:6 * M + 3] = (W @ H_phi).reshape(-1, 3)
        H_x[:, 6 * M + 3:6 * M + 6] = (W @ H_pc).reshape(-1, 3)
    if n_in:
        order.append(st.intr_var)
        H_x[:, 6 * M + extra:] = whitened_intrinsics_jacobian(st.camera, z_lin, st.pixel_sigma
                                                              ).reshape(-1, 8)
    H_f = (W @ H_f).reshape(-1, 3)
    return order, H_x, H_f, r, p_FinC


def robust_triangulate(st: State, tr: Track, opts, stats):
    """Triangulate, then drop single observations whose whitened residual fails a 99.9 %
    2-dof gate (gross outliers: a wrong pixel on the right track) and re-triangulate.

    Returns (p_FinG, track) with the kept observations, or (None, track).
    """
    for _ in range(3):
        if len(tr.times) < 2:
            return None, tr
        cl = [st.clones[t] for t in tr.times]
        R = np.stack([c.R_ItoG for c in cl])
        p = np.stack([c.p_IinG for c in cl])
        xn = np.asarray(tr.xn)
        W = np.asarray(tr.W)
        pf = triangulate(R, p, xn, W, st.R_CtoI, st.p_CinI, opts.max_triangulation_iters,
                         opts.triangulation_min_depth_m, opts.triangulation_max_depth_m,
                         opts.max_baseline_ratio)
        if pf is None:
            return None, tr
        _, _, z = predict(R, p, pf, st.R_CtoI, st.p_CinI)
        e = np.einsum("mij,mj->mi", W, xn - z)
        e2 = np.sum(e * e, axis=1)
        worst = int(np.argmax(e2))
        if e2[worst] <= OBS_GATE * opts.chi2_multiplier or len(tr.times) <= opts.min_track_length:
            return pf, tr
        stats["outlier_obs"] = stats.get("outlier_obs", 0) + 1
        keep = [i for i in range(len(tr.times)) if i != worst]
        tr = Track([tr.times[i] for i in keep], [tr.xn[i] for i in keep], [tr.W[i] for i in keep])
    return pf, tr


def slam_initialize_inplace(st: State, tid: int, tr: Track, opts, stats) -> bool:
    """Delayed SLAM-feature initialization from a long track (OpenVINS-style).

    Triangulate; split the whitened system with a QR of H_f into an invertible 3-row part
    (initializes the feature and its cross-covariances) and a nullspace part (a normal,
    gated EKF update).  Global XYZ parameterization; FEJ = the initial estimate.
    """
    pf, tr = robust_triangulate(st, tr, opts, stats)
    if pf is None:
        stats["triangulation_failed"] += 1
        return False
    order, H_x, H_f, r, _ = feature_system(st, tr, pf, pf, opts.use_fej)
    Q, _ = qr(H_f, mode="full", check_finite=False)
    Hx_p = Q.T @ H_x
    Hf_p = Q.T @ H_f
    r_p = Q.T @ r
    H_x1, H_f1, r1 = Hx_p[:3], Hf_p[:3], r_p[:3]
    H_x2, r2 = Hx_p[3:], r_p[3:]
    if sh.chi2_value(st, order, H_x2, r2) > chi2_threshold(len(r2), opts.chi2_multiplier):
        stats["rejected_chi2"] += 1
        return False
    pf = pf + np.linalg.solve(H_f1, r1)        # residual of the invertible part -> 0
    var = sh.Var("slam", 3, key=tid)
    sh.initialize_invertible_inplace(st, var, order, H_x1, H_f1, np.zeros(3))
    st.slam[tid] = sh.SlamFeature(tid, pf.copy(), var, pf.copy(), st.t)
    if len(r2):
        sh.ekf_update_inplace(st, order, H_x2, r2)
    return True
