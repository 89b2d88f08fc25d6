"""The sparse Cholesky interface: both backends give G Gᵀ = H and the same solves."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from hub.sparse_chol import NotPositiveDefinite, SparseCholesky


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
