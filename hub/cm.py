"""Cooperative mapping as a constrained problem (CM paper §V-C, eqs 34-42, Theorem 2)
and its covariance (Appendix C).

Each Gauss-Newton iteration solves the KKT system (37)
    [ H   Aᵀ  0  ] [dx ]   [ g ]      H = blockdiag(J_jᵀ J_j),  g_j = J_jᵀ b_j
    [ A   0   Aτ ] [ λ ] = [ r ]      A = [A_1 … A_N],  r = -c(x)
    [ 0   Aτᵀ 0  ] [dxτ]   [ 0 ]
with the factorization (38): G_j G_jᵀ = H_j, G_j K_j = A_jᵀ (39), T11 T11ᵀ = KᵀK (40),
T11 T21ᵀ = Aτ (41), T22 T22ᵀ = T21 T21ᵀ (42), then two block back-substitutions.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from hub.bls import GaussNewtonOptions, SolveInfo
from hub.problem import (
    AgentMap, CommonFeatures, Transforms, linearize_constraints, linearize_single,
    retract_tau_inplace, tau_columns,
)
from hub.sparse_chol import SparseCholesky


@dataclass
class CMFactors:
    """The blocks of (38) at one linearization: G (per agent), K (per agent, sparse
    (dim_j, m)), T11 (m, m) lower, T21 (n_tau, m), T22 (n_tau, n_tau) lower."""

    G: list
    K: list
    T11: np.ndarray
    T21: np.ndarray
    T22: np.ndarray


_CHUNK_BYTES = 4 * 2**20  # dense row chunk of K for the KᵀK accumulation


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


def _T_blocks(KtK: np.ndarray, A_tau: sp.spmatrix):
    """T11 (40, in place on KtK's lower triangle), T21 (41), T22 (42)."""
    T11 = sla.cholesky(KtK, lower=True, overwrite_a=True, check_finite=False)
    T21 = sla.solve_triangular(T11, _dense(A_tau), lower=True, check_finite=False).T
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
    y2 = sla.solve_triangular(T11, r - Kty, lower=True, check_finite=False)
    if T22.shape[0]:
        y3 = sla.solve_triangular(T22, T21 @ y2, lower=True)
        dtau = sla.solve_triangular(T22.T, y3, lower=False)
    else:
        dtau = np.zeros(0)
    lam = sla.solve_triangular(T11.T, T21.T @ dtau - y2, lower=False, check_finite=False)
    return dtau, lam


def cm_solve(F: CMFactors, g: list, r: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
    """Two back-substitutions with (38): returns (dx_j list, dx_tau, λ)."""
    y1 = [np.asarray(G.solve_G(gj)).ravel() for G, gj in zip(F.G, g)]
    Kty = sum(np.asarray(k.T @ y) for k, y in zip(F.K, y1))
    dtau, lam = _lam_tau(F.T11, F.T21, F.T22, r, Kty)
    dx = [np.asarray(G.solve_Gt(y - k @ lam)).ravel() for G, k, y in zip(F.G, F.K, y1)]
    return dx, dtau, lam


def solve_cm(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms,
    G0: list | None = None, options: GaussNewtonOptions | None = None, progress=None,
    keep_factors: bool = True,
) -> tuple[list[AgentMap], Transforms, SolveInfo, CMFactors | None]:
    """Gauss-Newton on the constrained CM problem (34)/(43) over one connected component.

    maps: the single-map estimates; common: the constraints kept (all = exact CM, a
    subset = sparse CM); tau: initial transforms (§V-B); G0: the single-map factors,
    reused in the first iteration (§V-C4). G_j are built one agent after another, each
    followed at once by K_j, G_j⁻¹g_j and its KᵀK share. keep_factors=False keeps only
    one G_j alive at a time (memory ≈ the largest agent's factorization, as the paper's
    Table III) and re-factors H_j for the second back-substitution (G time doubles).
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
    for it in range(opts.max_iterations):
        t0 = time.perf_counter()
        a = time.perf_counter()
        A, A_tau, c = linearize_constraints(maps, common, tau, tcol)
        t_lin = time.perf_counter() - a
        t_G = t_K = t_KtK = 0.0
        m_dim = A_tau.shape[0]
        KtK = np.zeros((m_dim, m_dim), order="F")
        Kty = np.zeros(m_dim)
        Ks, y1s, Gs, Hs = [], [], [], []
        for j, m in enumerate(maps):
            a = time.perf_counter()
            J, res = linearize_single(m)
            H = (J.T @ J).tocsc()
            g = -(J.T @ res)
            del J, res
            b = time.perf_counter()
            if it == 0 and G0 is not None and G0[j] is not None:
                G = G0[j]
            else:
                G = SparseCholesky(H, opts.backend)
            c1 = time.perf_counter()
            K = _K_block(G, A[j])  # (39)
            y1 = np.asarray(G.solve_G(g)).ravel()
            c2 = time.perf_counter()
            KtK = _accumulate_KtK_inplace(KtK, K)
            Kty += np.asarray(K.T @ y1).ravel()
            c3 = time.perf_counter()
            Ks.append(K)
            y1s.append(y1)
            if keep_factors:
                Gs.append(G)
            else:
                Hs.append(H)
                last_G = G  # the last agent's factor is still alive for phase 2
            del G, H, g
            t_lin += b - a
            t_G += c1 - b
            t_K += c2 - c1
            t_KtK += c3 - c2
        a = time.perf_counter()
        T11, T21, T22 = _T_blocks(KtK, A_tau)
        del KtK
        dtau, lam = _lam_tau(T11, T21, T22, -c, Kty)
        t_T = time.perf_counter() - a
        dx = []
        for j in range(len(maps)):
            a = time.perf_counter()
            if keep_factors:
                G = Gs[j]
            elif j == len(maps) - 1:
                G, last_G = last_G, None
            else:
                G = SparseCholesky(Hs[j], opts.backend)
            b = time.perf_counter()
            dx.append(np.asarray(G.solve_Gt(y1s[j] - Ks[j] @ lam)).ravel())
            if not keep_factors:
                Hs[j] = None
                t_G += b - a
            del G
        for m, d in zip(maps, dx):
            m.retract_inplace(d)
        retract_tau_inplace(tau, dtau)
        info.add_block("linearize", t_lin)
        info.add_block("G", t_G)
        info.add_block("K", t_K)
        info.add_block("KtK", t_KtK)
        info.add_block("T11", t_T)
        F = CMFactors(Gs, Ks, T11, T21, T22) if keep_factors else None
        info.K_bytes = int(sum(k.data.nbytes + k.indices.nbytes + k.indptr.nbytes if sp.issparse(k)
                               else k.nbytes for k in Ks))
        info.iter_s.append(time.perf_counter() - t0)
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
            blocks_xK.append(_dense(F.K[blk].T @ V).T)  # (s, m) = E_Sᵀ G⁻ᵀ K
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
