"""One small interface over sparse Cholesky: CHOLMOD or qdldl (pip-only).

With Jacobi scaling S and a fill-reducing permutation P, P S H S Pᵀ = L Lᵀ, so
G = S⁻¹ Pᵀ L satisfies G Gᵀ = H: it is the Cholesky factor
of the CM paper (G Gᵀ = H, eq 24) up to the permutation; ``solve_G`` applies G⁻¹ and
``solve_Gt`` applies G⁻ᵀ, the two triangular solves of (24) and of Theorem 2.
"""
from __future__ import annotations

import copy
import time

import numpy as np
import qdldl
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from zenvio.hub.solver.reach_solve import ReachSolver

try:  # scikit-sparse (CHOLMOD); the fallback keeps a pip-only install working
    from sksparse.cholmod import CholmodNotInstalledError, CholmodNotPositiveDefiniteError
    from sksparse.cholmod import cholesky as _cholmod
except ImportError:  # pragma: no cover - exercised only without scikit-sparse
    _cholmod = None
    CholmodNotPositiveDefiniteError = CholmodNotInstalledError = RuntimeError

BACKENDS = ("cholmod", "qdldl")
MODES = ("simplicial", "supernodal", "auto")
# CHOLMOD fill-reducing orderings (scikit-sparse names): "default" is CHOLMOD's own rule
# (AMD; METIS tried too only when AMD's fill is very large), "best" tries them all and
# keeps the one its symbolic analysis predicts cheapest (slow to analyze)
ORDERINGS = ("metis", "amd", "nesdis", "colamd", "default", "best", "natural")
# METIS (nested dissection) by default: on these IMU-chain + covisibility Hessians its
# factor has 0.6-0.7 of AMD's nonzeros and takes 1/3-1/2 of its numeric time (one agent
# of synth1500, simplicial: whole Hessian 8.3 against 27.7 s, Schur 9.6 against 21.3 s:
# bench/results/factor_profile_synth1500.md). CHOLMOD's "default" rule tries METIS only
# when AMD's fill is extreme (it did for the merged BLS Hessian of synth1500, not for
# one agent's, nor for the merged synth900 one). Falls back to "default" in a CHOLMOD
# built without METIS.
DEFAULT_ORDERING = "metis"


def default_backend() -> str:
    return "cholmod" if _cholmod is not None else "qdldl"


RHS_BLOCK_BYTES = 4 * 2**20  # dense right-hand-side block of H⁻¹Aᵀ (cache-sized, and few MB)


