"""Triangular solves restricted to the elimination-tree reach of sparse right-hand sides.

For L (n, n) lower triangular (a Cholesky factor, L Lᵀ = P S H S Pᵀ) and a right-hand
side supported on the rows T, x = L⁻¹ b is supported on R = T and every etree ancestor
of T (the reach: Gilbert & Peierls), and x_R = L_RR⁻¹ b_R. The backward solve
Lᵀ z = y reads, for each row of R, only rows that are its ancestors, so z_R = L_RR⁻ᵀ y_R
for y supported on R. Hence, for A (m, n) whose columns lie in T,

    A L⁻ᵀ L⁻¹ Aᵀ = A_R L_RR⁻ᵀ L_RR⁻¹ A_Rᵀ,

which is K_jᵀK_j of the CM paper (eqs 39-40) on the part of G_j the constraints reach:
when the common features are few (low overlap) R holds mostly the top separators of the
nested-dissection ordering, a fraction of L, and the rest of G_j is never touched.

The solves on L_RR run in column blocks: a dense triangular solve on each diagonal block
and one dense product for the rows below it that the block reaches (Level-3 BLAS).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg.blas import dtrsm as _dtrsm


def etree_parent(L: sp.csc_matrix) -> np.ndarray:
    """Elimination-tree parent of each column of L (n,): the row of its first
    subdiagonal entry, -1 for a root. L: lower triangular CSC with sorted indices and its
    whole symbolic pattern (CHOLMOD and qdldl keep structural zeros), so that every entry
    below the diagonal of column j is in a row that is an etree ancestor of j."""
    n = L.shape[0]
    counts = np.diff(L.indptr)
    parent = np.full(n, -1, dtype=np.int64)
    has = counts > 1
    parent[has] = L.indices[L.indptr[:-1][has] + 1]
    return parent


def reach(parent: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Sorted columns of the reach of ``rows``: the rows and all their etree ancestors."""
    seen = np.zeros(len(parent), bool)
    for v in np.asarray(rows, np.int64).tolist():
        while v != -1 and not seen[v]:  # stops where an earlier path already went up
            seen[v] = True
            v = parent[v]
    return np.flatnonzero(seen)


# a block's rows below its diagonal block are kept dense when at least this fraction of
# them is nonzero (top separators: Level-3 BLAS), else sparse (leaves of the etree)
DENSE_MIN_FILL = 0.3


