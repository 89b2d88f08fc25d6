"""The sparse Cholesky interface: both backends give G Gᵀ = H and the same solves."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import scipy.sparse as sp

from zenvio.hub.solver.sparse_chol import NotPositiveDefinite, SchurCholesky, SparseCholesky


@pytest.mark.parametrize("backend", ["cholmod", "qdldl"])
def test_factor_solves_and_triangular_halves(backend):
    rng = np.random.default_rng(0)
    A = sp.random(60, 60, 0.05, random_state=1)
    D = sp.diags(10.0 ** rng.uniform(-3, 9, 60))  # badly scaled, like IMU vs far points
    H = sp.csc_matrix(D @ (A @ A.T + sp.eye(60)) @ D)
    f = SparseCholesky(H, backend)
    b = rng.normal(size=60)
    x = f.solve(b)
    np.testing.assert_allclose(x, np.linalg.solve(H.toarray(), b), rtol=1e-6)
    # G⁻ᵀ G⁻¹ = H⁻¹ and (G⁻¹ H G⁻ᵀ) = I
    E = np.eye(60)
    Gi = f.solve_G(E)
    np.testing.assert_allclose(Gi @ H.toarray() @ Gi.T, E, atol=1e-7)
    np.testing.assert_allclose(f.solve_Gt(f.solve_G(b)), x, rtol=1e-9)
    Bs = sp.csc_matrix(sp.random(60, 4, 0.1, random_state=2))
    np.testing.assert_allclose(np.asarray(f.solve_G(Bs).todense() if sp.issparse(f.solve_G(Bs))
                                          else f.solve_G(Bs)), Gi @ Bs.toarray(), atol=1e-9)


def test_indefinite_raises():
    H = sp.csc_matrix(np.diag([1.0, -1.0, 2.0]))
    with pytest.raises(NotPositiveDefinite):
        SparseCholesky(H)


def _ba_like_hessian(rng, n_pose=24, n_pts=15):
    """H = JᵀJ of a bundle-adjustment-like Jacobian: rows touch 6 pose columns and one
    3-column point (so H restricted to the points is 3x3 block diagonal)."""
    n = n_pose + 3 * n_pts
    rows = []
    for f in range(n_pts):
        for _ in range(4):
            r = np.zeros((2, n))
            k = rng.integers(0, n_pose - 5)
            r[:, k:k + 6] = rng.normal(size=(2, 6))
            r[:, n_pose + 3 * f: n_pose + 3 * f + 3] = rng.normal(size=(2, 3))
            rows.append(r)
    J = np.vstack(rows + [np.eye(n)[:n_pose] * 0.1])  # a prior on the poses (gauge)
    D = np.diag(10.0 ** rng.uniform(-2, 4, n))  # badly scaled columns
    return sp.csc_matrix(D @ J.T @ J @ D), n_pose + 3 * np.arange(n_pts)


@pytest.mark.parametrize("backend", ["cholmod", "qdldl"])
def test_schur_factor_is_a_cholesky_factor_of_H(backend):
    rng = np.random.default_rng(3)
    H, pc = _ba_like_hessian(rng)
    n = H.shape[0]
    f = SchurCholesky(H, pc, backend)
    Hd = H.toarray()
    Gi = f.solve_G(np.eye(n))
    np.testing.assert_allclose(Gi @ Hd @ Gi.T, np.eye(n), atol=1e-7)  # G Gᵀ = H
    b = rng.normal(size=n)
    np.testing.assert_allclose(f.solve(b), np.linalg.solve(Hd, b), rtol=1e-6)
    np.testing.assert_allclose(f.solve_Gt(f.solve_G(b)), f.solve(b), rtol=1e-12)
    A = sp.csr_matrix(sp.random(7, n, 0.2, random_state=4))
    Q = np.zeros((7, 7))
    for sl, blk in f.inv_quadratic_cols(A, block=3):
        Q[:, sl] = blk
    ref = A.toarray() @ np.linalg.solve(Hd, A.toarray().T)
    np.testing.assert_allclose(Q, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
    full = SparseCholesky(H, backend)
    Q2 = np.zeros((7, 7))
    for sl, blk in full.inv_quadratic_cols(A, block=4):
        Q2[:, sl] = blk
    np.testing.assert_allclose(Q2, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def test_schur_factor_rejects_coupled_points():
    H, pc = _ba_like_hessian(np.random.default_rng(5))
    Hd = H.toarray()
    a, b = pc[0], pc[1]
    Hd[a, b] = Hd[b, a] = 1e-3 * np.sqrt(Hd[a, a] * Hd[b, b])  # two points coupled
    with pytest.raises(ValueError, match="block diagonal"):
        SchurCholesky(sp.csc_matrix(Hd), pc)


@pytest.mark.parametrize("backend", ["cholmod", "qdldl"])
def test_spilled_factor_reads_back_to_the_same_solves(backend, tmp_path):
    """spill_inplace drops the whole factor (the pose-system factor too); after
    restore_inplace the solves (triangular, with the read-back L) equal the original's,
    and a shallow copy's spill leaves the original factor in memory and usable."""

    rng = np.random.default_rng(5)
    H, pc = _ba_like_hessian(rng)
    n = H.shape[0]
    b = rng.normal(size=(n, 3))
    for f in (SchurCholesky(H, pc, backend), SparseCholesky(H, backend)):
        x, y = f.solve(b), f.solve_G(b)
        g = copy.copy(f)
        g.spill_inplace(str(tmp_path / f"G_{type(f).__name__}.npz"))
        inner = g._S if isinstance(g, SchurCholesky) else g
        assert inner._f is None and inner._L is None  # nothing of the factor left in memory
        np.testing.assert_allclose(f.solve(b), x, rtol=1e-12)  # the original is untouched
        g.restore_inplace()
        np.testing.assert_allclose(g.solve(b), x, rtol=1e-10, atol=1e-12 * np.abs(x).max())
        np.testing.assert_allclose(g.solve_G(b), y, rtol=1e-10, atol=1e-12 * np.abs(y).max())
        np.testing.assert_allclose(g.solve_Gt(g.solve_G(b[:, 0])), x[:, 0], rtol=1e-10,
                                   atol=1e-12 * np.abs(x).max())