def _rhs_block(n: int) -> int:
    """Columns per dense (n, block) solve: about RHS_BLOCK_BYTES, 16..256."""
    return int(np.clip(RHS_BLOCK_BYTES // (8 * max(1, n)), 16, 256))


class NotPositiveDefinite(ValueError):
    """The Hessian could not be factored (rank deficient: a gauge or observability gap)."""


class SparseCholesky:
    """Factor of a sparse SPD matrix H (n, n).

    solve(b) = H⁻¹ b; solve_G(b) = G⁻¹ b; solve_Gt(y) = G⁻ᵀ y; b may be dense (n,) /
    (n, k) or scipy sparse (n, k) (CHOLMOD keeps sparse results sparse). mode: CHOLMOD
    "simplicial" | "supernodal" | "auto" (CHOLMOD decides from its symbolic analysis);
    ordering: one of ORDERINGS (CHOLMOD only; qdldl orders by AMD itself).
    """

    def __init__(self, H: sp.spmatrix, backend: str | None = None, mode: str = "auto",
                 ordering: str = DEFAULT_ORDERING) -> None:
        self.backend = backend or default_backend()
        if mode not in MODES:
            raise ValueError(f"sparse_chol mode: expected simplicial|supernodal|auto, got {mode!r}")
        if ordering not in ORDERINGS:
            raise ValueError(f"sparse_chol ordering: expected one of {ORDERINGS}, got {ordering!r}")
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
        H = H.copy()  # one scaled copy (S H S in place: no matrix-product temporaries)
        H.data *= np.repeat(self._s, np.diff(H.indptr)) * self._s[H.indices]
        if self.backend == "cholmod":
            if _cholmod is None:
                raise ValueError("sparse_chol backend 'cholmod' needs scikit-sparse")
            try:
                try:
                    self._f = _cholmod(H, mode=mode, ordering_method=ordering)
                except CholmodNotInstalledError:  # a CHOLMOD build without METIS
                    if ordering not in ("metis", "nesdis"):
                        raise
                    self._f = _cholmod(H, mode=mode, ordering_method="default")
            except CholmodNotPositiveDefiniteError as exc:
                raise NotPositiveDefinite(str(exc)) from exc
        else:
            L, D, P = qdldl.Solver(H).factors()
            if np.any(D <= 0):
                raise NotPositiveDefinite("qdldl: non-positive pivot")
            self._L = (sp.eye(self.n, format="csc") + L) @ sp.diags(np.sqrt(D))
            self._L = sp.csr_matrix(self._L)
            self._P = P
            self._Pinv = np.argsort(P)

    _tri = None  # (L csc, P, P⁻¹) once the factor was spilled and read back
    _spill = None
    _simplicial = False  # CHOLMOD's factor is (now) simplicial

    def prepare_many_solves(self) -> None:
        """Before many right-hand sides: a supernodal CHOLMOD factor is converted in place
        to simplicial LDLᵀ (cholmod_change_factor; 0.06 s after a 5.8 s factorization),
        whose solves were 2.4x faster per right-hand side on these Hessians (one synth1500
        agent, whole Hessian, 16 columns: 9.5 against 23 ms). So mode "auto"
        (CHOLMOD's own choice from its symbolic analysis: supernodal when the predicted
        flops per nonzero of L are large) keeps the faster numeric factorization without
        the slower solves. One right-hand side (BLS) skips it: no second copy of L."""
        if self.backend != "cholmod" or self._tri is not None or self._simplicial or self._f is None:
            return
        # scikit-sparse's own conversion (what its LDLᵀ solves call): in place
        self._f._ensure_L_or_LD_inplace(False)
        self._simplicial = True

    def factor_nnz(self) -> int:
        """Nonzeros of L (a copy is made for CHOLMOD's supernodal factor: diagnostics only)."""
        if self._tri is not None:
            return int(self._tri[0].nnz)
        return int(self._f.L().nnz) if self.backend == "cholmod" else int(self._L.nnz)

    def spill_inplace(self, path: str, keep_lower: bool = False) -> None:
        """Move the factor (L (n, n) lower CSC and the permutation P, P S H S Pᵀ = L Lᵀ) to
        the file ``path`` (.npz) and drop it from memory (CHOLMOD's own factor too: it
        cannot be rebuilt from L, so ``restore_inplace`` gives triangular solves with the
        read-back L instead: the same G⁻¹, G⁻ᵀ, slower for many right-hand sides).
        keep_lower: keep the L just written (triangular solves, CHOLMOD's factor still
        dropped) until ``release_inplace``: the memory-lean CM forms K_jᵀK_j from it without
        holding CHOLMOD's factor and a copy of L at once."""
        L, P = self._lower_factor()
        np.savez(path, data=L.data, indices=L.indices, indptr=L.indptr, n=np.array(self.n), P=P)
        self._f = self._L = self._P = self._Pinv = self._tri = None
        if keep_lower:
            self._tri = (L, P, np.argsort(P))
            self._written = path
        else:
            self._spill = path
        del L

    _written = None  # the file already holding the in-memory L (spill_inplace(keep_lower=True))

    def release_inplace(self) -> None:
        """After spill_inplace(keep_lower=True): drop the kept L, leaving the factor spilled."""
        if self._written is not None:
            self._tri = None
            self._spill, self._written = self._written, None

    def restore_inplace(self) -> None:
        """Read back what spill_inplace moved to its file (then the file may be removed)."""
        if self._spill is None:
            return
        with np.load(self._spill) as z:
            n = int(z["n"])
            L = sp.csc_matrix((z["data"], z["indices"], z["indptr"]), shape=(n, n))
            P = z["P"]
        self._tri = (L, P, np.argsort(P))
        self._spill = None

    def _tri_solve_G(self, b):
        L, P, _ = self._tri
        if sp.issparse(b):
            b = b.toarray()
        return spla.spsolve_triangular(L, np.asarray(b, float)[P], lower=True)

    def _tri_solve_Gt(self, y):
        L, _, Pinv = self._tri
        if sp.issparse(y):
            y = y.toarray()
        Lt = sp.csr_matrix((L.data, L.indices, L.indptr), shape=L.shape)  # Lᵀ in CSR: no copy
        x = spla.spsolve_triangular(Lt, np.asarray(y, float), lower=False)
        return self._scale(x[Pinv])

    def solve(self, b):
        """H⁻¹ b (one CHOLMOD call for dense b)."""
        if self.backend == "cholmod" and self._tri is None and not sp.issparse(b):
            b = np.asarray(b, float)
            if b.ndim == 2 and b.shape[1] > 1:
                self.prepare_many_solves()
            return self._scale(self._f.solve_A(self._scale(b)))
        return self.solve_Gt(self.solve_G(b))

    def _lower_factor(self):
        """(L (n, n) lower CSC, P) with P S H S Pᵀ = L Lᵀ (CHOLMOD: a copy of its factor)."""
        if self._tri is not None:
            return self._tri[0], self._tri[1]
        if self.backend == "cholmod":
            return sp.csc_matrix(self._f.L()), self._f.P()
        return sp.csc_matrix(self._L), self._P

    def reach_solver(self, A: sp.spmatrix):
        """(ReachSolver, B_R) for A H⁻¹ Aᵀ = B_R L_RR⁻ᵀ L_RR⁻¹ B_Rᵀ (zenvio.hub.solver.reach_solve), where
        B_R (m, r) = (A S Pᵀ) on the reach R of A's columns in L."""

        L, P = self._lower_factor()
        L.sort_indices()
        B = sp.csc_matrix(sp.csr_matrix(A) @ sp.diags(self._s))[:, P]
        rs = ReachSolver(L, np.flatnonzero(np.diff(B.indptr)))
        return rs, sp.csr_matrix(B[:, rs.R])

    def inv_quadratic_cols(self, A: sp.spmatrix, block: int | None = None, timer: dict | None = None,
                           restricted: bool = True):
        """Yield (column slice, (A H⁻¹ Aᵀ)[:, slice]) for sparse A (m, n), column blocks,
        so G⁻¹Aᵀ is never stored (see SchurCholesky). restricted: both triangular solves
        on the etree reach of A's columns only (zenvio.hub.solver.reach_solve: blocked Level-3 BLAS;
        4.8-8.4x CHOLMOD's dense solves on the merge problems, bench/results/reach_solve.md,
        and faster even when the reach is all of L: one 900-keyframe agent, 256 right-hand
        sides, 0.54 against 1.30 CPU s); False: dense (n, block) CHOLMOD solves. timer:
        optional dict accumulating CPU seconds of "solve" and "product"."""

        A = sp.csr_matrix(A)
        m = A.shape[0]
        if restricted and m:
            t0 = time.process_time()
            rs, rhs = self.reach_solver(A)  # A H⁻¹ Aᵀ = B_R L_RR⁻ᵀ L_RR⁻¹ B_Rᵀ
            if timer is not None:
                timer["solve"] = timer.get("solve", 0.0) + time.process_time() - t0
            solve, rows = (lambda b: rs.solve_Lt(rs.solve_L(b))), len(rs.R)
        else:
            self.prepare_many_solves()
            rhs, solve, rows = A, (lambda b: np.asarray(self.solve(b))), self.n
        block = block or _rhs_block(rows)
        for s0 in range(0, m, block):
            sl = slice(s0, min(m, s0 + block))
            t0 = time.process_time()
            X = solve(rhs[sl].T.toarray())
            t1 = time.process_time()
            out = rhs @ X
            if timer is not None:
                timer["solve"] = timer.get("solve", 0.0) + t1 - t0
                timer["product"] = timer.get("product", 0.0) + time.process_time() - t1
            yield sl, out

    def _scale(self, b):
        if sp.issparse(b):
            return sp.csc_matrix(sp.diags(self._s) @ b)
        return (self._s[:, None] * b) if np.ndim(b) == 2 else self._s * b

    def solve_G(self, b):
        b = self._scale(b)
        if self._tri is not None:
            return self._tri_solve_G(b)
        if self.backend == "cholmod":
            if np.ndim(b) == 2 and b.shape[1] > 1:
                self.prepare_many_solves()
            return self._f.solve_L(self._f.apply_P(b), use_LDLt_decomposition=False)
        bp = b[self._P]
        if sp.issparse(bp):
            bp = bp.toarray()
        return spla.spsolve_triangular(self._L, bp, lower=True)

    def solve_Gt(self, y):
        if self._tri is not None:
            return self._tri_solve_Gt(y)
        if self.backend == "cholmod":
            if np.ndim(y) == 2 and y.shape[1] > 1:
                self.prepare_many_solves()
            return self._scale(self._f.apply_Pt(self._f.solve_Lt(y, use_LDLt_decomposition=False)))
        if sp.issparse(y):
            y = y.toarray()
        x = spla.spsolve_triangular(sp.csr_matrix(self._L.T), y, lower=False)
        return self._scale(x[self._Pinv])


def _block_lower_inv(blocks: np.ndarray) -> np.ndarray:
    """(F,3,3) SPD blocks -> (F,3,3) inverses of their lower Cholesky factors."""
    try:
        L = np.linalg.cholesky(blocks)
    except np.linalg.LinAlgError as exc:
        raise NotPositiveDefinite(f"point block not positive definite ({exc})") from None
    return np.linalg.inv(L)


class SchurCholesky:
    """Factor of H (n, n) that eliminates 3x3 point blocks first (the bundle-adjustment
    Schur complement), then a sparse Cholesky of the reduced (pose) system.

    point_cols (F,): first column of each point's 3 variables; H restricted to them must
    be block diagonal (inverse-depth points: each reprojection row touches one point).
    With Jacobi scaling D and the order [poses; points]:
        Lff = chol(Hff) (block diagonal), Lkf = Hkf Lff⁻ᵀ, S = Hkk - Lkf Lkfᵀ = Lk Lkᵀ,
        G = D⁻¹ Pᵀ [[Lk, Lkf], [0, Lff]]-style factor with G Gᵀ = H,
    so it is a valid G_j of Theorem 2 (eq 38 only needs G Gᵀ = H and cheap G⁻¹, G⁻ᵀ);
    same interface as SparseCholesky (G⁻¹ outputs are laid out [poses; points]).
    """

    def __init__(self, H: sp.spmatrix, point_cols: np.ndarray, backend: str | None = None,
                 mode: str = "auto", ordering: str = DEFAULT_ORDERING) -> None:
        if sp.isspmatrix_csc(H) or isinstance(H, sp.csc_array):
            # H is symmetric: its CSC arrays are the CSR arrays of Hᵀ = H (no copy)
            H = sp.csr_matrix((H.data, H.indices, H.indptr), shape=H.shape)
        else:
            H = sp.csr_matrix(H)
        n = H.shape[0]
        self.n = n
        d = H.diagonal()
        if np.any(d <= 0):
            raise NotPositiveDefinite(f"Hessian has {int(np.sum(d <= 0))} non-positive diagonal entries")
        self._s = 1.0 / np.sqrt(d)
        pc = np.asarray(point_cols, np.int64)
        pf = (pc[:, None] + np.arange(3)).ravel()
        is_pt = np.zeros(n, bool)
        is_pt[pf] = True
        pk = np.flatnonzero(~is_pt)
        self._pk, self._pf = pk, pf
        self.nk, self.F = len(pk), len(pc)
        perm = np.concatenate([pk, pf])
        nk = self.nk
        if not np.array_equal(perm, np.arange(n)):  # e.g. a merged layout: one permuted copy
            Hp = H[perm]
            inv = np.empty(n, np.int64)
            inv[perm] = np.arange(n)
            Hp.indices = inv[Hp.indices].astype(Hp.indices.dtype)
            Hp.has_sorted_indices = False
            Hp.sort_indices()
            H = Hp
            del Hp
        sp_ = self._s[perm]

        def block(r0, r1, c0, c1):
            """Scaled copy of H[r0:r1, c0:c1] (Jacobi scaling D H D on the slice only)."""
            B = sp.csr_matrix(H[r0:r1, c0:c1])
            B.data *= np.repeat(sp_[r0:r1], np.diff(B.indptr)) * sp_[c0:c1][B.indices]
            return B

        Hff = block(nk, n, nk, n).tocoo()
        if np.any(Hff.row // 3 != Hff.col // 3):
            raise ValueError("SchurCholesky: the point columns are coupled (H_ff not 3x3 block diagonal)")
        blocks = np.zeros((self.F, 3, 3))
        blocks[Hff.row // 3, Hff.row % 3, Hff.col % 3] = Hff.data
        del Hff
        self._Linv = _block_lower_inv(blocks)  # (F,3,3) Lff⁻¹ per block
        del blocks
        # Lkf = Hkf Lff⁻ᵀ: every pose row touches all 3 columns of a point, so Lkf keeps
        # Hkf's pattern and each row's 3-vector per point is multiplied by that Lff⁻ᵀ
        Lkf = block(0, nk, nk, n)
        Lkf.sort_indices()
        f3 = Lkf.indices[::3] // 3 if Lkf.nnz % 3 == 0 else None
        if f3 is not None and np.all(Lkf.indices.reshape(-1, 3) == 3 * f3[:, None] + np.arange(3)):
            Lkf.data = np.einsum("ni,nji->nj", Lkf.data.reshape(-1, 3), self._Linv[f3]).ravel()
        else:  # an exact zero was dropped from the pattern: general sparse product
            Lkf = sp.csr_matrix(Lkf @ self._block_diag(np.swapaxes(self._Linv, 1, 2)))
        self._Lkf = Lkf
        Sred = block(0, nk, 0, nk)
        Sred = sp.csc_matrix(Sred - Lkf @ Lkf.T)
        del H
        self._S = SparseCholesky(Sred, backend, mode, ordering) if nk else None
        self.backend = self._S.backend if self._S is not None else (backend or default_backend())

    def spill_inplace(self, path: str, keep_lower: bool = False) -> None:
        """Move the whole factor to files and drop it from memory: the point-pose block
        (Lkf) and the point blocks to ``path`` (.npz), the pose-system factor to
        ``path`` + ".S.npz" (SparseCholesky.spill_inplace: after ``restore_inplace`` its
        solves are triangular solves with the read-back L). Lets the memory-lean CM keep
        every G_j for the second back-substitution (one right-hand side each) without
        holding any of them while KᵀK is in memory. keep_lower: as SparseCholesky's (the
        blocks stay too) until ``release_inplace``."""
        np.savez(path, data=self._Lkf.data, indices=self._Lkf.indices, indptr=self._Lkf.indptr,
                 shape=np.array(self._Lkf.shape), Linv=self._Linv)
        if keep_lower:
            self._written = path
        else:
            self._spill = path
            self._Lkf = self._Linv = None
        if self._S is not None:
            self._S = copy.copy(self._S)  # a shallow copy: a caller's factor stays intact
            self._S.spill_inplace(path + ".S.npz", keep_lower=keep_lower)

    _written = None

    def release_inplace(self) -> None:
        """After spill_inplace(keep_lower=True): drop what was kept, leaving it spilled."""
        if self._written is not None:
            self._Lkf = self._Linv = None
            self._spill, self._written = self._written, None
            if self._S is not None:
                self._S.release_inplace()

    def restore_inplace(self) -> None:
        """Read back what spill_inplace moved to its file (then the file may be removed)."""
        if getattr(self, "_spill", None) is None:
            return
        with np.load(self._spill) as z:
            self._Lkf = sp.csr_matrix((z["data"], z["indices"], z["indptr"]), shape=tuple(z["shape"]))
            self._Linv = z["Linv"]
        self._spill = None
        if self._S is not None:
            self._S.restore_inplace()

    def _block_diag(self, blocks: np.ndarray) -> sp.csr_matrix:
        F = len(blocks)
        r = np.repeat(np.arange(3 * F).reshape(F, 3), 3, axis=1).ravel()
        c = np.tile(np.arange(3 * F).reshape(F, 1, 3), (1, 3, 1)).ravel()
        return sp.csr_matrix((blocks.ravel(), (r, c)), shape=(3 * F, 3 * F))

    def factor_nnz(self) -> int:
        return int(self._S.factor_nnz() if self._S else 0) + int(self._Lkf.nnz) + 6 * self.F

    def nbytes(self) -> int:
        """Approximate memory held by the factor (diagnostics)."""
        return int(12 * self._Lkf.nnz + self._Linv.nbytes + 12 * (self._S.factor_nnz() if self._S else 0))

    def _pt_mul(self, M: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Blockwise M_f @ y_f for y (3F,) or (3F, k)."""
        k = y.shape[1] if y.ndim == 2 else None
        Y = y.reshape(self.F, 3, -1)
        out = np.einsum("fij,fjk->fik", M, Y)
        return out.reshape(3 * self.F, k) if k is not None else out.reshape(-1)

    def solve_G(self, b):
        if sp.issparse(b):
            b = b.toarray()
        b = np.asarray(b, float)
        b = (self._s[:, None] * b) if b.ndim == 2 else self._s * b
        yf = self._pt_mul(self._Linv, b[self._pf])
        rk = b[self._pk] - self._Lkf @ yf
        yk = np.asarray(self._S.solve_G(rk)) if self._S is not None else rk
        return np.concatenate([yk, yf])

    def solve_Gt(self, y):
        y = np.asarray(y, float)
        nk = self.nk
        xk = np.asarray(self._S.solve_Gt(y[:nk])) if self._S is not None else y[:nk]
        xf = self._pt_mul(np.swapaxes(self._Linv, 1, 2), y[nk:] - self._Lkf.T @ xk)
        x = np.empty_like(y)
        x[self._pk] = xk
        x[self._pf] = xf
        return (self._s[:, None] * x) if x.ndim == 2 else self._s * x

    def solve(self, b):
        """H⁻¹ b."""
        return self.solve_Gt(self.solve_G(b))

    def inv_quadratic_cols(self, A: sp.spmatrix, block: int | None = None, timer: dict | None = None,
                           restricted: bool = True):
        """Yield (column slice, (A H⁻¹ Aᵀ)[:, slice]) for sparse A (m, n), column blocks.

        A H⁻¹ Aᵀ = Cf Cfᵀ + B S⁻¹ Bᵀ with Cf = A_f D Lff⁻ᵀ and B = A_k D - Cf Lkfᵀ (the
        Schur complement applied twice); B S⁻¹ Bᵀ comes from the pose system's
        SparseCholesky.inv_quadratic_cols, so K_j = G_j⁻¹ A_jᵀ is never stored (KᵀK =
        A H⁻¹ Aᵀ, eq 40). timer: optional dict accumulating CPU seconds of "solve" (B,
        the pose-system solves: the K_j part) and "product" (B X and Cf Cfᵀ);
        restricted: as SparseCholesky's.
        """

        t0 = time.process_time()
        A = sp.csr_matrix(A @ sp.diags(self._s))
        Af = A[:, self._pf]
        Ak = A[:, self._pk]
        Cf = sp.csr_matrix(Af @ self._block_diag(np.swapaxes(self._Linv, 1, 2)))  # (m, 3F)
        B = sp.csr_matrix(Ak - Cf @ self._Lkf.T)
        t1 = time.process_time()
        CfCf = sp.csc_matrix(Cf @ Cf.T)
        m = A.shape[0]
        if timer is not None:
            timer["solve"] = timer.get("solve", 0.0) + t1 - t0
            timer["product"] = timer.get("product", 0.0) + time.process_time() - t1
        if self._S is None:
            block = block or _rhs_block(self.nk)
            for s0 in range(0, m, block):
                sl = slice(s0, min(m, s0 + block))
                yield sl, CfCf[:, sl].toarray()
            return
        # B S⁻¹ Bᵀ by the pose system's own column blocks (restricted to B's reach there)
        for sl, out in self._S.inv_quadratic_cols(B, block=block, timer=timer, restricted=restricted):
            t0 = time.process_time()
            out += CfCf[:, sl].toarray()
            if timer is not None:
                timer["product"] = timer.get("product", 0.0) + time.process_time() - t0
            yield sl, out
