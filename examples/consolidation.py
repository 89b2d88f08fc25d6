"""Map consolidation, the hub's batch merge: every agent's keyframes and features merged
into one map by cooperative mapping (CM), exact and sparsified, against one merged BLS,
and a sparsification picked to fit a memory budget.

Steps: simulate agents walking a two-floor building (each in its own frame); initial
keyframe states from each agent's own estimator (``indp-slam``) run on the recording;
per agent a single-map bundle adjustment; common features across agents by descriptor
matching with geometric verification; the 4-dof alignment of each pair (quartic solver in
RANSAC) and a maximum spanning tree (the "Initialization"); then per connected component
CM at ``exact`` and on a 4 m grid, the merged BLS baseline on the same constraints, and
the memory-budgeted choice (``--memory-budget``). Each solve runs in a fresh process so
its peak memory is its own. Agents without usable common features are reported as
separate components. ``zenvio merge`` is the same as a command.

    .venv/bin/python examples/consolidation.py [--agents 3] [--duration 120] [--memory-budget 200MB]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from zenvio.cli.run import limit_blas_threads
from zenvio.hub.batch.merge import MergeOptions, choose_grid, prepare, run_solves
from zenvio.hub.batch.recording_problem import problem_from_recording
from zenvio.hub.solver.budget import parse_size
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


@dataclass
class ConsolidationConfig:
    agents: int = 3
    duration_s: float = 120.0
    seed: int = 0
    grids: tuple = ("exact", 4.0, "init")
    memory_budget: str | None = "200MB"  # None: no budgeted choice


def run(config: ConsolidationConfig, workdir: Path) -> dict:
    """{"init": initialization report, "rows": solve rows, "budgets": per-component choices}."""

    show = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    scenario = load_scenario("building", duration_s=config.duration_s, frames="own", agents__count=config.agents)
    recording = workdir / "building.mcap"
    show(f"simulating {config.agents} agents x {config.duration_s:g} s in the building (seed {config.seed})")
    write_recording(recording, simulate(scenario, config.seed))
    maps, common, _ = problem_from_recording(recording, progress=show)
    opts = MergeOptions(seed=config.seed)
    prep = prepare(maps, common, opts, progress=show)
    rows = run_solves(prep, list(config.grids), ("cm", "bls"), opts, progress=show)
    budgets = []
    if config.memory_budget:
        for ci, comp in enumerate(prep.init.components):
            if len(comp) >= 2:
                b = choose_grid(prep, ci, parse_size(config.memory_budget), options=opts, progress=show)
                b.pop("_probe_stats", None)
                budgets.append(dict(b, component=ci))
    return {"init": prep.init.report, "components": prep.init.components, "rows": rows, "budgets": budgets}


def table(result: dict) -> str:
    """Per component: constraint dimension, RMSD against exact CM, time, peak memory."""
    init = result["init"]
    lines = [f"components {[[int(a) for a in c] for c in result['components']]}; "
             f"separate agents {init['separate_agents']}; degenerate pairs {init['degenerate_pairs']}"]
    head = f"{'comp':>4} {'method':<6} {'grid':>6} {'m':>6} {'RMSD vs exact cm':>16} {'s/iter':>7} {'peak MB':>8}"
    lines += [head, "-" * len(head)]
    for r in result["rows"]:
        rmsd = r["rmsd_vs_exact_m"]
        peak = r["peak_rss_bytes"]
        lines.append(f"{r['component']:>4} {r['method']:<6} {str(r['grid']):>6} {r['constraint_dim']:>6} "
                     f"{(rmsd * 100 if rmsd is not None else float('nan')):>16.2f} {r['time_per_iter_s']:>7.2f} "
                     f"{(peak / 1e6 if peak else 0):>8.0f}")
    for b in result["budgets"]:
        options = ", ".join(f"{c['grid']}: {c['predicted_peak_bytes'] / 1e6:.0f} MB" for c in b.get("candidates", [])
                            if c.get("predicted_peak_bytes") is not None)
        lines.append(f"component {b['component']}: budget {b['memory_budget_bytes'] / 1e6:.0f} MB -> grid "
                     f"{b['chosen']}, the finest whose predicted peak fits ({options})")
    return "\n".join(lines)


def main(config: ConsolidationConfig) -> int:
    # the agents' estimators run in this process: single-threaded BLAS, as in every agent
    # process (zenvio.cli.run.limit_blas_threads; $ZENVIO_BLAS_THREADS=0 lifts the limit)
    with limit_blas_threads(), tempfile.TemporaryDirectory(prefix="zenvio-consolidation-") as d:
        print(table(run(config, Path(d))))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--duration", type=float, default=120.0, help="seconds of walking per agent (default 120)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--memory-budget", default="200MB", help="budget for the automatic grid choice ('' = skip)")
    a = p.parse_args()
    sys.exit(main(ConsolidationConfig(a.agents, a.duration, a.seed, memory_budget=a.memory_budget or None)))
