"""Exact CM (Theorem 2) against the merged BLS baseline (Theorem 1), CM covariance
(Appendix C) against the inverse BLS Hessian, single-map BLS accuracy."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sla

import zenvio.hub.solver.cm as cm
from bench.merge_synth import make_problem, truth_tau
from zenvio.hub.solver.bls import (
    FACTOR_KINDS,
    FactorChooser,
    GaussNewtonOptions,
    merged_hessian,
    solve_merged_bls,
    solve_single_map,
)
from zenvio.hub.solver.cm import PackedLower, cm_covariance, rfp_index, solve_cm
from zenvio.hub.solver.problem import KF_DIM, tau_columns
from zenvio.hub.solver.spanning_tree import component_problem, initialize_transforms
from zenvio.hub.solver.sparse_chol import SparseCholesky

TIGHT = GaussNewtonOptions(tol_per_dim=1e-11, max_iterations=30)


@pytest.fixture(scope="module")
def merged():
    maps, common, truth, true_maps = make_problem(1, n_agents=3, n_kf=16, n_landmarks=260)
    sm, G0 = [], []
    for m in maps:
        est, fac, info = solve_single_map(m, TIGHT)
        assert info.converged
        sm.append(est)
        G0.append(fac)
    init = initialize_transforms(sm, common, np.random.default_rng(7))
    assert len(init.components) == 1
    comp = init.components[0]
    cmaps, ccommon = component_problem(sm, init.common, comp)
    cm = solve_cm(cmaps, ccommon, init.tau[0], [G0[a] for a in comp], TIGHT)
    bls = solve_merged_bls(cmaps, ccommon, init.tau[0], TIGHT)
    return dict(truth=truth, true_maps=true_maps, comp=comp, maps=cmaps, common=ccommon,
                init=init, cm=cm, bls=bls, single=sm)


def test_single_map_bls_is_accurate(merged):
    for est, true in zip(merged["single"], merged["true_maps"]):
        err = np.linalg.norm(est.p_IinG - true.p_IinG, axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.05  # initial noise was 2 cm/axis + drift


def test_exact_cm_equals_bls(merged):
    cmaps, ctau, cinfo, _ = merged["cm"]
    bmaps, btau, binfo, _, _ = merged["bls"]
    assert cinfo.converged and binfo.converged
    scale = max(np.abs(m.p_IinG).max() for m in bmaps)
    for a, b in zip(cmaps, bmaps):
        assert np.abs(a.p_IinG - b.p_IinG).max() < 1e-6 * scale
        assert np.abs(a.v_IinG - b.v_IinG).max() < 1e-6 * max(1, np.abs(b.v_IinG).max())
        rel = np.abs(a.feat_param - b.feat_param).max() / np.abs(b.feat_param).max()
        assert rel < 1e-6
    assert np.abs(ctau.yaw - btau.yaw).max() < 1e-6
    assert np.abs(ctau.t - btau.t).max() < 1e-6 * scale
    # constraints satisfied at the CM solution
    assert cinfo.cost[-1] < 1e-12


def test_merge_recovers_true_transforms(merged):
    truth, comp = merged["truth"], merged["comp"]
    yaw, t, _ = truth_tau(truth)
    _, ctau, _, _ = merged["cm"]
    for i, a in enumerate(comp):
        assert abs(np.angle(np.exp(1j * (ctau.yaw[i] - yaw[a])))) < np.deg2rad(0.5)
        assert np.linalg.norm(ctau.t[i] - t[a]) < 0.1


def test_cm_covariance_equals_inverse_bls_hessian_block(merged):
    cmaps, ctau, _, F = merged["cm"]
    # the BLS Hessian at the CM solution (duplicates already consistent there)
    H, lay = merged_hessian(cmaps, merged["common"], ctau)
    fac = SparseCholesky(H)
    sel_cm, sel_bls = [], []
    tcol = tau_columns(ctau)
    for j in range(len(cmaps)):
        idx = np.r_[0:6, KF_DIM * (cmaps[j].n_kf - 1) + np.arange(6)]  # first/last pose
        sel_cm.append((j, idx))
        sel_bls.append(lay.kf_col[j] + idx)
    tau_idx = np.concatenate([tcol[j] + np.arange(4) for j in np.flatnonzero(ctau.has)])
    sel_cm.append(("tau", tau_idx))
    sel_bls.append(np.concatenate([lay.tau_col[j] + np.arange(4) for j in np.flatnonzero(ctau.has)]))
    P_cm = cm_covariance(F, [m.dim for m in cmaps], sel_cm)
    cols = np.concatenate(sel_bls)
    E = np.zeros((H.shape[0], len(cols)))
    E[cols, np.arange(len(cols))] = 1.0
    P_bls = fac.solve(E)[cols]
    assert np.all(np.linalg.eigvalsh(0.5 * (P_cm + P_cm.T)) > 0)
    np.testing.assert_allclose(P_cm, P_bls, rtol=1e-5, atol=1e-9 * np.abs(P_bls).max())


def test_memory_lean_cm_equals_bls(merged):
    """keep_factors=False (every G_j spilled whole, K_jᵀK_j written out, KᵀK summed apart)."""
    init = merged["init"]
    cmaps, ctau, info, F = solve_cm(merged["maps"], merged["common"], init.tau[0], None, TIGHT,
                                    keep_factors=False)
    bmaps, btau, _, _, _ = merged["bls"]
    assert info.converged and F is None
    for a, b in zip(cmaps, bmaps):
        assert np.abs(a.p_IinG - b.p_IinG).max() < 1e-6 * max(1.0, np.abs(b.p_IinG).max())
    assert np.abs(ctau.yaw - btau.yaw).max() < 1e-6


@pytest.mark.parametrize("n", [1, 2, 5, 8, 13])
def test_packed_KtK_layout_and_factor(n):
    """KᵀK in rectangular full packed form (half the memory): the index map matches
    LAPACK's dtrttf, and its Cholesky solves equal the dense ones."""

    rng = np.random.default_rng(n)
    X = rng.normal(size=(n + 3, n))
    M = X.T @ X + n * np.eye(n)
    arf, _ = sla.lapack.dtrttf(np.asfortranarray(M), transr="N", uplo="L")
    i, j = np.tril_indices(n)
    rfp = np.zeros(n * (n + 1) // 2)
    rfp[rfp_index(i, j, n)] = M[i, j]
    np.testing.assert_array_equal(rfp, arf)
    T = PackedLower.factor_inplace(rfp, n)
    L = np.linalg.cholesky(M)
    b = rng.normal(size=(n, 2))
    np.testing.assert_allclose(T.solve(b), np.linalg.solve(L, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.solve(b[:, 0], trans=True), np.linalg.solve(L.T, b[:, 0]), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(T.to_dense(), L, rtol=1e-10, atol=1e-12)


def test_written_KtK_parts_sum_to_the_in_place_accumulation(tmp_path, monkeypatch):
    """Memory-lean CM: K_jᵀK_j written block by block and read back in small row chunks
    adds the same RFP entries as the in-place accumulation (eqs 39-40)."""

    rng = np.random.default_rng(0)
    n = 37
    rows = np.sort(rng.choice(n, 23, replace=False))
    M = rng.normal(size=(23, 23))
    M = M @ M.T

    class Blocks:  # stands in for a factor: yields column blocks of A H⁻¹ Aᵀ
        def inv_quadratic_cols(self, A, timer=None):
            for s0 in range(0, 23, 5):
                sl = slice(s0, min(23, s0 + 5))
                yield sl, M[:, sl].copy()

    ref = (np.zeros(n * (n + 1) // 2), n)
    cm._add_inv_quadratic_inplace(ref, Blocks(), rows, None)
    monkeypatch.setattr(cm, "_REPLAY_ENTRIES", 7)  # several chunks per block
    path = tmp_path / "KtK.bin"
    with open(path, "wb") as fh:
        slices = cm._write_inv_quadratic(fh, Blocks(), rows, None)
    out = np.zeros_like(ref[0])
    for _ in range(2):  # two agents' parts add up
        with open(path, "rb") as fh:
            cm._add_written_inplace(out, n, fh, rows, slices)
    np.testing.assert_array_equal(out, 2 * ref[0])
    D = cm.PackedLower(out / 2, n).to_dense()  # the lower triangle of M on rows x rows
    np.testing.assert_allclose(D[np.ix_(rows, rows)], np.tril(M))


@pytest.mark.parametrize("factor,mode,ordering", [("schur", "supernodal", "metis"), ("sparse", "supernodal", "amd"),
                                                  ("sparse", "simplicial", "metis"), ("auto", "auto", "metis")])
def test_memory_lean_cm_equals_bls_for_every_factor_choice(merged, factor, mode, ordering):
    """Each G_j kind / CHOLMOD mode / ordering (supernodal: converted to simplicial before
    the K_jᵀK_j solves, spilled and restored) gives the BLS solution."""

    opts = replace(TIGHT, factor=factor, chol_mode=mode, ordering=ordering)
    cmaps, ctau, info, _ = solve_cm(merged["maps"], merged["common"], merged["init"].tau[0], None, opts,
                                    keep_factors=False)
    bmaps, btau, _, _, _ = merged["bls"]
    assert info.converged
    for a, b in zip(cmaps, bmaps):
        assert np.abs(a.p_IinG - b.p_IinG).max() < 1e-6 * max(1.0, np.abs(b.p_IinG).max())
    assert np.abs(ctau.yaw - btau.yaw).max() < 1e-6


def test_factor_chooser_tries_each_kind_then_picks_the_cheaper_for_the_rhs_count():
    c = FactorChooser()
    assert c.pick(100) == FACTOR_KINDS[0]
    c.record(FACTOR_KINDS[0], nnz=1000, factor_s=1.0, rhs_s=0.5, n_rhs=100)  # cheap factor, dear solves
    assert c.pick(100) == FACTOR_KINDS[1]  # not measured yet: tried next
    c.record(FACTOR_KINDS[1], nnz=2000, factor_s=4.0, rhs_s=0.2, n_rhs=100)  # per nnz: 2e-3, 1e-6
    # per nnz of H: kind 0 costs 1e-3 + r 5e-6, kind 1 2e-3 + r 1e-6: equal at r = 250
    assert c.pick(0) == FACTOR_KINDS[0] and c.pick(200) == FACTOR_KINDS[0]
    assert c.pick(300) == FACTOR_KINDS[1] and c.pick(5000) == FACTOR_KINDS[1]
    c.record(FACTOR_KINDS[0], nnz=1000, factor_s=1.0)  # no right-hand sides: solve cost kept
    assert c.pick(300) == FACTOR_KINDS[1]


def test_transform_covariance_of_the_memory_lean_solve_is_the_bls_one(merged):
    """info.tau_cov = (T22 T22ᵀ)⁻¹ (App. C), kept by the memory-lean solve too, equals the tau
    block of the inverse BLS Hessian at the solution (what `zenvio merge --out` and the hub
    report as each transform's covariance)."""
    init = merged["init"]
    cmaps, ctau, info, _ = solve_cm(merged["maps"], merged["common"], init.tau[0], None, TIGHT, keep_factors=False)
    assert info.converged and info.tau_cov.shape == (4 * int(ctau.has.sum()),) * 2
    H, lay = merged_hessian(cmaps, merged["common"], ctau)
    cols = np.concatenate([lay.tau_col[j] + np.arange(4) for j in np.flatnonzero(ctau.has)])
    E = np.zeros((H.shape[0], len(cols)))
    E[cols, np.arange(len(cols))] = 1.0
    P_bls = SparseCholesky(H).solve(E)[cols]
    np.testing.assert_allclose(info.tau_cov, P_bls, rtol=1e-4, atol=1e-9 * np.abs(P_bls).max())
