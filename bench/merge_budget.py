"""Memory-budget benchmark: the hub picks the finest sparsification that fits.

Every candidate grid is solved once in a fresh process (measured peak RSS above the
process's baseline and time per iteration), the cost model is calibrated from one probe
(the coarsest grid), and for budgets from tight to generous the table shows the chosen
grid, predicted against measured peak, whether the measured peak stays under the budget
and whether the next finer grid's measured peak would have broken it.

    .venv/bin/python -m bench.merge_budget [--kf 200] [--landmarks 12000] [--out FILE.md]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from threadpoolctl import threadpool_limits

from bench.merge_synth import make_problem
from zenvio.hub.batch.fresh_process import solve_in_fresh_process
from zenvio.hub.batch.merge import MergeOptions, choose_grid, component_constraints, prepare


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kf", type=int, default=200)
    p.add_argument("--landmarks", type=int, default=12000)
    p.add_argument("--center-dist", type=float, default=8.0)
    p.add_argument("--margin", type=float, default=0.03, help="safety margin on predictions")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    with threadpool_limits(1):
        maps, common, _, _ = make_problem(args.seed, n_agents=4, n_kf=args.kf, n_landmarks=args.landmarks,
                                          radius=15.0, layout="building", center_dist=args.center_dist)
        opts = MergeOptions()
        prep = prepare(maps, common, opts, progress=log)
        plan = choose_grid(prep, 0, None, options=opts, progress=log)
        cands = plan["candidates"]
        measured = {}
        for c in cands:
            if c["grid"] == "init":
                measured["init"] = {"peak_rss_bytes": 0, "time_per_iter_s": 0.0, "cpu_per_iter_s": 0.0}
                continue
            pr = [p for p in plan["_probe_stats"] if p["grid"] == c["grid"]]
            if pr:
                measured[c["grid"]] = pr[0]
                continue
            cm, kept, tau, _ = component_constraints(prep, 0, c["grid"], opts)
            measured[c["grid"]] = solve_in_fresh_process(cm, kept, tau, "cm", opts.gn, opts.cm_keep_factors)
            log(f"measured grid {c['grid']}: {measured[c['grid']]['peak_rss_bytes'] / 1e6:.0f} MB")
        # budgets from tight to generous: below every candidate, then half-way between
        # consecutive distinct memory levels (predictions > 10 % apart), then generous
        preds = sorted(c["predicted_peak_bytes"] for c in cands if c["grid"] != "init")
        levels = [preds[0]]
        for x in preds[1:]:
            if x > 1.10 * levels[-1]:
                levels.append(x)
        budgets = ([0.5 * preds[0]] + [0.5 * (a + b) for a, b in zip(levels[:-1], levels[1:])]
                   + [1.5 * preds[-1]])
        rows = []
        for B in budgets:
            b = choose_grid(prep, 0, B, options=opts, probe=plan["_probe_stats"], margin=args.margin)
            grids = [c["grid"] for c in b["candidates"]]
            i = grids.index(b["chosen"])
            meas = measured[b["chosen"]]["peak_rss_bytes"]
            finer_meas = [measured[g]["peak_rss_bytes"] for g in grids[:i]]
            rows.append({
                "budget_bytes": B, "chosen": b["chosen"], "constraint_dim": b["candidates"][i]["constraint_dim"],
                "predicted_peak_bytes": b["predicted_peak_bytes"], "measured_peak_bytes": meas,
                "within_budget": meas <= B,
                "next_finer_measured_bytes": finer_meas[-1] if finer_meas else None,
                "finest_that_fits": (not finer_meas) or finer_meas[-1] > B,
                "prediction_error": (b["predicted_peak_bytes"] - meas) / meas if meas else None,
            })
    lines = ["| budget (MB) | chosen grid | constraint dim | predicted peak (MB) | measured peak (MB) | "
             "pred. error | under budget | next finer measured (MB) | finest that fits |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        err = "–" if r["prediction_error"] is None else f"{100 * r['prediction_error']:+.0f} %"
        nf = "–" if r["next_finer_measured_bytes"] is None else f"{r['next_finer_measured_bytes'] / 1e6:.0f}"
        lines.append(f"| {r['budget_bytes'] / 1e6:.0f} | {r['chosen']} | {r['constraint_dim']} | "
                     f"{r['predicted_peak_bytes'] / 1e6:.0f} | {r['measured_peak_bytes'] / 1e6:.0f} | {err} | "
                     f"{'yes' if r['within_budget'] else 'NO'} | {nf} | {'yes' if r['finest_that_fits'] else 'NO'} |")
    lines += ["", "Candidates (each solved once in a fresh process):", "",
              "| grid | constraint dim | predicted peak (MB) | measured peak (MB) | predicted CPU s/iter | measured CPU s/iter |",
              "|---|---|---|---|---|---|"]
    for c in cands:
        mm = measured[c["grid"]]
        lines.append(f"| {c['grid']} | {c['constraint_dim']} | {c['predicted_peak_bytes'] / 1e6:.0f} | "
                     f"{mm['peak_rss_bytes'] / 1e6:.0f} | {c['predicted_time_per_iter_s']:.2f} | "
                     f"{mm.get('cpu_per_iter_s') or mm['time_per_iter_s']:.2f} |")
    md = "\n".join(lines)
    print(md)
    if args.out:
        cmd = ".venv/bin/python -m bench.merge_budget " + " ".join(argv if argv is not None else sys.argv[1:])
        Path(args.out).write_text(f"# Memory-budget choice\n\nCommand: `OMP_NUM_THREADS=1 {cmd}`\n\n"
                                  f"Model: {json.dumps(plan['model'])}\n\n" + md + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps({"rows": rows, "plan": {
            k: v for k, v in plan.items() if k != "_probe_stats"}}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
