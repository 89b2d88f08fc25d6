"""MSCKF (CI-VIO §IV-A, eqs 15-17) and FEJ SLAM-feature (§IV-B) updaters.

Updaters build whitened (H_order, H, r) and hand them to agent.estimator.state, the one
owner of the covariance.  Chi-square gating at 95 % (times a configurable multiplier).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import qr
from scipy.stats import chi2

from agent.estimator import state as sh
from agent.estimator.camera import pixel_residual_system, whitened_intrinsics_jacobian
from agent.estimator.features import jacobians, predict, triangulate
from agent.estimator.state import State, Var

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


def nullspace_project(H_x, H_f, r):
    """Left-nullspace projection (eqs 16-17): Q2^T H_f = 0 via a complete QR of H_f."""
    Q, _ = qr(H_f, mode="full", check_finite=False)
    Q2 = Q[:, 3:]
    return Q2.T @ H_x, Q2.T @ r


def compress(H, r):
    """Measurement compression: H = Q1 R1 -> (R1, Q1^T r) when rows exceed columns."""
    if H.shape[0] <= H.shape[1]:
        return H, r
    Q1, R1 = np.linalg.qr(H, mode="reduced")
    return R1, Q1.T @ r


_OBS_GATE = float(chi2.ppf(0.999, 2))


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
        if e2[worst] <= _OBS_GATE * opts.chi2_multiplier or len(tr.times) <= opts.min_track_length:
            return pf, tr
        stats["outlier_obs"] = stats.get("outlier_obs", 0) + 1
        keep = [i for i in range(len(tr.times)) if i != worst]
        tr = Track([tr.times[i] for i in keep], [tr.xn[i] for i in keep], [tr.W[i] for i in keep])
    return pf, tr


def msckf_update_inplace(st: State, tracks: dict, opts, stats) -> list:
    """Triangulate, project, gate and apply one stacked MSCKF update.  Returns used ids."""
    if not tracks:
        return []
    all_clones = [c.var for c in st.clones.values()]
    col_of = {id(v): 6 * i for i, v in enumerate(all_clones)}
    calib = [v for v in (st.extr_var, st.intr_var) if v is not None]
    nx = 6 * len(all_clones) + sum(v.size for v in calib)
    calib_col = {}
    c0 = 6 * len(all_clones)
    for v in calib:
        calib_col[id(v)] = c0
        c0 += v.size
    rows_H, rows_r, used = [], [], []
    for tid, tr in tracks.items():
        pf, tr = robust_triangulate(st, tr, opts, stats)
        if pf is None:
            stats["triangulation_failed"] += 1
            continue
        order, H_x, H_f, r, _ = feature_system(st, tr, pf, pf, opts.use_fej)
        H_x, r = nullspace_project(H_x, H_f, r)
        if chi2_value_local(st, order, H_x, r) > chi2_threshold(len(r), opts.chi2_multiplier):
            stats["rejected_chi2"] += 1
            continue
        Hfull = np.zeros((len(r), nx))
        k = 0
        for v in order:
            c0 = col_of[id(v)] if v.kind == "clone" else calib_col[id(v)]
            Hfull[:, c0:c0 + v.size] = H_x[:, k:k + v.size]
            k += v.size
        rows_H.append(Hfull)
        rows_r.append(r)
        used.append(tid)
    if not used:
        return []
    H = np.concatenate(rows_H)
    r = np.concatenate(rows_r)
    H, r = compress(H, r)
    order = all_clones + calib
    sh.ekf_update_inplace(st, order, H, r)
    return used


def chi2_value_local(st, order, H, r):
    return sh.chi2_value(st, order, H, r)


def slam_update_inplace(st: State, obs: dict, opts, stats) -> list:
    """EKF update of SLAM features observed in the newest clone, FEJ Jacobians.

    obs: track_id -> Track with the single newest observation.  Returns ids rejected.
    """
    rejected = []
    rows = []
    for tid, tr in obs.items():
        f = st.slam[tid]
        lin = f.p_fej if opts.use_fej else f.p_FinG
        order, H_x, H_f, r, p_FinC = feature_system(st, tr, lin, f.p_FinG, opts.use_fej)
        if np.any(p_FinC[:, 2] <= 0):
            rejected.append(tid)
            continue
        order = order + [f.var]
        H = np.concatenate([H_x, H_f], axis=1)
        if sh.chi2_value(st, order, H, r) > chi2_threshold(len(r), opts.chi2_multiplier):
            stats["rejected_chi2"] += 1
            rejected.append(tid)
            continue
        rows.append((order, H, r))
    if rows:
        # One stacked update over the union of variables.
        union: list[Var] = []
        seen = set()
        for order, _, _ in rows:
            for v in order:
                if id(v) not in seen:
                    seen.add(id(v))
                    union.append(v)
        off = {}
        c = 0
        for v in union:
            off[id(v)] = c
            c += v.size
        Hs, rs = [], []
        for order, H, r in rows:
            Hf = np.zeros((len(r), c))
            k = 0
            for v in order:
                Hf[:, off[id(v)]:off[id(v)] + v.size] = H[:, k:k + v.size]
                k += v.size
            Hs.append(Hf)
            rs.append(r)
        sh.ekf_update_inplace(st, union, np.concatenate(Hs), np.concatenate(rs))
    return rejected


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
