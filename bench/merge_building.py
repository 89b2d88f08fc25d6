"""Building-scale merge benchmark: CM (exact and sparse) against the BLS baseline.

A table like the CM paper's Tables I-III: constraint dimension, common features, time
per Gauss-Newton iteration and its blocks, peak memory (RSS above the baseline of a
fresh process per solve, after loading the problem), position RMSD against the exact CM
and against the truth, and the CM/BLS ratios measured side by side in the same run,
single-threaded BLAS. Block times and "CPU s/iter" are CPU seconds of the solving
process (the machine is shared: wall time also counts waiting for a core).

    .venv/bin/python -m bench.merge_building --source sim --duration 360 --out FILE.md
    .venv/bin/python -m bench.merge_building --source synth --kf 400 --landmarks 24000 --out FILE.md

--source sim: the simulator's `building` world (4 agents in their own frames) written to
an MCAP recording and merged exactly as `zenvio merge FILE.mcap` does: each agent's
estimator (indp-slam) gives the initial keyframe states (zenvio.hub.batch.recording_problem.problem_from_recording).
--source synth: bench.merge_synth's dense-overlap layout (Keller-Hall-like, thousands of
common features) with perturbed-truth initial values (no sensor stream to run an
estimator on). --cache DIR keeps the prepared problem to re-run the solves.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench.merge_synth import make_problem
from zenvio.hub.batch.merge import MergeOptions, prepare, run_solves
from zenvio.hub.batch.recording_problem import problem_from_recording
from zenvio.hub.solver.bls import GaussNewtonOptions
from zenvio.hub.solver.sparse_chol import ORDERINGS
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


def _rz(y):
    c, s = np.cos(y), np.sin(y)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def truth_in_root(truth, comp):
    """True keyframe positions of the component's agents in the root agent's frame (synth)."""
    r = comp[0]
    out = []
    for j in comp:
        xw = truth.p[j] @ _rz(truth.yaw_w[j]).T + truth.t_w[j]
        out.append((xw - truth.t_w[r]) @ _rz(truth.yaw_w[r]))
    return np.concatenate(out)


def _sim_truth_positions(truth_arrays, maps, comp):
    """As bench.merge_sim.truth_positions_in_root, from cached (t, p_IinG, T_ownToWorld)."""
    T_r = truth_arrays[comp[0]][2]
    out = []
    for j in comp:
        t, p, T = truth_arrays[j]
        idx = np.clip(np.searchsorted(t, maps[j].t_kf - 1e-9), 0, len(t) - 1)
        pw = p[idx] @ T[:3, :3].T + T[:3, 3]
        out.append((pw - T_r[:3, 3]) @ T_r[:3, :3])
    return np.concatenate(out)


def build_problem(args, log):
    """(maps, common, truth_fn(prep) -> per-component truth positions, problem info)."""
    t0 = time.perf_counter()
    if args.source == "sim":
        cfg = load_scenario("building", duration_s=args.duration, frames="own", agents__count=args.agents)
        result = simulate(cfg, args.seed, progress=log)
        rec = Path(args.cache or "/tmp") / f"merge_building_sim_{args.seed}_{args.duration:g}.mcap"
        rec.parent.mkdir(parents=True, exist_ok=True)
        write_recording(rec, result)
        t_sim = time.perf_counter() - t0
        maps, common, extra = problem_from_recording(rec, progress=log)
        truth = [(tr.t, tr.p_IinG, tr.T_ownToWorld) for tr in result.truth]
        paths = [float(np.sum(np.linalg.norm(np.diff(tr.p_IinG, axis=0), axis=1))) for tr in result.truth]
        extra = dict(extra, simulate_s=t_sim, recording=str(rec))
    else:
        maps, common, st, _ = make_problem(
            args.seed, n_agents=args.agents, n_kf=args.kf, n_landmarks=args.landmarks,
            radius=args.radius, layout="building", center_dist=args.center_dist)
        truth = st
        paths = [float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) for p in st.p]
        extra = {}
    info = {"source": args.source, "agents": args.agents, "keyframes_per_agent": [m.n_kf for m in maps],
            "path_length_m": paths, "features": [m.n_feat for m in maps],
            "observations": [len(m.obs_feat) for m in maps], "matches": len(common),
            "generate_s": time.perf_counter() - t0, "ingest": extra}
    return maps, common, truth, info


def run(args) -> dict:
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    cache = Path(args.cache) / f"problem_{args.source}.pkl" if args.cache else None
    if cache is not None and cache.is_file() and not args.rebuild:
        with open(cache, "rb") as fh:
            maps, common, truth, pinfo = pickle.load(fh)
        log(f"problem from cache {cache}")
    else:
        maps, common, truth, pinfo = build_problem(args, log)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with open(cache, "wb") as fh:
                pickle.dump((maps, common, truth, pinfo), fh, protocol=pickle.HIGHEST_PROTOCOL)
    opts = MergeOptions(gn=GaussNewtonOptions(factor=args.factor, bls_ordering=args.bls_ordering),
                        cm_keep_factors=False)
    t0 = time.perf_counter()
    prep = prepare(maps, common, opts, progress=log)
    pinfo["prepare_s"] = time.perf_counter() - t0
    if args.source == "sim":
        tp = [_sim_truth_positions(truth, prep.single, c) for c in prep.init.components]
    else:
        tp = [truth_in_root(truth, c) for c in prep.init.components]
    grids = ["exact"] + [float(g) for g in args.grids] + ["init"]
    rows = run_solves(prep, grids, tuple(args.methods), opts, fresh_process=True, truth_positions=tp,
                      progress=log)
    return {"problem": pinfo, "initialization": prep.init.report, "solves": rows}


def table(rep: dict, component: int) -> str:
    rows = [r for r in rep["solves"] if r["component"] == component]
    grids = []
    for r in rows:
        if r["grid"] not in grids:
            grids.append(r["grid"])
    order = ["init"] + sorted([g for g in grids if not isinstance(g, str)], reverse=True) + ["exact"]
    grids = [g for g in order if g in grids]

    def key(r):
        return "cm-keep" if r["method"] == "cm" and r.get("cm_keep_factors") and r["grid"] != "init" else r["method"]

    get = {(key(r), r["grid"]): r for r in rows}

    def lbl(g):
        return {"init": "Initialization", "exact": "Exact"}[g] if isinstance(g, str) else f"{g:g} m grid"

    lines = ["| | " + " | ".join(lbl(g) for g in grids) + " |", "|---" * (len(grids) + 1) + "|"]

    def add(name, method, f):
        cells = []
        for g in grids:
            r = get.get((method, g))
            cells.append("–" if r is None or (g == "init" and method != "cm") else f(r))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")

    def ratio(name, a, b, k):
        cells = []
        for g in grids:
            x, y = get.get((a, g)), get.get((b, g))
            cells.append("–" if not x or not y or not y.get(k) else f"{x[k] / y[k]:.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")

    add("Constraint dimension", "cm", lambda r: str(r["constraint_dim"]))
    add("Common features", "cm", lambda r: str(r["common_features"]))
    add("Position RMSD vs exact CM (cm)", "cm",
        lambda r: "–" if r["rmsd_vs_exact_m"] is None else f"{100 * r['rmsd_vs_exact_m']:.1f}")
    add("Position RMSD vs truth (cm)", "cm",
        lambda r: "–" if r["rmsd_vs_truth_m"] is None else f"{100 * r['rmsd_vs_truth_m']:.1f}")
    add("BLS RMSD vs exact CM (cm)", "bls",
        lambda r: "–" if r["rmsd_vs_exact_m"] is None else f"{100 * r['rmsd_vs_exact_m']:.2g}")
    for mode, name in (("cm", "CM (one G_j alive)"), ("cm-keep", "CM (all G_j kept)")):
        if not any(k[0] == mode for k in get):
            continue
        add(f"{name}: linearize (CPU s/iter)", mode, lambda r: f"{r['blocks_s'].get('linearize', 0):.2f}")
        add(f"{name}: G_j (CPU s/iter)", mode, lambda r: f"{r['blocks_s']['G']:.2f}")
        add(f"{name}: K_j + KᵀK (CPU s/iter)", mode, lambda r: f"{r['blocks_s']['K'] + r['blocks_s']['KtK']:.2f}")
        add(f"{name}: T11, T21, T22 (CPU s/iter)", mode, lambda r: f"{r['blocks_s']['T11']:.3f}")
        add(f"{name}: total (CPU s/iter)", mode, lambda r: f"{r['cpu_per_iter_s']:.2f}")
        add(f"{name}: total (wall s/iter)", mode, lambda r: f"{r['time_per_iter_s']:.2f}")
        add(f"{name}: iterations", mode, lambda r: str(r["iterations"]))
        add(f"{name}: peak memory (MB)", mode, lambda r: f"{r['peak_rss_bytes'] / 1e6:.0f}")
    add("BLS: linearize (CPU s/iter)", "bls", lambda r: f"{r['blocks_s'].get('linearize', 0):.2f}")
    add("BLS: factor (CPU s/iter)", "bls", lambda r: f"{r['blocks_s'].get('factor', 0):.2f}")
    add("BLS: total (CPU s/iter)", "bls", lambda r: f"{r['cpu_per_iter_s']:.2f}")
    add("BLS: total (wall s/iter)", "bls", lambda r: f"{r['time_per_iter_s']:.2f}")
    add("BLS: iterations", "bls", lambda r: str(r["iterations"]))
    add("BLS: peak memory (MB)", "bls", lambda r: f"{r['peak_rss_bytes'] / 1e6:.0f}")
    for mode, name in (("cm", "one G_j"), ("cm-keep", "all G_j")):
        if any(k[0] == mode for k in get):
            ratio(f"CM ({name}) / BLS CPU time per iteration", mode, "bls", "cpu_per_iter_s")
            ratio(f"CM ({name}) / BLS peak memory", mode, "bls", "peak_rss_bytes")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--source", choices=["synth", "sim"], default="sim")
    p.add_argument("--duration", type=float, default=360.0, help="--source sim: seconds simulated")
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--kf", type=int, default=400, help="--source synth: keyframes per agent")
    p.add_argument("--landmarks", type=int, default=24000, help="--source synth")
    p.add_argument("--radius", type=float, default=15.0, help="--source synth")
    p.add_argument("--center-dist", type=float, default=12.0, help="--source synth")
    p.add_argument("--grids", nargs="*", default=["8", "4", "1"])
    p.add_argument("--methods", nargs="*", default=["cm", "cm-keep", "bls"])
    p.add_argument("--factor", choices=["auto", "schur", "sparse"], default="auto",
                   help="G_j of the single maps and CM (zenvio.hub.solver.bls.GaussNewtonOptions.factor; default auto)")
    p.add_argument("--bls-ordering", default=None, choices=list(ORDERINGS),
                   help="the merged BLS's CHOLMOD ordering (default: as CM's, METIS; 'default' = CHOLMOD's rule)")
    p.add_argument("--cache", default=None, help="directory keeping the prepared problem")
    p.add_argument("--rebuild", action="store_true", help="ignore a cached problem")
    p.add_argument("--out", default=None, help="markdown file for the table (and .json beside it)")
    args = p.parse_args(argv)
    with threadpool_limits(1):
        rep = run(args)
    comps = sorted({r["component"] for r in rep["solves"]})
    parts = []
    for ci in comps:
        agents = next(r["agents"] for r in rep["solves"] if r["component"] == ci)
        parts.append(f"Component {ci} (agents {agents}):\n\n" + table(rep, ci))
    md = "\n\n".join(parts)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(rep, indent=1, default=float))
        cmd = ".venv/bin/python -m bench.merge_building " + " ".join(argv if argv is not None else sys.argv[1:])
        pr = rep["problem"]
        init = rep["initialization"]

        bls_ord = {None: "METIS, as CM (its fastest: bench/results/factor_profile_synth1500_merged.md)",
                   "default": "CHOLMOD's own rule (AMD unless its fill is extreme: a stock CHOLMOD BLS)"}.get(
            args.bls_ordering, args.bls_ordering)
        head = (f"# Merge benchmark ({pr['source']}: {pr['agents']} agents, keyframes {pr['keyframes_per_agent']}, "
                f"paths {', '.join(f'{x:.0f}' for x in pr['path_length_m'])} m)\n\n"
                f"Command: `OMP_NUM_THREADS=1 {cmd}`\n\n"
                f"Features per agent {pr['features']}, observations {pr['observations']}, "
                f"{pr['matches']} candidate matches, {init['matches_kept']} kept by RANSAC; components "
                f"{init['components']}; generate {pr['generate_s']:.0f} s, single maps + initialization "
                f"{pr['prepare_s']:.0f} s. Load average at the end: {os.getloadavg()[0]:.1f} on 2 cores "
                f"(shared machine: compare CPU times).\n\n"
                "CM: zenvio.hub.solver.cm.solve_cm, the first iteration on the single-map factors (§V-C4: written to "
                "files before the solve process starts, each read back when its agent comes), then G_j "
                "per agent the cheaper (measured cost of factoring + its "
                "constraint rows' solves: zenvio.hub.solver.bls.FactorChooser) of the Schur factor (points first, then "
                "the pose system) and one factor of the whole H_j; CHOLMOD METIS ordering, its own "
                "supernodal/simplicial choice (supernodal converted to simplicial for the solves); "
                "KᵀK = Σ A_j H_j⁻¹ A_jᵀ in column blocks by triangular solves on the constraints' etree "
                "reach (zenvio.hub.solver.reach_solve; K_j never stored). \"One G_j "
                "alive\" (the default): each agent's factor spilled whole to a temporary file until the "
                "second back-substitution and its K_jᵀK_j written to one as computed, then KᵀK (packed, "
                "RFP) summed from those files, so that KᵀK is never in memory with a factorization; "
                "\"all G_j kept\": factors in "
                "memory, KᵀK dense. BLS: one CHOLMOD factor of the merged Hessian, CHOLMOD's mode "
                f"choice (supernodal), ordering {bls_ord}. Both assemble H from chunks of rows. Same constraints, same "
                "convergence test. Memory: RSS peak of a fresh process per solve above its baseline "
                "after loading the problem (and the BLAS/CHOLMOD runtime).\n\n")
        out.write_text(head + md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
