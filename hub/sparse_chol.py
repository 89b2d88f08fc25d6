"""One small interface over sparse Cholesky: CHOLMOD (supernodal) or qdldl (pip-only).

With Jacobi scaling S and a fill-reducing permutation P, P S H S Pᵀ = L Lᵀ, so
G = S⁻¹ Pᵀ L satisfies G Gᵀ = H: it is the Cholesky factor
of the CM paper (G Gᵀ = H, eq 24) up to the permutation; ``solve_G`` applies G⁻¹ and
``solve_Gt`` applies G⁻ᵀ, the two triangular solves of (24) and of Theorem 2.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # scikit-sparse (CHOLMOD); the fallback keeps a pip-only install working
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, cholesky as _cholmod
except ImportError:  # pragma: no cover - exercised only without scikit-sparse
    _cholmod = None
    CholmodNotPositiveDefiniteError = RuntimeError

BACKENDS = ("cholmod", "qdldl")


def default_backend() -> str:
    return "cholmod" if _cholmod is not None else "qdldl"


class NotPositiveDefinite(ValueError):
    """The Hessian could not be factored (rank deficient: a gauge or observability gap)."""


class SparseCholesky:
    """Factor of a sparse SPD matrix H (n, n).

    solve(b) = H⁻¹ b; solve_G(b) = G⁻¹ b; solve_Gt(y) = G⁻ᵀ y; b may be dense (n,) /
    (n, k) or scipy sparse (n, k) (CHOLMOD keeps sparse results sparse).
    """

    def __init__(self, H: sp.spmatrix, backend: str | None = None) -> None:
        self.backend = backend or default_backend()
        if self.backend not in BACKENDS:
            raise ValueError(f"sparse_chol backend: expected one of {BACKENDS}, got {self.backend!r}")
        H = sp.csc_matrix(H)
        self.n = H.shape[0]
        # Symmetric Jacobi scaling S H S (S = diag(H)^-1/2): the same factor up to S
        # (G = S⁻¹ Pᵀ L), but IMU, prior and far-feature columns differ by ~1e12 in scale,
        # which otherwise trips CHOLMOD's positive-definiteness test.
        d = H.diagonal()
        if np.any(d <= 0):
            raise NotPositiveDefinite(f"Hessian has {int(np.sum(d <= 0))} non-positive diagonal entries")
        self._s = 1.0 / np.sqrt(d)
        S = sp.diags(self._s)
        H = sp.csc_matrix(S @ H @ S)
        if self.backend == "cholmod":
            if _cholmod is None:
                raise ValueError("sparse_chol backend 'cholmod' needs scikit-sparse")
            try:
                self._f = _cholmod(H, mode="supernodal")
            except CholmodNotPositiveDefiniteError as exc:
                raise NotPositiveDefinite(str(exc)) from exc
        else:
            import qdldl

            L, D, P = qdldl.Solver(H).factors()
            if np.any(D <= 0):
                raise NotPositiveDefinite("qdldl: non-positive pivot")
            self._L = (sp.eye(self.n, format="csc") + L) @ sp.diags(np.sqrt(D))
            self._L = sp.csr_matrix(self._L)
            self._P = P
            self._Pinv = np.argsort(P)

    def factor_nnz(self) -> int:
        """Nonzeros of L (a copy is made for CHOLMOD's supernodal factor: diagnostics only)."""
        return int(self._f.L().nnz) if self.backend == "cholmod" else int(self._L.nnz)

    def solve(self, b):
        return self.solve_Gt(self.solve_G(b))

    def _scale(self, b):
        if sp.issparse(b):
            return sp.csc_matrix(sp.diags(self._s) @ b)
        return (self._s[:, None] * b) if np.ndim(b) == 2 else self._s * b

    def solve_G(self, b):
        b = self._scale(b)
        if self.backend == "cholmod":
            return self._f.solve_L(self._f.apply_P(b), use_LDLt_decomposition=False)
        bp = b[self._P]
        if sp.issparse(bp):
            bp = bp.toarray()
        return spla.spsolve_triangular(self._L, bp, lower=True)

    def solve_Gt(self, y):
        if self.backend == "cholmod":
            return self._scale(self._f.apply_Pt(self._f.solve_Lt(y, use_LDLt_decomposition=False)))
        if sp.issparse(y):
            y = y.toarray()
        x = spla.spsolve_triangular(sp.csr_matrix(self._L.T), y, lower=False)
        return self._scale(x[self._Pinv])
