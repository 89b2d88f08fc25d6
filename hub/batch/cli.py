"""`zenvio merge (FILE.mcap | DIR) [--grid init|exact|auto|METRES] [--memory-budget SIZE]
[--report FILE.json] [--out DIR]`: the hub's cooperative-mapping merge as a batch job.

--report: the solver figures (JSON). --out DIR: the merged map as files
(zenvio.hub.solver.map_files: agent_<id>.tum per agent in its component's root frame,
landmarks_<k>.ply, merge.json, merged_map.png) -- of the CM solve on the grid used (or chosen
by --grid auto); with --grid init, the single-map BLS estimates placed by the 4-dof
transforms. At least one of the two is required."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from zenvio.console import step_printer
from zenvio.hub.batch.merge import MergeOptions, choose_grid, grid_label, parse_grid, prepare, run_solves
from zenvio.hub.batch.problem_files import load_problem
from zenvio.hub.batch.recording_problem import DEFAULT_VARIANT, IngestOptions, problem_from_recording
from zenvio.hub.solver.budget import parse_size
from zenvio.hub.solver.map_files import write_merge_outputs
from zenvio.hub.solver.merged_map import single_agent_map


def cmd_merge(args: argparse.Namespace) -> int:
    if not args.report and not args.out:
        raise ValueError("zenvio merge: give --report FILE.json, --out DIR or both")
    grid = parse_grid(args.grid)
    budget = parse_size(args.memory_budget) if args.memory_budget else None
    if args.time_budget is not None and not args.time_budget > 0:
        raise ValueError("--time-budget: expected seconds > 0")
    if grid != "auto" and (budget is not None or args.time_budget is not None):
        raise ValueError("--memory-budget/--time-budget choose the grid: use them with --grid auto")
    show = step_printer("merge", quiet=getattr(args, "quiet", False))  # zenvio.console
    source = {"input": str(args.input)}
    if str(args.input).endswith(".mcap"):
        if not Path(args.input).is_file():
            raise FileNotFoundError(f"{args.input}: no such recording")
        ingest = IngestOptions(keyframe_every=args.keyframe_every)
        maps, common, pinfo = problem_from_recording(args.input, args.variant, ingest=ingest, progress=show)
        source.update(kind="recording", variant=args.variant, agents=pinfo["agents"],
                      matching=pinfo["matching"])
    else:
        maps, common = load_problem(args.input)
        pinfo = {}
        source["kind"] = "problem"
    show(f"loaded {len(maps)} agents, {len(common)} candidate common features")
    opts = MergeOptions(seed=args.seed, cm_keep_factors=args.keep_factors)
    prep = prepare(maps, common, opts, progress=show)
    init = prep.init.report
    if init["separate_agents"]:
        show(f"agents without usable common features (separate components): {init['separate_agents']}")
    for d in init["degenerate_pairs"]:
        show(f"degenerate common geometry between agents {d['agents']}: {d['reason']}")
    report = {"source": source, "initialization": init, "solves": [], "budget": None}
    methods = ("cm", "bls") if args.bls else ("cm",)
    budgets = []
    merged, products = {}, []  # products: the merged map of each component, for --out
    for ci, comp in enumerate(prep.init.components):
        if len(comp) < 2:
            products.append(single_agent_map(prep.single[comp[0]]))
            continue
        g = grid
        if grid == "auto":
            b = choose_grid(prep, ci, budget, args.time_budget, opts, progress=show)
            b.pop("_probe_stats", None)
            b["component"] = ci
            budgets.append(b)
            g = b["chosen"]
            solvable = [c for c in b.get("candidates", []) if c["grid"] != "init"]
            if g == "init" and solvable and budget is not None:
                # not even the coarsest sparsification fits: refuse (the 4-dof placement is not a merge)
                least = min(solvable, key=lambda c: c["predicted_peak_bytes"])
                need = least["predicted_peak_bytes"] * (1 + b.get("margin", 0.0))
                raise ValueError(f"--memory-budget {args.memory_budget}: too small for even the coarsest merge of "
                                 f"component {ci} (agents {[int(a) for a in comp]}: grid {least['grid']}, predicted "
                                 f"peak {least['predicted_peak_bytes'] / 1e6:.0f} MB); the smallest budget that "
                                 f"would do: {int(np.ceil(need / 1e6))}MB")
            show(f"component {ci}: chose grid {g} (predicted peak {b.get('predicted_peak_bytes', 0) / 1e6:.0f} MB)")
        grids = [g] if g in ("init", "exact") else ["exact", g] if args.vs_exact else [g]
        # this component only: its grid was chosen for it (each component solved once)
        rows = run_solves(prep, grids, methods, opts, fresh_process=not args.in_process, progress=show,
                          components=[ci], merged_maps=merged)
        products.append(merged[(ci, grid_label(g), "cm")])
        for b in budgets:
            if b["component"] == ci:
                chosen_rows = [r for r in rows if r["grid"] == b["chosen"] and r["method"] == "cm"]
                if chosen_rows:
                    b["measured_peak_bytes"] = chosen_rows[0]["peak_rss_bytes"]
                    b["measured_time_per_iter_s"] = chosen_rows[0]["time_per_iter_s"]
        report["solves"].extend(rows)
    report["budget"] = budgets or None
    if args.report:
        with open(args.report, "w") as fh:
            json.dump(report, fh, indent=1, default=float)
        show(f"report written to {args.report}")
    if args.out:
        write_merge_outputs(args.out, products, report, t0_s=int(pinfo.get("t0_ns", 0)) * 1e-9)
        show(f"merged map written to {args.out}/ ({len(products)} components: "
             f"{', '.join(str([a.agent_id for a in p.agents]) for p in products)})")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("merge", help="cooperative-mapping merge of agents' maps (batch)",
                              description=__doc__)
    p.add_argument("input", help="FILE.mcap (a `zenvio sim` recording: initial values from each agent's "
                                 "estimator run on it) or a problem directory (zenvio.hub.batch.problem_files.save_problem)")
    p.add_argument("--variant", default=DEFAULT_VARIANT,
                   help=f"estimator variant that gives the initial keyframe states (default {DEFAULT_VARIANT})")
    p.add_argument("--keyframe-every", type=int, default=IngestOptions.keyframe_every, metavar="N",
                   help=f"from a recording: every N-th camera frame is a keyframe of the single maps (default "
                        f"{IngestOptions.keyframe_every}; 2 gave a better merged map on ar_session at 2.5x the "
                        "keyframes: bench/results/merge_map_accuracy_ar_session_k2.md)")
    p.add_argument("--grid", default="exact", help="init | exact | auto | METRES (sparsification cell size)")
    p.add_argument("--memory-budget", default=None, metavar="SIZE", help="e.g. 512MB, 2GiB (with --grid auto)")
    p.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="seconds per Gauss-Newton iteration (with --grid auto)")
    p.add_argument("--bls", action="store_true", help="also solve the BLS baseline with the same constraints")
    p.add_argument("--vs-exact", action="store_true", help="also solve exact CM to report rmsd_vs_exact_m")
    p.add_argument("--keep-factors", action="store_true", help="CM keeps every G_j in memory and KᵀK dense (no temporary files; more memory)")
    p.add_argument("--in-process", action="store_true", help="no fresh process per solve (no peak memory)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report", default=None, metavar="FILE.json", help="the solver figures as JSON")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write the merged map: agent_<id>.tum, landmarks_<k>.ply, merge.json, merged_map.png")
    p.set_defaults(func=cmd_merge)
