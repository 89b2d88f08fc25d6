"""Cooperative mapping as a constrained problem (CM paper §V-C, eqs 34-42, Theorem 2)
and its covariance (Appendix C).

Each Gauss-Newton iteration solves the KKT system (37)
    [ H   Aᵀ  0  ] [dx ]   [ g ]      H = blockdiag(J_jᵀ J_j),  g_j = J_jᵀ b_j
    [ A   0   Aτ ] [ λ ] = [ r ]      A = [A_1 … A_N],  r = -c(x)
    [ 0   Aτᵀ 0  ] [dxτ]   [ 0 ]
with the factorization (38): G_j G_jᵀ = H_j, G_j K_j = A_jᵀ (39), T11 T11ᵀ = KᵀK (40),
T11 T21ᵀ = Aτ (41), T22 T22ᵀ = T21 T21ᵀ (42), then two block back-substitutions.

solve_cm never stores K_j: K_jᵀK_j = A_j H_j⁻¹ A_jᵀ and K_jᵀ y1_j = A_j H_j⁻¹ g_j are
accumulated from column blocks of H_j⁻¹ A_jᵀ (with either factor of zenvio.hub.solver.sparse_chol), the
triangular solves restricted to the constraints' elimination-tree reach in G_j
(zenvio.hub.solver.reach_solve: L_RR⁻ᵀ L_RR⁻¹ is all K_jᵀK_j needs), and the second back-substitution is
G_j⁻ᵀ(y1_j - K_j λ) = H_j⁻¹(g_j - A_jᵀ λ). The memory-lean mode keeps KᵀK in packed
(RFP) form, half of a dense m x m. cm_factor / cm_solve keep the explicit-K form (39)
for small problems and checks.
"""
from __future__ import annotations

import copy
import os
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from zenvio.hub.solver.bls import FactorChooser, GaussNewtonOptions, SolveInfo, factor_hessian, single_point_cols
from zenvio.hub.solver.problem import (
    AgentMap,
    CommonFeatures,
    Transforms,
    hessian_single,
    linearize_constraints,
    retract_tau_inplace,
    tau_columns,
)
from zenvio.hub.solver.sparse_chol import SparseCholesky


@dataclass
class CMFactors:
    """The blocks of (38) at one linearization: G (per agent), K (per agent, sparse
    (dim_j, m)), T11 (m, m) lower, T21 (n_tau, m), T22 (n_tau, n_tau) lower."""

    G: list
    K: list | None
    T11: np.ndarray
    T21: np.ndarray
    T22: np.ndarray
    A: list | None = None  # the A_j (K_j = G_j⁻¹ A_jᵀ is then never stored)


_CHUNK_BYTES = 4 * 2**20  # dense row chunk of K for the KᵀK accumulation


def _rss_bytes() -> int:
    """Resident memory of this process (bytes); 0 where psutil cannot tell."""
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except Exception:  # pragma: no cover - platform without the figure
        return 0


def _dense(x):
    return x.toarray() if sp.issparse(x) else np.asarray(x)


def _K_block(G: SparseCholesky, A_j: sp.spmatrix):
    """K_j = G_j⁻¹ A_jᵀ (39): sparse; stored dense when fill makes it mostly nonzero."""
    B = sp.csc_matrix(A_j.T)
    cols = np.flatnonzero(np.diff(B.indptr))  # constraints of other agents: zero columns
    Ks = sp.csc_matrix(G.solve_G(B[:, cols])) if len(cols) else sp.csc_matrix((B.shape[0], 0))
    indptr = np.zeros(B.shape[1] + 1, dtype=Ks.indptr.dtype)
    indptr[cols + 1] = np.diff(Ks.indptr)
    K = sp.csc_matrix((Ks.data, Ks.indices, np.cumsum(indptr)), shape=B.shape)
    if K.nnz > 0.4 * K.shape[0] * K.shape[1]:
        return np.asfortranarray(K.toarray())
    return K