@pytest.mark.parametrize("ordering", ["metis", "amd", "default"])
def test_modes_and_orderings_give_the_same_solves(ordering, tmp_path):
    """simplicial / supernodal / auto with each ordering: the same H⁻¹ and G⁻¹ (G Gᵀ = H);
    a supernodal factor converted to simplicial for many right-hand sides
    (prepare_many_solves) solves the same, and spills and restores like the others."""

    rng = np.random.default_rng(8)
    H, pc = _ba_like_hessian(rng, n_pose=90, n_pts=60)
    n = H.shape[0]
    Hd = H.toarray()
    b = rng.normal(size=(n, 5))
    ref = np.linalg.solve(Hd, b)
    for mode in ("simplicial", "supernodal", "auto"):
        for f in (SparseCholesky(H, mode=mode, ordering=ordering), SchurCholesky(H, pc, mode=mode, ordering=ordering)):
            x1 = f.solve(b[:, 0])  # one right-hand side: the factor as CHOLMOD made it
            np.testing.assert_allclose(x1, ref[:, 0], rtol=1e-6, atol=1e-9 * np.abs(ref).max())
            x = f.solve(b)  # many: a supernodal factor is converted first
            inner = f._S if isinstance(f, SchurCholesky) else f
            assert inner._simplicial
            np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
            Gi = f.solve_G(np.eye(n))
            np.testing.assert_allclose(Gi @ Hd @ Gi.T, np.eye(n), atol=1e-7)
            f.spill_inplace(str(tmp_path / f"{mode}.npz"))
            f.restore_inplace()
            np.testing.assert_allclose(f.solve(b), x, rtol=1e-9, atol=1e-12 * np.abs(x).max())


def test_unknown_ordering_is_rejected():
    with pytest.raises(ValueError, match="ordering"):
        SparseCholesky(sp.eye(3, format="csc"), ordering="fastest")
