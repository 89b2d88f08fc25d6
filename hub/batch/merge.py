"""The hub's batch merge: single-map BLS per agent, 4-dof initialization + MST, then CM
(exact or sparse) and optionally the BLS baseline, each solve measured in a fresh
process (zenvio.hub.batch.fresh_process), and the grid chosen for a budget.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from zenvio.geometry.align4dof import Align4DofOptions
from zenvio.hub.batch.fresh_process import solve_in_fresh_process
from zenvio.hub.solver.bls import GaussNewtonOptions, solve_merged_bls, solve_single_map
from zenvio.hub.solver.budget import CostModel, choose, dense_cholesky_coefficient
from zenvio.hub.solver.cm import solve_cm
from zenvio.hub.solver.merged_map import MergedMap, merged_map
from zenvio.hub.solver.problem import AgentMap, CommonFeatures, positions_in_root
from zenvio.hub.solver.spanning_tree import component_problem, initialize_transforms
from zenvio.hub.solver.sparsify import SparsifyOptions, sparsify


@dataclass(frozen=True)
class MergeOptions:
    """Typed merge configuration (composed: Gauss-Newton, 4-dof RANSAC, sparsification)."""

    gn: GaussNewtonOptions = field(default_factory=GaussNewtonOptions)
    align: Align4DofOptions = field(default_factory=Align4DofOptions)
    sparsify: SparsifyOptions = field(default_factory=SparsifyOptions)
    seed: int = 0
    # False: memory-lean (each G_j spilled to a file, KᵀK packed and summed from files
    # after the factorizations: zenvio.hub.solver.cm.solve_cm); True: every G_j kept, KᵀK dense (faster)
    cm_keep_factors: bool = False


def grid_label(grid) -> str | float:
    """Report label: "init" | "exact" | metres."""
    return grid if isinstance(grid, str) else float(grid)


def parse_grid(text: str):
    """--grid value: init | exact | auto | METRES (> 0)."""
    if text in ("init", "exact", "auto"):
        return text
    try:
        g = float(text)
    except ValueError:
        raise ValueError(f"--grid: expected init|exact|auto|METRES, got {text!r}") from None
    if not g > 0:
        raise ValueError(f"--grid: grid size must be > 0 m, got {text!r}")
    return g


def rmsd(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))



@dataclass
class PreparedMerge:
    """Single maps, their factors, and the initialization (per component)."""

    single: list
    factors: list
    init: object
    single_info: list


def prepare(maps: list[AgentMap], common: CommonFeatures, options: MergeOptions, progress=None) -> PreparedMerge:
    """Single-map BLS per agent (one after another) and the 4-dof initialization + MST."""
    single, factors, infos = [], [], []
    for j, m in enumerate(maps):
        est, fac, info = solve_single_map(m, options.gn)
        single.append(est)
        factors.append(fac)
        infos.append(info)
        if progress:
            progress(f"single-map BLS agent {j}: {info.iterations} iterations")
    init = initialize_transforms(single, common, np.random.default_rng(options.seed), options.align)
    return PreparedMerge(single, factors, init, infos)


def component_constraints(prep: PreparedMerge, ci: int, grid, options: MergeOptions):
    """(maps, kept common, tau, sparsify info) of component ci for one grid choice."""
    comp = prep.init.components[ci]
    cmaps, ccommon = component_problem(prep.single, prep.init.common, comp)
    tau = prep.init.tau[ci]
    if grid == "init":
        return cmaps, CommonFeatures.empty(), tau, {"features": 0}
    g = None if grid == "exact" else float(grid)
    kept, info = sparsify(cmaps, ccommon, tau, g, np.random.default_rng(options.seed), options.sparsify)
    return cmaps, kept, tau, info


def run_solves(
    prep: PreparedMerge, grids: list, methods: tuple = ("cm",), options: MergeOptions | None = None,
    fresh_process: bool = True, truth_positions: list | None = None, progress=None,
    components: list[int] | None = None, merged_maps: dict | None = None,
) -> list[dict]:
    """Solve each component (every one, or those indexed in ``components``) for each grid and
    method; report rows (ARCHITECTURE.md keys).

    merged_maps: a dict to fill with {(component, grid label, method): MergedMap} (the
    solved maps in the root frame, zenvio.hub.solver.merged_map), when given.

    truth_positions: optional per-component (sum K, 3) true keyframe positions in the
    root frame (bench/tests only) for rmsd_vs_truth_m.
    """
    opts = options or MergeOptions()
    rows = []
    for ci, comp in enumerate(prep.init.components):
        if len(comp) < 2 or (components is not None and ci not in components):
            continue
        exact_pos = None
        ordered = sorted(grids, key=lambda g: 0 if g == "exact" else 1)
        for grid in ordered:
            cmaps, kept, tau, sinfo = component_constraints(prep, ci, grid, opts)
            for variant in methods:
                # "cm-keep": CM keeping every G_j (faster); "cm": as options.cm_keep_factors
                method = "cm" if variant.startswith("cm") else variant
                keep = True if variant == "cm-keep" else opts.cm_keep_factors
                if grid == "init":
                    if variant != "cm":
                        continue
                    pos = positions_in_root(cmaps, tau)
                    stats = {"iterations": 0, "time_per_iter_s": 0.0, "cpu_per_iter_s": 0.0, "blocks_s": {},
                             "peak_rss_bytes": 0, "positions": pos, "converged": True,
                             "merged": merged_map(cmaps, tau, method="init") if merged_maps is not None else None}
                elif fresh_process:
                    stats = solve_in_fresh_process(cmaps, kept, tau, method, opts.gn, keep,
                                                   G0=[prep.factors[a] for a in comp])
                else:
                    if method == "cm":
                        om, ot, info, _ = solve_cm(cmaps, kept, tau, [prep.factors[a] for a in comp], opts.gn,
                                                   keep_factors=keep)
                    else:
                        om, ot, info, _, _ = solve_merged_bls(cmaps, kept, tau, opts.gn)
                    tcov = info.tau_cov if method == "cm" else None
                    stats = {"iterations": info.iterations, "time_per_iter_s": info.time_per_iter_s,
                             "cpu_per_iter_s": info.cpu_per_iter_s,
                             "blocks_s": {k: v / info.iterations for k, v in info.blocks_s.items()},
                             "peak_rss_bytes": None, "positions": positions_in_root(om, ot),
                             "converged": info.converged, "factors_reused": info.factors_reused,
                             "merged": merged_map(om, ot, kept, tcov, method) if merged_maps is not None else None}
                if grid == "exact" and method == "cm" and exact_pos is None:
                    exact_pos = stats["positions"]
                row = {
                    "component": ci, "agents": [int(a) for a in comp], "method": method,
                    "cm_keep_factors": bool(keep) if method == "cm" else None,
                    "grid": grid_label(grid), "constraint_dim": 3 * len(kept),
                    "common_features": int(sinfo.get("features", 0)),
                    "iterations": stats["iterations"], "converged": stats["converged"],
                    "time_per_iter_s": stats["time_per_iter_s"],
                    "cpu_per_iter_s": stats.get("cpu_per_iter_s"),
                    "blocks_s": {k: stats["blocks_s"].get(k, 0.0) for k in ("G", "K", "KtK", "T11")}
                    | {k: v for k, v in stats["blocks_s"].items() if k not in ("G", "K", "KtK", "T11")},
                    "peak_rss_bytes": stats["peak_rss_bytes"],
                    "K_bytes": stats.get("K_bytes", 0),
                    "factors_reused": stats.get("factors_reused", 0),
                    "rmsd_vs_exact_m": rmsd(stats["positions"], exact_pos) if exact_pos is not None else None,
                    "rmsd_vs_truth_m": (rmsd(stats["positions"], truth_positions[ci])
                                        if truth_positions is not None else None),
                }
                rows.append(row)
                if merged_maps is not None:
                    mm: MergedMap = stats["merged"]
                    mm.grid = row["grid"]
                    mm.stats = {k: row[k] for k in ("iterations", "converged", "constraint_dim", "common_features",
                                                    "time_per_iter_s", "peak_rss_bytes", "rmsd_vs_exact_m")}
                    merged_maps[(ci, row["grid"], method)] = mm
                if progress:
                    progress(f"{method} grid={row['grid']}: m={row['constraint_dim']}, "
                             f"{row['iterations']} it, {row['time_per_iter_s']:.3g} s/it")
    return rows


# ------------------------------------------------------------------ budget-aware choice

DEFAULT_CANDIDATES = ("exact", 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def choose_grid(
    prep: PreparedMerge, ci: int, memory_budget: float | None, time_budget: float | None = None,
    options: MergeOptions | None = None, candidates=DEFAULT_CANDIDATES, probe: list | None = None,
    progress=None, margin: float = 0.05,
) -> dict:
    """Pick the finest sparsification of component ci whose predicted peak memory (and
    time per iteration) fits (§V-C4 cost model, zenvio.hub.solver.budget).

    Two probe solves (the coarsest candidate and one near a quarter of the finest m), each
    in a fresh process, calibrate the model (pass ``probe``, a list, to reuse them). Returns the report's "budget" entry; "chosen" is a grid.
    """
    opts = options or MergeOptions()
    cands = []
    seen = set()
    for g in candidates:
        _, kept, _, sinfo = component_constraints(prep, ci, g, opts)
        m = 3 * len(kept)
        if m in seen or m == 0:
            continue  # grids that keep the same constraints are the same solve
        seen.add(m)
        cands.append({"grid": grid_label(g), "constraint_dim": m, "common_features": sinfo["features"]})
    cands.append({"grid": "init", "constraint_dim": 0, "common_features": 0})
    if probe is None:
        # two probes: the coarsest candidate and one near a quarter of the finest m
        solvable = cands[:-1]
        if not solvable:
            return {"chosen": "init", "candidates": cands}
        picks = [solvable[-1]]
        target = solvable[0]["constraint_dim"] / 4
        mid = min(solvable[:-1], key=lambda c: abs(c["constraint_dim"] - target), default=None)
        if mid is not None:
            picks.append(mid)
        probe = []
        for c in picks:
            cmaps, kept, tau, _ = component_constraints(prep, ci, c["grid"], opts)
            if progress:
                progress(f"budget probe: grid {c['grid']}, m = {3 * len(kept)}")
            st = solve_in_fresh_process(cmaps, kept, tau, "cm", opts.gn, opts.cm_keep_factors)
            st["constraint_dim"] = 3 * len(kept)
            st["grid"] = c["grid"]
            probe.append(st)
    model = CostModel.calibrate(probe, dense_cholesky_coefficient(), packed=not opts.cm_keep_factors)
    chosen, rows = choose(cands, model, memory_budget, time_budget, margin)
    return {
        "memory_budget_bytes": memory_budget, "time_budget_s": time_budget, "margin": margin,
        "model": model.as_dict(),
        "probes": [{"grid": p["grid"], "constraint_dim": p["constraint_dim"], "peak_rss_bytes": p["peak_rss_bytes"],
                    "time_per_iter_s": p["time_per_iter_s"]} for p in probe],
        "candidates": rows, "chosen": chosen["grid"],
        "predicted_peak_bytes": chosen["predicted_peak_bytes"],
        "predicted_time_per_iter_s": chosen["predicted_time_per_iter_s"],
        "_probe_stats": probe,
    }
