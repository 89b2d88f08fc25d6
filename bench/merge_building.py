"""Building-style merge benchmark: CM (exact and sparse) against the BLS baseline.

A table like the CM paper's Tables I-III: constraint dimension, common features, time
per Gauss-Newton iteration and its blocks, peak memory (RSS above baseline of a fresh
process per solve), RMSD against the exact CM and against the truth, and the CM/BLS
ratios measured side by side in the same run, single-threaded BLAS.

    .venv/bin/python -m bench.merge_building [--kf 400] [--landmarks 16000] [--out FILE.md]

The problem is bench.merge_synth's "building" layout (4 agents, two floors, neighbours
overlapping) until the simulator's `building` world is wired in; initial values are
perturbed ground truth (bench.merge_synth.perturbed_initial).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench.merge_synth import make_problem
from hub.merge import MergeOptions, prepare, run_solves


def _rz(y):
    c, s = np.cos(y), np.sin(y)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def truth_in_root(truth, comp):
    """True keyframe positions of the component's agents in the root agent's frame."""
    r = comp[0]
    out = []
    for j in comp:
        xw = truth.p[j] @ _rz(truth.yaw_w[j]).T + truth.t_w[j]
        out.append((xw - truth.t_w[r]) @ _rz(truth.yaw_w[r]))
    return np.concatenate(out)


def run(args) -> dict:
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    t0 = time.perf_counter()
    extra = {}
    if args.source == "sim":
        from bench.merge_sim import maps_from_sim, truth_positions_in_root
        from sim.scenario import load_scenario
        from sim.simulate import simulate

        cfg = load_scenario("building", duration_s=args.duration, frames="own", agents__count=args.agents)
        result = simulate(cfg, args.seed, progress=log)
        maps, common, extra = maps_from_sim(result, seed=args.seed, progress=log)
        paths = [float(np.sum(np.linalg.norm(np.diff(t.p_IinG, axis=0), axis=1))) for t in result.truth]
    else:
        maps, common, truth, _ = make_problem(
            args.seed, n_agents=args.agents, n_kf=args.kf, n_landmarks=args.landmarks,
            radius=args.radius, layout="building", center_dist=args.center_dist)
        paths = [float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) for p in truth.p]
    t_gen = time.perf_counter() - t0
    opts = MergeOptions(cm_keep_factors=args.keep_factors)
    t0 = time.perf_counter()
    prep = prepare(maps, common, opts, progress=log)
    t_prep = time.perf_counter() - t0
    if args.source == "sim":
        tp = [truth_positions_in_root(result, prep.single, c) for c in prep.init.components]
    else:
        tp = [truth_in_root(truth, c) for c in prep.init.components]
    grids = ["exact"] + [float(g) for g in args.grids] + ["init"]
    rows = run_solves(prep, grids, tuple(args.methods), opts, fresh_process=True, truth_positions=tp,
                      progress=lambda s: print(s, file=sys.stderr))
    return {
        "problem": {"source": args.source, "agents": args.agents,
                    "keyframes_per_agent": [m.n_kf for m in maps], "ingest": extra,
                    "path_length_m": paths,
                    "features": [m.n_feat for m in maps], "observations": [len(m.obs_feat) for m in maps],
                    "matches": len(common), "generate_s": t_gen, "prepare_s": t_prep},
        "initialization": prep.init.report, "solves": rows,
    }


def table(rep: dict) -> str:
    rows = rep["solves"]
    grids = []
    for r in rows:
        if r["grid"] not in grids:
            grids.append(r["grid"])
    order = ["init"] + sorted([g for g in grids if not isinstance(g, str)], reverse=True) + ["exact"]
    grids = [g for g in order if g in grids]
    get = {(r["method"], r["grid"]): r for r in rows}

    def cell(method, g, f):
        r = get.get((method, g))
        return "–" if r is None else f(r)

    def lbl(g):
        return {"init": "Initialization", "exact": "Exact"}[g] if isinstance(g, str) else f"{g:g} m grid"

    lines = ["| | " + " | ".join(lbl(g) for g in grids) + " |",
             "|---" * (len(grids) + 1) + "|"]

    def add(name, method, f):
        lines.append(f"| {name} | " + " | ".join(cell(method, g, f) for g in grids) + " |")

    add("Constraint dimension", "cm", lambda r: str(r["constraint_dim"]))
    add("Common features", "cm", lambda r: str(r["common_features"]))
    add("CM G_j (s/iter)", "cm", lambda r: f"{r['blocks_s']['G']:.2f}")
    add("CM K_j (s/iter)", "cm", lambda r: f"{r['blocks_s']['K']:.2f}")
    add("CM KᵀK (s/iter)", "cm", lambda r: f"{r['blocks_s']['KtK']:.3f}")
    add("CM T11 (s/iter)", "cm", lambda r: f"{r['blocks_s']['T11']:.3f}")
    add("CM linearize (s/iter)", "cm", lambda r: f"{r['blocks_s'].get('linearize', 0):.2f}")
    add("CM total (s/iter)", "cm", lambda r: f"{r['time_per_iter_s']:.2f}")
    add("BLS total (s/iter)", "bls", lambda r: f"{r['time_per_iter_s']:.2f}")
    add("BLS factor (s/iter)", "bls", lambda r: f"{r['blocks_s'].get('factor', 0):.2f}")
    add("CM iterations", "cm", lambda r: str(r["iterations"]))
    add("BLS iterations", "bls", lambda r: str(r["iterations"]))
    add("CM peak memory (MB)", "cm", lambda r: f"{r['peak_rss_bytes'] / 1e6:.0f}")
    add("BLS peak memory (MB)", "bls", lambda r: f"{r['peak_rss_bytes'] / 1e6:.0f}")

    def ratio(g, key):
        a, b = get.get(("cm", g)), get.get(("bls", g))
        if not a or not b or not b[key]:
            return "–"
        return f"{a[key] / b[key]:.2f}"

    lines.append("| CM/BLS time ratio | " + " | ".join(ratio(g, "time_per_iter_s") for g in grids) + " |")
    lines.append("| CM/BLS memory ratio | " + " | ".join(ratio(g, "peak_rss_bytes") for g in grids) + " |")
    add("Position RMSD vs exact (cm)", "cm",
        lambda r: "–" if r["rmsd_vs_exact_m"] is None else f"{100 * r['rmsd_vs_exact_m']:.1f}")
    add("BLS RMSD vs exact CM (cm)", "bls",
        lambda r: "–" if r["rmsd_vs_exact_m"] is None else f"{100 * r['rmsd_vs_exact_m']:.2g}")
    add("Position RMSD vs truth (cm)", "cm",
        lambda r: "–" if r["rmsd_vs_truth_m"] is None else f"{100 * r['rmsd_vs_truth_m']:.1f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--source", choices=["synth", "sim"], default="synth",
                   help="bench.merge_synth building layout, or sim.simulate's `building` world")
    p.add_argument("--duration", type=float, default=120.0, help="--source sim: seconds simulated")
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--kf", type=int, default=400)
    p.add_argument("--landmarks", type=int, default=16000)
    p.add_argument("--radius", type=float, default=15.0)
    p.add_argument("--center-dist", type=float, default=20.0)
    p.add_argument("--grids", nargs="*", default=["8", "4"])
    p.add_argument("--methods", nargs="*", default=["cm", "bls"])
    p.add_argument("--keep-factors", action="store_true", help="CM keeps every G_j (faster, more memory)")
    p.add_argument("--out", default=None, help="markdown file for the table (and .json beside it)")
    args = p.parse_args(argv)
    with threadpool_limits(1):
        rep = run(args)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).with_suffix(".json").write_text(json.dumps(rep, indent=1, default=float))
    md = table(rep)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = ".venv/bin/python -m bench.merge_building " + " ".join(argv if argv is not None else sys.argv[1:])
        pr = rep["problem"]
        head = (f"# Merge benchmark ({pr['source']}: {pr['agents']} agents, keyframes {pr['keyframes_per_agent']}, "
                f"paths {', '.join(f'{x:.0f}' for x in pr['path_length_m'])} m, {pr['matches']} candidate matches)\n\n"
                f"Command: `OMP_NUM_THREADS=1 {cmd}`\n\n"
                f"Features per agent {pr['features']}, observations {pr['observations']}; "
                f"generate {pr['generate_s']:.0f} s, single maps + initialization {pr['prepare_s']:.0f} s.\n\n")
        out.write_text(head + md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
