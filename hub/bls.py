"""Batch least squares: one agent's map (CM paper §V-A, eqs 22-24) and the merged BLS
baseline over all agents with the transforms (eq 33), both by Gauss-Newton with a sparse
Cholesky (CHOLMOD supernodal) of the whole Hessian.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from hub.problem import (
    FEAT_DIM, KF_DIM, residual_single, AgentMap, CommonFeatures, Transforms, hessian_merged, hessian_single,
    linearize_merged, retract_tau_inplace,
)
from hub.sparse_chol import SchurCholesky, SparseCholesky


@dataclass(frozen=True)
class GaussNewtonOptions:
    """max_iterations; tol_per_dim: converged when ||dx|| < dim * tol_per_dim (§V-A: 1e-5);
    backend: "cholmod" | "qdldl" | None (default available); factor: "schur" (points
    eliminated first, then a sparse Cholesky of the pose system: hub.sparse_chol.
    SchurCholesky) | "sparse" (one sparse Cholesky of the whole Hessian) for the single
    maps and CM's G_j; bls_factor: the same choice for the merged BLS baseline (each
    method gets the factorization that is fastest for it: measured in
    bench/results/merge_building_*.md); chol_mode: CHOLMOD "simplicial" | "supernodal" |
    "auto" (both methods). Block times are CPU seconds (time.process_time)."""

    max_iterations: int = 20
    tol_per_dim: float = 1e-5
    backend: str | None = None
    factor: str = "schur"
    chol_mode: str = "simplicial"
    bls_factor: str = "sparse"

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("GaussNewtonOptions.max_iterations: expected >= 1")
        if not self.tol_per_dim > 0:
            raise ValueError("GaussNewtonOptions.tol_per_dim: expected > 0")
        for name in ("factor", "bls_factor"):
            if getattr(self, name) not in ("schur", "sparse"):
                raise ValueError(f"GaussNewtonOptions.{name}: expected schur|sparse, got {getattr(self, name)!r}")
        if self.chol_mode not in ("simplicial", "supernodal", "auto"):
            raise ValueError(f"GaussNewtonOptions.chol_mode: expected simplicial|supernodal|auto, got {self.chol_mode!r}")


def factor_hessian(H: sp.spmatrix, point_cols: np.ndarray, opts: GaussNewtonOptions, merged: bool = False):
    """G with G Gᵀ = H (eq 24) by the configured method; point_cols (F,) first column of
    each inverse-depth point (eliminated first with factor="schur"); merged: the BLS
    baseline's Hessian (uses opts.bls_factor)."""
    if (opts.bls_factor if merged else opts.factor) == "schur":
        return SchurCholesky(H, point_cols, opts.backend, opts.chol_mode)
    return SparseCholesky(H, opts.backend, opts.chol_mode)


def single_point_cols(m: AgentMap) -> np.ndarray:
    """First column of each feature in one agent's layout [keyframes, features]."""
    return KF_DIM * m.n_kf + FEAT_DIM * np.arange(m.n_feat)


@dataclass
class SolveInfo:
    """iterations, converged, cost per iteration (squared whitened residual; CM: squared
    constraint violation),
    time per iteration s, per-block seconds summed over iterations."""

    iterations: int = 0
    converged: bool = False
    cost: list = field(default_factory=list)
    iter_s: list = field(default_factory=list)
    iter_cpu_s: list = field(default_factory=list)  # CPU seconds per iteration (robust to load)
    blocks_s: dict = field(default_factory=dict)
    K_bytes: int = 0  # CM: memory of the K_j blocks (last iteration)
    # memory-lean CM: the process's RSS (bytes) just before the packed KᵀK is allocated
    # (every G_j spilled), max over iterations; 0 otherwise (hub.budget's P_K)
    rss_before_KtK: int = 0

    def add_block(self, name: str, dt: float) -> None:
        self.blocks_s[name] = self.blocks_s.get(name, 0.0) + dt

    @property
    def time_per_iter_s(self) -> float:
        return float(np.mean(self.iter_s)) if self.iter_s else 0.0

    @property
    def cpu_per_iter_s(self) -> float:
        return float(np.mean(self.iter_cpu_s)) if self.iter_cpu_s else 0.0


