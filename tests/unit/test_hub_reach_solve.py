"""Restricted triangular solves (zenvio.hub.solver.reach_solve) against plain dense solves."""
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

import zenvio.hub.solver.reach_solve as reach_solve
from zenvio.hub.solver.reach_solve import ReachSolver, etree_parent, reach
from zenvio.hub.solver.sparse_chol import SchurCholesky, SparseCholesky


def _chain_with_patches(n: int, seed: int) -> sp.csc_matrix:
    """SPD matrix shaped like a trajectory Hessian: a banded chain plus random patches."""
    rng = np.random.default_rng(seed)
    H = sp.diags([np.full(n - 1, -1.0), np.full(n, 4.0), np.full(n - 1, -1.0)], [-1, 0, 1]).tolil()
    for _ in range(n // 4):
        i, j = rng.integers(0, n, 2)
        H[i, j] = H[j, i] = 0.3
    H = sp.csc_matrix(H)
    return sp.csc_matrix(H + sp.eye(n) * (abs(H).sum(axis=1).max() + 1.0))


def _factor(n: int, seed: int):
    f = SparseCholesky(_chain_with_patches(n, seed), backend="cholmod")
    L, P = f._lower_factor()
    L.sort_indices()
    return f, L, P


def test_reach_holds_the_support_of_every_forward_solve():
    _, L, _ = _factor(300, 0)
    rng = np.random.default_rng(1)
    rows = rng.choice(300, 7, replace=False)
    R = reach(etree_parent(L), rows)
    b = np.zeros(300)
    b[rows] = rng.standard_normal(7)
    x = sla.solve_triangular(L.toarray(), b, lower=True)
    outside = np.setdiff1d(np.arange(300), R)
    assert np.all(np.abs(x[outside]) == 0.0)
    assert np.all(np.isin(rows, R))


@pytest.mark.parametrize("fill", [0.0, 0.3, 1.1])  # all dense, mixed, all sparse off-diagonal blocks
def test_restricted_solves_equal_dense_triangular_solves(monkeypatch, fill):
    monkeypatch.setattr(reach_solve, "DENSE_MIN_FILL", fill)
    _, L, _ = _factor(400, 2)
    rng = np.random.default_rng(3)
    rows = rng.choice(400, 12, replace=False)
    rs = ReachSolver(L, rows, block=16)
    Ld = L.toarray()[np.ix_(rs.R, rs.R)]
    b = rng.standard_normal((len(rs.R), 5))
    np.testing.assert_allclose(rs.solve_L(b), sla.solve_triangular(Ld, b, lower=True), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rs.solve_Lt(b), sla.solve_triangular(Ld.T, b, lower=False),
                               rtol=1e-12, atol=1e-12)
    # the full L: x = L⁻¹ b for b on `rows` is x_R = L_RR⁻¹ b_R and zero elsewhere
    full = np.zeros((400, 2))
    full[rows] = rng.standard_normal((12, 2))
    x = sla.solve_triangular(L.toarray(), full, lower=True)
    np.testing.assert_allclose(rs.solve_L(full[rs.R]), x[rs.R], rtol=1e-12, atol=1e-12)


def _constraint_rows(n: int, m: int, seed: int) -> sp.csr_matrix:
    """(m, n) sparse rows, each on a few columns (like common-feature constraints)."""
    rng = np.random.default_rng(seed)
    r = np.repeat(np.arange(m), 4)
    c = rng.integers(0, n, 4 * m)
    return sp.csr_matrix((rng.standard_normal(4 * m), (r, c)), shape=(m, n))


def test_inv_quadratic_restricted_equals_full_solves():
    H = _chain_with_patches(500, 4)
    A = _constraint_rows(500, 30, 5)
    f = SparseCholesky(H, backend="cholmod")
    rs, _ = f.reach_solver(A)
    assert len(rs.R) < 500  # the test is about a reach smaller than the factor
    want = (A @ np.linalg.solve(H.toarray(), A.T.toarray()))
    for restricted in (True, False):
        got = np.hstack([out for _, out in f.inv_quadratic_cols(A, block=7, restricted=restricted)])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_schur_inv_quadratic_uses_the_pose_system_reach():
    """Points eliminated first (3x3 blocks), then the pose system: same A H⁻¹ Aᵀ."""
    rng = np.random.default_rng(6)
    nk, F = 60, 20
    Hk = _chain_with_patches(nk, 7).toarray()
    J = np.zeros((3 * F * 2, nk + 3 * F))
    for f in range(F):  # each point seen from two poses
        for s, k in enumerate(rng.choice(nk, 2, replace=False)):
            r = 6 * f + 3 * s
            J[r:r + 3, k] = rng.standard_normal(3)
            J[r:r + 3, nk + 3 * f: nk + 3 * f + 3] = rng.standard_normal((3, 3))
    H = sp.csc_matrix(J.T @ J + sp.block_diag([Hk, np.eye(3 * F)]).toarray())
    A = _constraint_rows(nk + 3 * F, 9, 8)
    f = SchurCholesky(H, nk + 3 * np.arange(F), backend="cholmod")
    want = A @ np.linalg.solve(H.toarray(), A.T.toarray())
    got = np.hstack([out for _, out in f.inv_quadratic_cols(A, block=4)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