class ReachSolver:
    """Blocked L_RR⁻¹ and L_RR⁻ᵀ for one reach R of a lower triangular L.

    L: (n, n) lower CSC with sorted indices; rows: where the right-hand sides can be
    nonzero (L's row order). ``R`` (r,) is the reach; solves take and return (r, k) arrays
    in R's order. The solver keeps only its blocks, so L may be dropped once it is built.
    """

    def __init__(self, L: sp.csc_matrix, rows: np.ndarray, block: int = 64) -> None:
        n = L.shape[0]
        self.R = reach(etree_parent(L), rows)
        r = len(self.R)
        pos = np.full(n, -1, dtype=np.int32)  # row of L -> row of L_RR (-1: outside R)
        pos[self.R] = np.arange(r, dtype=np.int32)
        self.nnz = 0
        self._blocks = []  # (c0, c1, dense diagonal block, rows below it reached, their rows)
        span = 16 * block  # columns of L cut at a time: the temporaries stay small next to L
        for s0 in range(0, r, span):
            s1 = min(r, s0 + span)
            LR = L[:, self.R[s0:s1]]
            rr = pos[LR.indices]
            keep = rr >= 0
            rows_c = rr[keep]  # L_RR's (row, column, value) triplets of these columns, column order
            cols_c = np.repeat(np.arange(s0, s1, dtype=np.int32), np.diff(LR.indptr))[keep]
            vals_c = LR.data[keep]
            del LR, rr, keep
            self.nnz += len(vals_c)
            start = np.searchsorted(cols_c, np.arange(s0, s1 + block, block).clip(max=s1))
            for b, c0 in enumerate(range(s0, s1, block)):
                c1 = min(s1, c0 + block)
                e = slice(start[b], start[b + 1])
                self._blocks.append(self._block(c0, c1, rows_c[e], cols_c[e] - c0, vals_c[e]))
        # the tallest work array a solve needs: rows below a block, or a block's own rows
        self._tall = max([len(hit) for _, _, _, hit, _ in self._blocks] + [block] + [1])

    @staticmethod
    def _block(c0: int, c1: int, ri: np.ndarray, ci: np.ndarray, v: np.ndarray) -> tuple:
        """(c0, c1, D, hit, W) of columns c0:c1 of L_RR from their triplets (rows ri,
        columns ci - c0, values v)."""
        diag = ri < c1
        D = np.zeros((c1 - c0, c1 - c0), order="F")
        D[ri[diag] - c0, ci[diag]] = v[diag]
        hit, inv = np.unique(ri[~diag], return_inverse=True)
        W = None
        if len(hit):
            nb = np.count_nonzero(~diag)
            if nb >= DENSE_MIN_FILL * len(hit) * (c1 - c0):
                W = np.zeros((len(hit), c1 - c0))
                W[inv, ci[~diag]] = v[~diag]
            else:
                W = sp.csr_matrix((v[~diag], (inv, ci[~diag])), shape=(len(hit), c1 - c0))
        return c0, c1, D, hit.astype(np.intp), W

    def nbytes(self) -> int:
        """Memory of the blocks (bytes)."""
        def size(W):
            if W is None:
                return 0
            return W.nbytes if isinstance(W, np.ndarray) else W.data.nbytes + W.indices.nbytes + W.indptr.nbytes
        return int(sum(D.nbytes + hit.nbytes + size(W) for _, _, D, hit, W in self._blocks))

    def _workspace(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Two (rows below a block or in it, at most, k) buffers: the solves allocate nothing per block
        (in a process that maps every large allocation fresh from the OS, per-block
        temporaries cost more than the arithmetic)."""
        return np.empty((self._tall, k)), np.empty((self._tall, k))

    def solve_L(self, b: np.ndarray) -> np.ndarray:
        """L_RR⁻¹ b for b (r, k) (a new array)."""
        x = np.array(b, dtype=float, order="C", copy=True)
        prod, rows = self._workspace(x.shape[1])
        for c0, c1, D, hit, W in self._blocks:
            xb = x[c0:c1]
            _trsm_inplace(D, xb, trans=False)
            if W is not None:
                p, g = prod[:len(hit)], rows[:len(hit)]
                if isinstance(W, np.ndarray):
                    np.matmul(W, xb, out=p)
                else:
                    p[...] = W @ xb
                np.take(x, hit, axis=0, out=g, mode="clip")  # "raise" would buffer out
                g -= p
                x[hit] = g
        return x

    def solve_Lt(self, y: np.ndarray) -> np.ndarray:
        """L_RR⁻ᵀ y for y (r, k) (a new array)."""
        x = np.array(y, dtype=float, order="C", copy=True)
        k = x.shape[1]
        acc, rows = self._workspace(k)
        for c0, c1, D, hit, W in reversed(self._blocks):
            xb = x[c0:c1]
            if W is not None:
                g, a = rows[:len(hit)], acc[:c1 - c0]
                np.take(x, hit, axis=0, out=g, mode="clip")  # "raise" would buffer out
                if isinstance(W, np.ndarray):
                    np.matmul(W.T, g, out=a)
                else:
                    a[...] = W.T @ g
                xb -= a
            _trsm_inplace(D, xb, trans=True)
        return x


def _trsm_inplace(D: np.ndarray, xb: np.ndarray, trans: bool) -> None:
    """xb (b, k) C-ordered := D⁻¹ xb (or D⁻ᵀ xb), D (b, b) lower, Fortran-ordered.

    The transpose of a C-ordered xb is a Fortran-ordered (k, b) array, so BLAS solves it
    in place from the right: (D⁻¹ xb)ᵀ = xbᵀ D⁻ᵀ."""
    xt = xb.T
    out = _dtrsm(1.0, D, xt, side=1, lower=1, trans_a=0 if trans else 1, diag=0, overwrite_b=1)
    if not np.shares_memory(out, xt):  # pragma: no cover - f2py copied after all
        xt[...] = out
