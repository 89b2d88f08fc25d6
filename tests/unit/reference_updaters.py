"""Per-feature reference implementations of the MSCKF and SLAM updates.

One feature at a time, written for reading: the batched updates that run
(zenvio.agent.estimator.updaters) are tested equal to these (test_estimator_batched.py,
test_estimator_intrinsics.py).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import qr

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.slam_init import feature_system, robust_triangulate
from zenvio.agent.estimator.state import State, Var
from zenvio.agent.estimator.updaters import chi2_threshold, compress


def nullspace_project(H_x, H_f, r):
    """Left-nullspace projection (eqs 16-17): Q2^T H_f = 0 via a complete QR of H_f."""
    Q, _ = qr(H_f, mode="full", check_finite=False)
    Q2 = Q[:, 3:]
    return Q2.T @ H_x, Q2.T @ r


def reference_msckf_update_inplace(st: State, tracks: dict, opts, stats) -> list:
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


def reference_slam_update_inplace(st: State, obs: dict, opts, stats) -> list:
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


