"""The merged map against the agents' own estimates (issue #21): keyframe-trajectory ATE of
the CM merged map, of the ``init`` map (single-map BLS placed by the 4-dof transforms) and of
the agents' own estimates, all in the component's root frame, with no fitting.

Per seed: `zenvio sim`'s scenario in own frames, each agent's own estimator (indp-slam, as
`zenvio merge` runs it) gives the keyframe states, then the batch merge (single-map BLS,
4-dof + MST, CM per grid). Ground truth is mapped into the root agent's own frame from the
simulator's T_ownToWorld (the frame an agent defines at its start); "own" is the agent's
estimate at its keyframes placed by the same solve's transforms (the merged frame).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.merge_map_accuracy --scenario ar_session \\
        --duration 60 --seeds 0 1 2 --out bench/results/merge_map_accuracy_ar_session.md
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench.merge_sim import truth_positions_in_root
from zenvio.hub.batch.merge import MergeOptions, component_constraints, grid_label, parse_grid, prepare
from zenvio.hub.batch.recording_problem import (
    IngestOptions,
    build_agent_map,
    keyframe_init_from_estimator,
    robust_single_map,
)
from zenvio.hub.solver.cm import solve_cm
from zenvio.hub.solver.common_features import match_agents
from zenvio.hub.solver.problem import positions_in_root
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def one_seed(scenario: str, duration: float, seed: int, grids: list, agents: int | None, log,
             ingest: IngestOptions | None = None) -> list[dict]:
    """Rows {seed, component, agents, grid, merged_m, own_m, init_m, per_agent} of one seed."""
    kw = {"agents__count": agents} if agents else {}
    cfg = load_scenario(scenario, duration_s=duration, frames="own", **kw)
    res = simulate(cfg, seed)
    maps, own = [], []
    for s in res.sensors:
        s2, init, _ = keyframe_init_from_estimator(s, ingest=ingest)
        m, _ = robust_single_map(build_agent_map(s2, init, ingest), None, ingest)
        maps.append(m)
        own.append(init)
    common, _ = match_agents(maps)
    opts = MergeOptions(seed=seed)
    prep = prepare(maps, common, opts)
    rows = []
    for ci, comp in enumerate(prep.init.components):
        if len(comp) < 2:
            continue
        truth = truth_positions_in_root(res, prep.single, comp)
        off = np.cumsum([0] + [prep.single[a].n_kf for a in comp])
        init_pos = None
        for g in ["init"] + grids:
            cmaps, kept, tau, _ = component_constraints(prep, ci, g, opts)
            if g == "init":
                tt, pos, it = tau, positions_in_root(cmaps, tau), 0
                init_pos = pos
            else:
                om, tt, info, _ = solve_cm(cmaps, kept, tau, None, opts.gn, keep_factors=False)
                pos, it = positions_in_root(om, tt), info.iterations
            own_pos = np.concatenate([tt.to_root(k, own[a].p_IinG) for k, a in enumerate(comp)])
            per = [{"agent": int(a), "merged_m": _rms(pos[off[k]:off[k + 1]], truth[off[k]:off[k + 1]]),
                    "own_m": _rms(own_pos[off[k]:off[k + 1]], truth[off[k]:off[k + 1]])} for k, a in enumerate(comp)]
            rows.append({"seed": seed, "component": ci, "agents": [int(a) for a in comp], "grid": grid_label(g),
                         "constraint_dim": 3 * len(kept), "iterations": it,
                         "merged_m": _rms(pos, truth), "own_m": _rms(own_pos, truth),
                         "init_m": _rms(init_pos, truth), "per_agent": per})
            log(f"seed {seed} component {comp} grid {g}: merged {rows[-1]['merged_m']:.4f} m, "
                f"own {rows[-1]['own_m']:.4f} m, init {rows[-1]['init_m']:.4f} m")
    return rows


def table(rows: list[dict]) -> str:
    grids = list(dict.fromkeys(r["grid"] for r in rows))
    lines = ["| grid | components (seeds) | merged ATE (cm) | own ATE (cm) | init ATE (cm) | merged / own | "
             "merged / init | worst merged / own | worst merged / init |", "|---|---|---|---|---|---|---|---|---|"]
    for g in grids:
        rs = [r for r in rows if r["grid"] == g]
        mo = [r["merged_m"] / r["own_m"] for r in rs]
        mi = [r["merged_m"] / r["init_m"] for r in rs]
        lines.append(f"| {g} | {len(rs)} | {100 * np.mean([r['merged_m'] for r in rs]):.2f} | "
                     f"{100 * np.mean([r['own_m'] for r in rs]):.2f} | {100 * np.mean([r['init_m'] for r in rs]):.2f} | "
                     f"{np.mean(mo):.2f} | {np.mean(mi):.2f} | {max(mo):.2f} | {max(mi):.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="ar_session")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--agents", type=int, default=None, help="agents (default: the scenario's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--grids", nargs="+", default=["exact", "1", "4"])
    p.add_argument("--keyframe-every", type=int, default=IngestOptions.keyframe_every,
                   help="every n-th camera frame is a keyframe of the single maps (IngestOptions)")
    p.add_argument("--out", default=None, help="markdown file (and .json beside it)")
    args = p.parse_args(argv)
    grids = [parse_grid(g) for g in args.grids]
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    rows = []
    with threadpool_limits(1):
        for s in args.seeds:
            rows += one_seed(args.scenario, args.duration, s, grids, args.agents, log,
                             IngestOptions(keyframe_every=args.keyframe_every))
    md = table(rows)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1, default=float))
        cmd = "OMP_NUM_THREADS=1 .venv/bin/python -m bench.merge_map_accuracy " + " ".join(
            argv if argv is not None else sys.argv[1:])
        out.write_text(
            f"# Merged map against the agents' own estimates ({args.scenario}, own frames, "
            f"{args.duration:g} s, seeds {args.seeds}, keyframe every {args.keyframe_every} frames)\n\nCommand: `{cmd}` ({time.perf_counter() - t0:.0f} s)\n\n"
            "Keyframe-trajectory ATE (RMS position error over every keyframe of the component's agents), "
            "all in the component's root frame with no fitting: ground truth mapped into the root agent's "
            "own frame; *merged*: the CM solve's keyframes (the `init` row: single-map BLS placed by the "
            "4-dof + MST initialization); *own*: each agent's indp-slam estimate at its keyframes placed by "
            "the same solve's transforms; *init*: the `init` map. Means over components and seeds; "
            "*worst*: the largest ratio of any component.\n\n" + md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
