"""Batch least squares: one agent's map (CM paper §V-A, eqs 22-24) and the merged BLS
baseline over all agents with the transforms (eq 33), both by Gauss-Newton with a sparse
Cholesky (CHOLMOD, GaussNewtonOptions) of the Hessian.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from zenvio.hub.solver.problem import (
    FEAT_DIM,
    KF_DIM,
    AgentMap,
    CommonFeatures,
    Transforms,
    hessian_merged,
    hessian_single,
    linearize_merged,
    residual_single,
    retract_tau_inplace,
)
from zenvio.hub.solver.sparse_chol import DEFAULT_ORDERING, MODES, ORDERINGS, SchurCholesky, SparseCholesky


@dataclass(frozen=True)
class GaussNewtonOptions:
    """max_iterations; tol_per_dim: converged when ||dx|| < dim * tol_per_dim (§V-A: 1e-5);
    backend: "cholmod" | "qdldl" | None (default available).

    factor (the single maps and CM's G_j): "schur" (points eliminated first, then a
    sparse Cholesky of the pose system: zenvio.hub.solver.sparse_chol.SchurCholesky) | "sparse" (one
    sparse Cholesky of the whole Hessian) | "auto" (per Hessian the one with the
    smaller predicted CPU cost, factorization + its right-hand-side solves, measured on
    the same solve's earlier factorizations: FactorChooser. With K_jᵀK_j solved on the
    constraints' etree reach (zenvio.hub.solver.reach_solve), the whole Hessian's factor made the
    cheaper CM iteration at low overlap (synth900, 794 common features: 17.7 against
    21.0 CPU s) and Schur's at exact CM with dense overlap (synth900, m = 9375: 39.1
    against 43.7 s), in-process, one run each).
    Default "schur": "auto" pays for trying each kind once per solve, which on small
    merges (the hub's periodic ones; the 200-keyframe budget problem at a 32 m grid)
    cost more than it saved (2.91 against 2.26 CPU s/iter, 66 against 52 MB peak); the
    large tables (bench/results/merge_building_synth*.md) are measured with "auto"
    (bench.merge_building --factor).
    bls_factor: the choice for the merged BLS baseline, "sparse" (default: eliminating
    the points first made the merged pose system 2.5x slower to factor) | "schur".
    chol_mode / bls_chol_mode: CHOLMOD "simplicial" | "supernodal" | "auto" (default:
    CHOLMOD's choice from its symbolic analysis; a supernodal factor is converted to
    simplicial before many right-hand sides: SparseCholesky.prepare_many_solves).
    ordering: CHOLMOD's fill-reducing ordering (zenvio.hub.solver.sparse_chol.ORDERINGS; default
    "metis", 1/4-1/3 of AMD's factor time on one agent's Hessian); bls_ordering: the
    merged BLS's, None = the same ("default" = CHOLMOD's own rule, what a stock CHOLMOD
    BLS does: bench.merge_building --bls-ordering). Each method gets the factorization
    that is fastest for it (bench/results/merge_building_*.md). Block times are CPU
    seconds (time.process_time)."""

    max_iterations: int = 20
    tol_per_dim: float = 1e-5
    backend: str | None = None
    factor: str = "schur"
    chol_mode: str = "auto"
    bls_factor: str = "sparse"
    bls_chol_mode: str = "auto"
    ordering: str = DEFAULT_ORDERING
    bls_ordering: str | None = None

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("GaussNewtonOptions.max_iterations: expected >= 1")
        if not self.tol_per_dim > 0:
            raise ValueError("GaussNewtonOptions.tol_per_dim: expected > 0")
        if self.factor not in FACTOR_KINDS + ("auto",):
            raise ValueError(f"GaussNewtonOptions.factor: expected schur|sparse|auto, got {self.factor!r}")
        if self.bls_factor not in FACTOR_KINDS:
            raise ValueError(f"GaussNewtonOptions.bls_factor: expected schur|sparse, got {self.bls_factor!r}")
        for name in ("chol_mode", "bls_chol_mode"):
            if getattr(self, name) not in MODES:
                raise ValueError(f"GaussNewtonOptions.{name}: expected simplicial|supernodal|auto, "
                                 f"got {getattr(self, name)!r}")
        for name in ("ordering", "bls_ordering"):
            value = getattr(self, name)
            if value not in ORDERINGS and not (name == "bls_ordering" and value is None):
                raise ValueError(f"GaussNewtonOptions.{name}: expected one of {ORDERINGS}, got {value!r}")


FACTOR_KINDS = ("sparse", "schur")


class FactorChooser:
    """factor="auto": which kind ("sparse" | "schur") factors the next Hessian.

    Predicted CPU cost of a kind for a Hessian with nnz(H) nonzeros and r right-hand
    sides (CM: agent j's constraint rows, K_jᵀK_j = A_j H_j⁻¹ A_jᵀ; single map: 0):
        nnz(H) (f_kind + r s_kind),
    f = factorization seconds per nonzero of H, s = seconds of the right-hand-side work
    (solves and products) per right-hand side and nonzero of H, both measured (CPU
    time) on this solve's latest factorization of that kind. A kind not yet measured is
    picked first (in FACTOR_KINDS order), so the first two factorizations calibrate it;
    the factors are interchangeable (each G Gᵀ = H), so results differ only by rounding.
    """

    def __init__(self) -> None:
        self.cost: dict[str, tuple[float, float | None]] = {}

    def pick(self, n_rhs: int = 0) -> str:
        for k in FACTOR_KINDS:
            if k not in self.cost:
                return k
        def predicted(k):
            f, s = self.cost[k]
            return f + n_rhs * (s or 0.0)
        return min(FACTOR_KINDS, key=predicted)

    def record(self, kind: str, nnz: int, factor_s: float, rhs_s: float | None = None, n_rhs: int = 0) -> None:
        """Measured CPU seconds of one factorization (and of its n_rhs right-hand sides)."""
        nnz = max(1, int(nnz))
        s = rhs_s / (n_rhs * nnz) if (rhs_s is not None and n_rhs > 0) else self.cost.get(kind, (0, None))[1]
        self.cost[kind] = (factor_s / nnz, s)


def factor_hessian(H: sp.spmatrix, point_cols: np.ndarray, opts: GaussNewtonOptions, merged: bool = False,
                   kind: str | None = None):
    """G with G Gᵀ = H (eq 24) by the configured method; point_cols (F,) first column of
    each inverse-depth point (eliminated first with factor="schur"); merged: the BLS
    baseline's Hessian (uses opts.bls_factor); kind: "schur" | "sparse" overriding
    opts.factor (a FactorChooser's pick; factor="auto" without one: "sparse")."""
    mode = opts.bls_chol_mode if merged else opts.chol_mode
    kind = opts.bls_factor if merged else (kind or opts.factor)
    ordering = (opts.bls_ordering or opts.ordering) if merged else opts.ordering
    if kind == "auto":
        kind = FACTOR_KINDS[0]
    if kind == "schur":
        return SchurCholesky(H, point_cols, opts.backend, mode, ordering)
    return SparseCholesky(H, opts.backend, mode, ordering)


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
    # (every G_j spilled), max over iterations; 0 otherwise (zenvio.hub.solver.budget's P_K)
    rss_before_KtK: int = 0
    factors_reused: int = 0  # CM: single-map factors G_j used in the first iteration (§V-C4)
    # CM: Cov(x_tau) = (T22 T22ᵀ)⁻¹ (App. C) at the last linearization, tau_columns order
    tau_cov: np.ndarray | None = None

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
    chooser = FactorChooser() if opts.factor == "auto" else None
    for _ in range(opts.max_iterations):
        t0 = time.process_time()
        w0 = time.perf_counter()
        H, g, cost0 = hessian_single(m)
        t1 = time.process_time()
        fac = None  # the previous iteration's factor is not kept alive while refactoring
        kind = chooser.pick() if chooser else None
        fac = factor_hessian(H, single_point_cols(m), opts, kind=kind)
        t2 = time.process_time()
        if chooser:
            chooser.record(kind, H.nnz, t2 - t1)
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
    """The BLS baseline (eq 33): a sparse Cholesky of the whole merged Hessian (opts.bls_*).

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