def _accumulate_KtK_inplace(KtK: np.ndarray, K) -> np.ndarray:
    """KtK += Kᵀ K (lower triangle) = Σ_r k_r k_rᵀ over rows of K (§V-C4), by BLAS syrk
    on dense row chunks (a sparse-sparse product would build an almost dense sparse matrix)."""
    m = KtK.shape[0]
    if not sp.issparse(K):
        return sla.blas.dsyrk(1.0, K, beta=1.0, c=KtK, trans=1, lower=1, overwrite_c=1)
    kr = sp.csr_matrix(K)
    rows = np.flatnonzero(np.diff(kr.indptr))
    step = max(1, int(_CHUNK_BYTES // (8 * max(1, m))))
    for s in range(0, len(rows), step):
        C = kr[rows[s: s + step]].toarray()
        KtK = sla.blas.dsyrk(1.0, C, beta=1.0, c=KtK, trans=1, lower=1, overwrite_c=1)
    return KtK


def rfp_index(i, j, n: int) -> np.ndarray:
    """Position of lower-triangle entry (i, j), i >= j, of an n x n symmetric matrix in
    LAPACK's rectangular full packed format (transr='N', uplo='L'): n(n+1)/2 doubles,
    half of a dense m x m KᵀK, with Level-3 BLAS Cholesky (dpftrf) and solves (dtfsm)."""
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    k = n // 2
    if n % 2 == 0:
        return np.where(j < k, (i + 1) + j * (n + 1), (j - k) + (i - k) * (n + 1))
    return np.where(j <= k, i + j * n, (j - k - 1) + (i - k) * n)


class PackedLower:
    """A lower Cholesky factor T (n, n) held in RFP (zenvio.hub.solver.cm.rfp_index)."""

    def __init__(self, rfp: np.ndarray, n: int) -> None:
        self.a, self.n = rfp, n
        self.shape = (n, n)

    @staticmethod
    def factor_inplace(rfp: np.ndarray, n: int) -> "PackedLower":
        """T T = the SPD matrix held in rfp (overwritten), eq 40."""
        if n == 0:
            return PackedLower(rfp, 0)
        a, info = sla.lapack.dpftrf(n, rfp, transr="N", uplo="L", overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"KᵀK is not positive definite (dpftrf info {info}): "
                                        "the kept constraints are rank deficient")
        return PackedLower(a, n)

    def solve(self, b: np.ndarray, trans: bool = False) -> np.ndarray:
        """T⁻¹ b (or T⁻ᵀ b) for b (n,) or (n, k)."""
        b = np.asarray(b, float)
        vec = b.ndim == 1
        B = np.asfortranarray(b.reshape(self.n, -1))
        if B.shape[1] == 0 or self.n == 0:
            return b.copy()
        x = sla.lapack.dtfsm(1.0, self.a, B, transr="N", side="L", uplo="L",
                             trans="T" if trans else "N", diag="N")
        return x.ravel() if vec else x

    def to_dense(self) -> np.ndarray:
        T, info = sla.lapack.dtfttr(self.n, self.a, transr="N", uplo="L")
        return np.tril(T)


def _tri_solve(T, b, trans: bool = False):
    if isinstance(T, PackedLower):
        return T.solve(b, trans)
    if trans:
        return sla.solve_triangular(T.T, b, lower=False, check_finite=False)
    return sla.solve_triangular(T, b, lower=True, check_finite=False)


def _T_blocks(KtK, A_tau: sp.spmatrix):
    """T11 (40, in place on KtK's lower triangle; KtK dense or an (rfp, m) pair),
    T21 (41), T22 (42)."""
    if isinstance(KtK, tuple):
        T11 = PackedLower.factor_inplace(*KtK)
    else:
        T11 = sla.cholesky(KtK, lower=True, overwrite_a=True, check_finite=False)
    T21 = _tri_solve(T11, _dense(A_tau)).T
    T22 = np.linalg.cholesky(T21 @ T21.T) if T21.shape[0] else np.zeros((0, 0))
    return T11, T21, T22


def cm_factor(G: list, A: list, A_tau: sp.spmatrix, info: SolveInfo | None = None) -> CMFactors:
    """K_j, KᵀK, T11, T21, T22 from the per-agent factors G_j (eqs 39-42)."""
    t0 = time.perf_counter()
    K = [_K_block(g, a) for g, a in zip(G, A)]
    t1 = time.perf_counter()
    KtK = np.zeros((A_tau.shape[0],) * 2, order="F")
    for k in K:
        KtK = _accumulate_KtK_inplace(KtK, k)
    t2 = time.perf_counter()
    T11, T21, T22 = _T_blocks(KtK, A_tau)
    t3 = time.perf_counter()
    if info is not None:
        info.add_block("K", t1 - t0)
        info.add_block("KtK", t2 - t1)
        info.add_block("T11", t3 - t2)
    return CMFactors(G, K, T11, T21, T22)


def _lam_tau(T11, T21, T22, r, Kty):
    """Middle of the two back-substitutions: (dx_tau, λ) from r and Σ K_jᵀ y1_j."""
    y2 = _tri_solve(T11, r - Kty)
    if T22.shape[0]:
        y3 = sla.solve_triangular(T22, T21 @ y2, lower=True)
        dtau = sla.solve_triangular(T22.T, y3, lower=False)
    else:
        dtau = np.zeros(0)
    lam = _tri_solve(T11, T21.T @ dtau - y2, trans=True)
    return dtau, lam


def cm_solve(F: CMFactors, g: list, r: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
    """Two back-substitutions with (38): returns (dx_j list, dx_tau, λ)."""
    y1 = [np.asarray(G.solve_G(gj)).ravel() for G, gj in zip(F.G, g)]
    Kty = sum(np.asarray(k.T @ y) for k, y in zip(F.K, y1))
    dtau, lam = _lam_tau(F.T11, F.T21, F.T22, r, Kty)
    dx = [np.asarray(G.solve_Gt(y - k @ lam)).ravel() for G, k, y in zip(F.G, F.K, y1)]
    return dx, dtau, lam


def _constraint_rows(A_j: sp.spmatrix):
    """(rows, A_j restricted to them): the constraints that involve agent j."""
    Ar = sp.csr_matrix(A_j)
    rows = np.flatnonzero(np.diff(Ar.indptr))
    return rows, Ar[rows]


def _add_inv_quadratic_inplace(KtK: np.ndarray, G, rows: np.ndarray, Aj: sp.csr_matrix,
                               timer: dict | None = None) -> None:
    """KtK[rows, rows] += A_j H_j⁻¹ A_jᵀ (= K_jᵀ K_j, eqs 39-40), in column blocks.
    timer: CPU seconds of "solve" (the K_j part) and "product" (+ accumulation: KᵀK)."""
    if len(rows) == 0:
        return
    if hasattr(G, "inv_quadratic_cols"):
        for sl, out in G.inv_quadratic_cols(Aj, timer=timer):
            t0 = time.process_time()
            if isinstance(KtK, tuple):  # RFP: lower-triangle entries only
                rfp, n = KtK
                low, idx = _lower_block_rfp(rows, sl, n)
                rfp[idx] += out[low]
            else:
                KtK[np.ix_(rows, rows[sl])] += out
            if timer is not None:
                timer["product"] = timer.get("product", 0.0) + time.process_time() - t0
        return
    if isinstance(KtK, tuple):
        raise ValueError("packed KᵀK needs a factor with inv_quadratic_cols")
    K = _K_block(G, sp.csr_matrix(Aj))  # plain sparse Cholesky: K_j explicitly
    sub = np.zeros((len(rows), len(rows)), order="F")
    sub = _accumulate_KtK_inplace(sub, K)
    sub = np.tril(sub) + np.tril(sub, -1).T
    KtK[np.ix_(rows, rows)] += sub


def _lower_block_rfp(rows: np.ndarray, sl: slice, n: int,
                     rsel: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """(mask (len(rows[rsel]), len(rows[sl])), RFP positions (count,)) of the lower-triangle
    entries of KtK[rows[rsel], rows[sl]]; the positions follow the mask's row-major order."""
    r, c = rows[rsel], rows[sl]
    low = r[:, None] >= c[None, :]
    ri, ci = np.nonzero(low)
    return low, rfp_index(r[ri], c[ci], n)


def _write_inv_quadratic(fh, G, rows: np.ndarray, Aj: sp.csr_matrix,
                         timer: dict | None = None) -> list[slice]:
    """Write the lower-triangle entries of A_j H_j⁻¹ A_jᵀ (= K_jᵀK_j, eqs 39-40: KtK[rows,
    rows]) to the binary file fh, one column block after another (float64, each block's
    entries in row-major order); returns the column slices for _add_written_inplace.
    Out-of-core accumulation: agent j's part waits on disk (it is read back and summed)
    so that KᵀK is never in memory together with a factorization."""
    if not hasattr(G, "inv_quadratic_cols"):
        raise ValueError("packed KᵀK needs a factor with inv_quadratic_cols")
    slices = []
    for sl, out in G.inv_quadratic_cols(Aj, timer=timer):
        t0 = time.process_time()
        out[rows[:, None] >= rows[sl][None, :]].tofile(fh)
        slices.append(sl)
        if timer is not None:
            timer["product"] = timer.get("product", 0.0) + time.process_time() - t0
    return slices


_REPLAY_ENTRIES = 2**16  # entries per read-back chunk (its index temporaries: a few MB)


def _add_written_inplace(rfp: np.ndarray, n: int, fh, rows: np.ndarray, slices: list[slice]) -> None:
    """rfp (RFP KᵀK, n x n) += what _write_inv_quadratic wrote to fh (opened for reading),
    read in chunks of block rows (row-major: contiguous in the file) so that the index
    temporaries stay small next to KᵀK."""
    for sl in slices:
        step = max(1, _REPLAY_ENTRIES // max(1, sl.stop - sl.start))
        for r0 in range(0, len(rows), step):
            _, idx = _lower_block_rfp(rows, sl, n, slice(r0, r0 + step))
            vals = np.fromfile(fh, dtype=np.float64, count=len(idx))
            if len(vals) != len(idx):
                raise OSError(f"KᵀK spill file ended early ({len(vals)} of {len(idx)} values)")
            rfp[idx] += vals


def solve_cm(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms,
    G0: list | None = None, options: GaussNewtonOptions | None = None, progress=None,
    keep_factors: bool = True,
) -> tuple[list[AgentMap], Transforms, SolveInfo, CMFactors | None]:
    """Gauss-Newton on the constrained CM problem (34)/(43) over one connected component.

    maps: the single-map estimates; common: the constraints kept (all = exact CM, a
    subset = sparse CM); tau: initial transforms (§V-B); G0: the single-map factors,
    reused in the first iteration (§V-C4); spilled ones (SparseCholesky.spill_inplace) are
    read back one at a time.

    Per iteration, one agent after another: linearize C_j, factor G_j G_jᵀ = H_j (38),
    add K_jᵀK_j = A_j H_j⁻¹ A_jᵀ (39-40: K_j = G_j⁻¹A_jᵀ is formed only in column blocks
    and never stored) and K_jᵀ y1_j = A_j H_j⁻¹ g_j to the dense m x m system; then T11,
    T21, T22 (40-42) give dx_tau and λ, and the second back-substitution is
    dx_j = G_j⁻ᵀ(y1_j - K_j λ) = H_j⁻¹(g_j - A_jᵀ λ). keep_factors=True keeps every G_j
    in memory for that and KᵀK dense; False (memory-lean) holds at most one G_j, and KᵀK
    packed never together with one: each G_j goes whole to a temporary file until the
    second back-substitution (a factor without spill support is re-factored instead),
    right after H_j⁻¹ g_j and before K_jᵀK_j, which is formed from the L just written
    (CHOLMOD's own factor already gone); each K_jᵀK_j is written to a temporary file as
    it is computed, and KᵀK is summed from those files after the last G_j is gone.
    Returns (maps, tau, info, the last iteration's CMFactors or None if not kept).
    """

    opts = options or GaussNewtonOptions()
    maps = [m.copy() for m in maps]
    tau = tau.copy()
    info = SolveInfo()
    tcol = tau_columns(tau)
    F = None
    if len(common) == 0 or not tau.has.any():
        raise ValueError("solve_cm: no common-feature constraints between agents")
    # factor="auto": per agent the G_j kind with the smaller measured cost of factoring
    # plus the len(rows) right-hand sides of K_jᵀK_j (zenvio.hub.solver.bls.FactorChooser)
    chooser = FactorChooser() if opts.factor == "auto" else None
    kinds = [None] * len(maps)
    for it in range(opts.max_iterations):
        t0 = time.process_time()
        w0 = time.perf_counter()
        a = time.process_time()
        A, A_tau, c = linearize_constraints(maps, common, tau, tcol)
        t_lin = time.process_time() - a
        t_G = t_K = 0.0
        m_dim = A_tau.shape[0]
        KtK = None  # memory-lean: allocated (packed) after the last G_j is spilled
        if keep_factors:  # dense (the covariance of App. C reads T11)
            KtK = np.zeros((m_dim, m_dim), order="F")
        Kty = np.zeros(m_dim)
        Gs, hg, rows_A, written = [], [], [], []
        spilled, spill_dir = {}, None
        if not keep_factors:
            spill_dir = tempfile.TemporaryDirectory(prefix="zv_cm_")
        kt = {}  # CPU s of the K_j solves and the KᵀK products
        last_G = None
        for j, m in enumerate(maps):
            a = time.process_time()
            H, g, _ = hessian_single(m)  # JᵀJ from row chunks: J is never held whole
            rows, Aj = _constraint_rows(A[j])
            b = time.process_time()
            reused = it == 0 and G0 is not None and G0[j] is not None
            if reused:
                G = G0[j]
                info.factors_reused += 1
                if getattr(G, "_spill", None) is not None:  # handed over in a file (zenvio.hub.batch.merge)
                    G = copy.deepcopy(G)  # the caller's stays spilled
                    G.restore_inplace()
            else:
                last_G = None
                kinds[j] = chooser.pick(len(rows)) if chooser else None
                G = factor_hessian(H, single_point_cols(m), opts, kind=kinds[j])
            nnz_H = H.nnz
            del H
            c1 = time.process_time()
            x = np.asarray(G.solve(g)).ravel()  # H_j⁻¹ g_j = G_j⁻ᵀ y1_j (CHOLMOD's, before a spill)
            Kty[rows] += Aj @ x
            c_solve = time.process_time()
            lean = not keep_factors and hasattr(G, "spill_inplace")
            if lean:
                # memory-lean: the factor goes to a temporary file until the second
                # back-substitution (only one G_j is ever in memory); its L stays for
                # K_jᵀK_j, so that CHOLMOD's factor and a copy of L are never held with it
                if G is (G0[j] if G0 is not None else None):
                    G = copy.copy(G)  # do not spill the caller's single-map factor
                G.spill_inplace(os.path.join(spill_dir.name, f"G{j}.npz"), keep_lower=True)
            c_spill = time.process_time()
            if keep_factors:
                _add_inv_quadratic_inplace(KtK, G, rows, Aj, kt)  # (39)-(40)
            else:  # K_jᵀK_j to a file now, summed into KᵀK after the last G_j is gone
                path = os.path.join(spill_dir.name, f"KtK{j}.bin")
                with open(path, "wb") as fh:
                    written.append((path, _write_inv_quadratic(fh, G, rows, Aj, kt)))
            if lean:
                G.release_inplace()
                spilled[j] = G
            c2 = time.process_time()
            if chooser and not reused:
                chooser.record(kinds[j], nnz_H, (c1 - b) + (c_spill - c_solve),
                               (c_solve - c1) + (c2 - c_spill), len(rows))
            hg.append(x)
            rows_A.append((rows, Aj))
            if keep_factors:
                Gs.append(G)
            elif not lean:  # no spill support: only the last agent's factor survives into phase 2
                last_G = G if j == len(maps) - 1 else None
            del G, g
            t_lin += b - a
            t_G += (c1 - b) + (c_spill - c_solve)
            t_K += (c_solve - c1) + (c2 - c_spill)
        if not keep_factors:  # KᵀK (packed, half of m x m) summed from the written K_jᵀK_j
            info.rss_before_KtK = max(info.rss_before_KtK, _rss_bytes())
            a = time.process_time()
            KtK = (np.zeros(m_dim * (m_dim + 1) // 2), m_dim)
            for (path, slices), (rows, _) in zip(written, rows_A):
                with open(path, "rb") as fh:
                    _add_written_inplace(KtK[0], m_dim, fh, rows, slices)
                os.remove(path)
            dt = time.process_time() - a
            t_K += dt
            kt["product"] = kt.get("product", 0.0) + dt
        a = time.process_time()
        T11, T21, T22 = _T_blocks(KtK, A_tau)
        del KtK
        dtau, lam = _lam_tau(T11, T21, T22, -c, Kty)
        # App. C: Cov(tau) = (T22 T22ᵀ)⁻¹ -- n_tau x n_tau, kept whatever keep_factors says
        info.tau_cov = sla.cho_solve((T22, True), np.eye(T22.shape[0])) if T22.size else np.zeros((0, 0))
        if not keep_factors:
            T11 = T21 = T22 = None  # m x m: not needed for the second back-substitution
        t_T = time.process_time() - a
        dx = []
        for j, m in enumerate(maps):
            a = time.process_time()
            if keep_factors:
                G = Gs[j]
            elif j in spilled:
                G = spilled.pop(j)
                G.restore_inplace()
            elif j == len(maps) - 1 and last_G is not None:
                G, last_G = last_G, None
            else:
                H, _, _ = hessian_single(m)
                G = factor_hessian(H, single_point_cols(m), opts, kind=kinds[j])
                del H
            b = time.process_time()
            rows, Aj = rows_A[j]
            dx.append(hg[j] - np.asarray(G.solve(Aj.T @ lam[rows])).ravel())
            t_G += b - a
            del G
        if spill_dir is not None:
            spill_dir.cleanup()
        for m, d in zip(maps, dx):
            m.retract_inplace(d)
        retract_tau_inplace(tau, dtau)
        info.add_block("linearize", t_lin)
        info.add_block("G", t_G)
        # K_jᵀK_j = A_j H_j⁻¹ A_jᵀ is accumulated as K_j's column blocks are solved (no
        # stored K): "K" = the solves (+ H_j⁻¹ g_j), "KtK" = the products and accumulation
        info.add_block("K", t_K - kt.get("product", 0.0))
        info.add_block("KtK", kt.get("product", 0.0))
        info.add_block("T11", t_T)
        F = CMFactors(Gs, None, T11, T21, T22, A=A) if keep_factors else None
        info.K_bytes = 0
        info.iter_s.append(time.perf_counter() - w0)
        info.iter_cpu_s.append(time.process_time() - t0)
        info.iterations += 1
        step = np.sqrt(sum(float(d @ d) for d in dx) + float(dtau @ dtau))
        n = sum(len(d) for d in dx) + len(dtau)
        info.cost.append(float(c @ c))
        if progress:
            progress(f"cm iteration {it + 1}: |c| {np.linalg.norm(c):.3g}, |dx| {step:.3g}")
        if step < n * opts.tol_per_dim:
            info.converged = True
            break
    return maps, tau, info, F


def cm_covariance(F: CMFactors, A_dims: list, select: list) -> np.ndarray:
    """Covariance (Appendix C) of selected error-state entries of [dx_1 … dx_N, dx_tau].

    select: list of (block, index array) with block = agent index or "tau". Returns the
    dense covariance of the concatenated selection:
      Cov(x)   = (GGᵀ)⁻¹ + G⁻ᵀ K M22 Kᵀ G⁻¹,  M22 = -(T11T11ᵀ)⁻¹ + T11⁻ᵀT21ᵀ(T22T22ᵀ)⁻¹T21T11⁻¹
      Cov(x,τ) = -G⁻ᵀ K T11⁻ᵀ T21ᵀ (T22T22ᵀ)⁻¹,   Cov(τ) = (T22T22ᵀ)⁻¹.
    """
    m = F.T11.shape[0]
    n_tau = F.T22.shape[0]
    P22 = sla.cho_solve((F.T22, True), np.eye(n_tau)) if n_tau else np.zeros((0, 0))
    # rows of G⁻ᵀ K for the selection: (G⁻¹ E_S)ᵀ K ; W_S = S-columns of G⁻¹
    blocks_xK, blocks_inv, sizes = [], [], []
    for blk, idx in select:
        idx = np.asarray(idx)
        if blk == "tau":
            blocks_xK.append(None)
            blocks_inv.append(None)
        else:
            n = A_dims[blk]
            E = sp.csc_matrix((np.ones(len(idx)), (idx, np.arange(len(idx)))), shape=(n, len(idx)))
            V = _dense(F.G[blk].solve_G(E))  # (n, s): G⁻¹ E_S
            blocks_inv.append((blk, V))
            if F.K is not None:
                blocks_xK.append(_dense(F.K[blk].T @ V).T)  # (s, m) = E_Sᵀ G⁻ᵀ K
            else:  # E_Sᵀ G⁻ᵀ K = E_Sᵀ H⁻¹ A_jᵀ
                blocks_xK.append(_dense(F.A[blk] @ _dense(F.G[blk].solve_Gt(V))).T)
        sizes.append(len(idx))
    # U = T11⁻¹ Kᵀ G⁻¹ E_S  (m, s) per block
    out = np.zeros((sum(sizes), sum(sizes)))
    off = np.concatenate([[0], np.cumsum(sizes)])
    Us = [None if xk is None else sla.solve_triangular(F.T11, xk.T, lower=True) for xk in blocks_xK]
    for p, (bp, _) in enumerate(select):
        for q, (bq, _) in enumerate(select):
            sp_, sq = slice(off[p], off[p + 1]), slice(off[q], off[q + 1])
            if bp == "tau" and bq == "tau":
                out[sp_, sq] = P22[np.ix_(select[p][1], select[q][1])]
            elif bp == "tau":
                # Cov(τ, x) = -(T22T22ᵀ)⁻¹ T21 T11⁻¹ Kᵀ G⁻¹ E
                out[sp_, sq] = -(P22 @ F.T21 @ Us[q])[select[p][1]]
            elif bq == "tau":
                out[sp_, sq] = -(P22 @ F.T21 @ Us[p])[select[q][1]].T
            else:
                Up, Uq = Us[p], Us[q]
                val = -Up.T @ Uq + (F.T21 @ Up).T @ P22 @ (F.T21 @ Uq)
                if bp == bq:
                    Vp = blocks_inv[p][1]
                    Vq = blocks_inv[q][1]
                    val = val + Vp.T @ Vq  # (GGᵀ)⁻¹ restricted
                out[sp_, sq] = val
    del m
    return out