def solve_single_map(
    m: AgentMap, options: GaussNewtonOptions | None = None,
) -> tuple[AgentMap, SparseCholesky, SolveInfo]:
    """Gauss-Newton on one agent's cost (22). Returns (estimate, factor G_j, info).

    The factor is that of the last iteration's Hessian (CM reuses it, §V-C4).
    """
    opts = options or GaussNewtonOptions()
    m = m.copy()
    info = SolveInfo()
    fac = None
    for _ in range(opts.max_iterations):
        t0 = time.process_time()
        w0 = time.perf_counter()
        H, g, cost0 = hessian_single(m)
        t1 = time.process_time()
        fac = None  # the previous iteration's factor is not kept alive while refactoring
        fac = factor_hessian(H, single_point_cols(m), opts)
        t2 = time.process_time()
        dx = fac.solve(g)  # eq 24: two triangular solves
        # step halving when the full Gauss-Newton step increases the cost (far from the
        # optimum); near convergence the full step is always taken
        for _half in range(6):
            trial = m.copy()
            trial.retract_inplace(dx)
            r_t = residual_single(trial)
            if float(r_t @ r_t) <= cost0:
                break
            dx = 0.5 * dx
        m = trial
        info.add_block("linearize", t1 - t0)
        info.add_block("G", t2 - t1)
        info.iter_s.append(time.perf_counter() - w0)
        info.iter_cpu_s.append(time.process_time() - t0)
        info.cost.append(cost0)
        info.iterations += 1
        if np.linalg.norm(dx) < len(dx) * opts.tol_per_dim:
            info.converged = True
            break
    return m, fac, info


def merged_state_vector_step(maps, lay, tau, dx) -> None:
    """Apply a merged-BLS step dx to maps (in place) and tau (in place)."""
    for j, m in enumerate(maps):
        d = np.zeros(m.dim)
        k0 = lay.kf_col[j]
        d[: KF_DIM * m.n_kf] = dx[k0: k0 + KF_DIM * m.n_kf]
        fc = lay.feat_col[j]
        keep = fc >= 0
        df = np.zeros((m.n_feat, FEAT_DIM))
        df[keep] = dx[fc[keep][:, None] + np.arange(FEAT_DIM)]
        d[KF_DIM * m.n_kf:] = df.ravel()
        m.retract_inplace(d)
    col = [c for c in lay.tau_col if c >= 0]
    if col:
        retract_tau_inplace(tau, np.concatenate([dx[c: c + 4] for c in col]))


def sync_duplicates_inplace(maps: list[AgentMap], common: CommonFeatures, tau: Transforms) -> None:
    """Set each merged duplicate to its representative's point (for reporting only)."""
    for a, fa, b, fb in zip(common.agent_a, common.feat_a, common.agent_b, common.feat_b):
        pW = tau.to_root(a, maps[a].features_in_G()[fa])
        c, s = np.cos(tau.yaw[b]), np.sin(tau.yaw[b])
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        pGb = Rz.T @ (pW - tau.t[b])
        mb = maps[b]
        k = mb.feat_anchor[fb]
        pI = mb.R_ItoG[k].T @ (pGb - mb.p_IinG[k])
        pC = mb.R_CtoI.T @ (pI - mb.p_CinI)
        mb.feat_param[fb] = [pC[0] / pC[2], pC[1] / pC[2], 1.0 / pC[2]]


def solve_merged_bls(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms,
    options: GaussNewtonOptions | None = None, progress=None,
) -> tuple[list[AgentMap], Transforms, SolveInfo, SparseCholesky, object]:
    """The BLS baseline (eq 33): supernodal Cholesky of the whole merged Hessian.

    Returns (maps, tau, info, last factor, layout). Duplicates' parameters are not
    variables; on return they are set to their representative's point.
    """
    opts = options or GaussNewtonOptions()
    maps = [m.copy() for m in maps]
    tau = tau.copy()
    info = SolveInfo()
    fac = lay = None
    for it in range(opts.max_iterations):
        t0 = time.process_time()
        w0 = time.perf_counter()
        fac = None
        H, g, cost, lay = hessian_merged(maps, common, tau)  # from row chunks
        t1 = time.process_time()
        pc = np.concatenate([fc[fc >= 0] for fc in lay.feat_col])
        fac = None
        fac = factor_hessian(H, pc, opts, merged=True)
        del H
        t2 = time.process_time()
        dx = fac.solve(g)
        merged_state_vector_step(maps, lay, tau, dx)
        info.add_block("linearize", t1 - t0)
        info.add_block("factor", t2 - t1)
        info.iter_s.append(time.perf_counter() - w0)
        info.iter_cpu_s.append(time.process_time() - t0)
        info.cost.append(cost)
        info.iterations += 1
        if progress:
            progress(f"bls iteration {it + 1}: cost {cost:.6g}, |dx| {np.linalg.norm(dx):.3g}")
        if np.linalg.norm(dx) < len(dx) * opts.tol_per_dim:
            info.converged = True
            break
    sync_duplicates_inplace(maps, common, tau)
    return maps, tau, info, fac, lay


def merged_hessian(maps, common, tau):
    """(H, layout) of the merged problem at the given state (for covariance checks)."""
    J, r, lay = linearize_merged(maps, common, tau)
    return sp.csc_matrix(J.T @ J), lay
