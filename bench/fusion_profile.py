"""Where a cooperative agent's frame time goes (issue #27): the per-frame stage profile of
dc-full-history beside indp-slam, at 25 / 50 / 150 tracked corners and 2 / 3 / 5 peers.

For each (corners, peers) cell: simulate ar_session (frames = shared, ``camera.max_features``
= corners, ``agents.count`` = peers + 1, seed 0), run indp-slam and dc-full-history on the
same sensors in this process, one after the other, with single-threaded BLAS, and pool every
agent's frames: frame time median / p95 (ms) of both, their ratio, p95 over its own median,
ATE / NEES, and dc-full-history's stage means (zenvio.agent.fusion.cooperative.PROFILE_STAGES,
the run report's ``frame_profile``). Both variants run through CooperativeFleet (indp-slam:
the same machinery without the common update). Wall time (time.perf_counter) and each
frame's thread CPU time (steadier on a shared machine): compare the ratios of one run, not
absolute figures of two. ``--ab`` adds dc-full-history with its common features one at a
time (as before issue #27) on the same sensors; ``--budgets 5,10,20`` adds it with those
``--fusion-budget-ms``; ``--scenario room`` another scenario.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_profile [--duration 15] [--corners 25,50,150]
        [--peers 2,3,5] [--ab] [--budgets 5,10,20] [--tag after] [--json bench/results/fusion_profile_after.json]

Each run's rows go to ``--json``; the markdown (bench/results/fusion_profile.md by default)
is rebuilt from every JSON given with ``--compare`` (a "before" and an "after" side by side).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench.trajectory_checksum import digest
from zenvio.agent.fusion.cooperative import PROFILE_STAGES
from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.cli.run import SeedRun, report_for
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results" / "fusion_profile.md"
VARIANTS = ("indp-slam", "dc-full-history")
SEQUENTIAL = "dc-full-history one-at-a-time"   # --ab: the common features as before issue #27


def _pooled(sr) -> dict:
    ft = 1e3 * np.concatenate([r.frame_time_s for r in sr.runs])
    out = {"median_ms": float(np.median(ft)), "p95_ms": float(np.percentile(ft, 95)), "mean_ms": float(ft.mean()),
           "frames": int(len(ft))}
    stages = {}
    for k in PROFILE_STAGES:
        v = [r.frame_profile_s[k] for r in sr.runs if k in r.frame_profile_s]
        if v:
            stages[k] = 1e3 * float(np.concatenate(v).mean())
    out["stages_ms"] = stages
    n = max(len(ft), 1)
    out["outside_frame_ms"] = {k: 1e3 * sum(r.outside_frame_s.get(k, 0.0) for r in sr.runs) / n
                               for k in ("receive", "share")}
    return out


def _cpu_timed(agent, out: list) -> None:
    """Also record each frame's thread CPU time (s) of ``agent.process_frame`` into out: on
    a shared machine CPU time does not count the other processes' turns (as
    bench.fusion_timing)."""
    process = agent.process_frame

    def timed(imu, frame):
        t0 = time.thread_time()
        try:
            return process(imu, frame)
        finally:
            out.append(time.thread_time() - t0)

    agent.process_frame = timed


def _fleet_run(res, seed: int, variant: str = "dc-full-history", batch: bool = True,
               budget_ms: float = 0.0) -> tuple[SeedRun, list]:
    """A fleet through CooperativeFleet (indp-slam too: the same machinery without the
    common update), with each frame's CPU time."""
    fleet = CooperativeFleet(variant, res.sensors, FusionOptions(budget_ms=budget_ms))
    cpu: list = []
    for agent in fleet.agents:
        agent.batch_history_features = batch
        _cpu_timed(agent, cpu)
    by_id = {t.agent_id: t for t in res.truth}
    return SeedRun(seed, fleet.run(), [by_id[s.agent_id] for s in res.sensors], res.sensors), cpu


def cell(corners: int, peers: int, duration: float, seed: int, ab: bool = False, budgets=(),
         scenario: str = "ar_session") -> dict:
    config = load_scenario(scenario, duration_s=duration, camera__max_features=corners,
                           agents__count=peers + 1)
    res = simulate(config, seed)
    row = {"corners": corners, "peers": peers, "scenario": scenario}
    for v in VARIANTS + ((SEQUENTIAL,) if ab else ()) + tuple(f"budget {b:g} ms" for b in budgets):
        if v == "indp-slam":
            sr, cpu = _fleet_run(res, seed, "indp-slam")
        elif v.startswith("budget"):
            sr, cpu = _fleet_run(res, seed, budget_ms=float(v.split()[1]))
        else:
            sr, cpu = _fleet_run(res, seed, batch=v != SEQUENTIAL)
        rep = report_for(v if v in VARIANTS else "dc-full-history", [sr])
        cpu_ms = 1e3 * np.asarray(cpu)
        row[v] = dict(_pooled(sr), ate_pos_m=rep["average"]["ate_pos_m"], nees_pos=rep["average"]["nees_pos"],
                      nees_ori=rep["average"]["nees_ori"],
                      common_features=float(sum(r.counters.get("common_features", 0.0) for r in sr.runs)),
                      digest=digest(sr.runs), cpu_median_ms=float(np.median(cpu_ms)),
                      cpu_p95_ms=float(np.percentile(cpu_ms, 95)),
                      budget={k: float(sum(r.counters.get(f"budget_{k}", 0.0) for r in sr.runs))
                              for k in ("queued", "run", "run_late", "dropped", "wait_frames")})
    a, b = row["indp-slam"], row["dc-full-history"]
    row["ratio_median"] = b["median_ms"] / a["median_ms"]
    row["p95_over_median"] = b["p95_ms"] / b["median_ms"]
    row["cpu_ratio_median"] = b["cpu_median_ms"] / a["cpu_median_ms"]
    row["cpu_p95_over_median"] = b["cpu_p95_ms"] / b["cpu_median_ms"]
    if ab:
        c = row[SEQUENTIAL]
        row["sequential_ratio_median"] = c["median_ms"] / a["median_ms"]
        row["batched_over_sequential_mean"] = b["mean_ms"] / c["mean_ms"]
        row["same_trajectories"] = bool(b["digest"] == c["digest"])
    print(f"corners {corners:3d} peers {peers}: indp-slam {a['median_ms']:.1f} / {a['p95_ms']:.1f} ms, "
          f"dc-full-history {b['median_ms']:.1f} / {b['p95_ms']:.1f} ms (x{row['ratio_median']:.2f}, "
          f"p95/med {row['p95_over_median']:.2f}; CPU x{row['cpu_ratio_median']:.2f}, p95/med "
          f"{row['cpu_p95_over_median']:.2f}), ATE {b['ate_pos_m']:.4f} m, NEES {b['nees_pos']:.2f}",
          file=sys.stderr, flush=True)
    return row


def tables(runs: dict[str, dict]) -> list[str]:
    """Markdown for {tag: {"command", "rows"}}."""
    lines = []
    for tag, run in runs.items():
        lines += ["", f"## {tag}", "", f"Command: `{run['command']}`", "",
                  "| corners | peers | indp-slam med / p95 ms | dc-full-history med / p95 ms | ratio (med) | "
                  "p95 / med | CPU: indp-slam / dc-full-history med ms | CPU ratio (med) | CPU p95 / med | "
                  "ATE m indp-slam / dc-full-history | NEES pos / ori (dc-full-history) | common features |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in run["rows"]:
            a, b = r["indp-slam"], r["dc-full-history"]
            cpu = (f"{a['cpu_median_ms']:.1f} / {b['cpu_median_ms']:.1f} | {r['cpu_ratio_median']:.2f} | "
                   f"{r['cpu_p95_over_median']:.2f}" if "cpu_ratio_median" in r else "- | - | -")
            lines.append(f"| {r['corners']} | {r['peers']} | {a['median_ms']:.1f} / {a['p95_ms']:.1f} | "
                         f"{b['median_ms']:.1f} / {b['p95_ms']:.1f} | {r['ratio_median']:.2f} | "
                         f"{r['p95_over_median']:.2f} | {cpu} | {a['ate_pos_m']:.4f} / {b['ate_pos_m']:.4f} | "
                         f"{b['nees_pos']:.2f} / {b['nees_ori']:.2f} | {b['common_features']:.0f} |")
        if any(SEQUENTIAL in r for r in run["rows"]):
            lines += ["", "Same run, same sensors: dc-full-history with its common VIO features batched (as "
                      "built) against one at a time (as before issue #27); mean frame time ratio and whether "
                      "the trajectories are bit-identical", "",
                      "| corners | peers | one at a time med / p95 ms | ratio to indp-slam (med) | batched / one at a "
                      "time (mean) | CPU: batched / one at a time (med) | same trajectories |",
                      "|---|---|---|---|---|---|---|"]
            for r in run["rows"]:
                c = r.get(SEQUENTIAL)
                if c:
                    lines.append(f"| {r['corners']} | {r['peers']} | {c['median_ms']:.1f} / {c['p95_ms']:.1f} | "
                                 f"{r['sequential_ratio_median']:.2f} | {r['batched_over_sequential_mean']:.2f} | "
                                 f"{r['dc-full-history']['cpu_median_ms'] / c['cpu_median_ms']:.2f} | "
                                 f"{'yes' if r['same_trajectories'] else 'NO'} |")
        budgeted = [(r, k) for r in run["rows"] for k in r if isinstance(k, str) and k.startswith("budget ")]
        if budgeted:
            lines += ["", "dc-full-history with --fusion-budget-ms (FusionOptions.budget_ms: the keyframe queries "
                      "deferred, oldest first, queue of 4); same run and sensors as the rows above; queries "
                      "queued / run / run late / dropped, summed over agents", "",
                      "| scenario | corners | peers | budget | med / p95 ms | ratio to indp-slam (med) | p95 / med | "
                      "CPU ratio (med) | CPU p95 / med | ATE m | NEES pos / ori | common features | "
                      "queued / run / late / dropped |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for r, k in budgeted:
                b, a = r[k], r["indp-slam"]
                q = b["budget"]
                lines.append(f"| {r.get('scenario', 'ar_session')} | {r['corners']} | {r['peers']} | "
                             f"{k.split()[1]} ms | {b['median_ms']:.1f} / {b['p95_ms']:.1f} | "
                             f"{b['median_ms'] / a['median_ms']:.2f} | {b['p95_ms'] / b['median_ms']:.2f} | "
                             f"{b['cpu_median_ms'] / a['cpu_median_ms']:.2f} | "
                             f"{b['cpu_p95_ms'] / b['cpu_median_ms']:.2f} | {b['ate_pos_m']:.4f} | "
                             f"{b['nees_pos']:.2f} / {b['nees_ori']:.2f} | "
                             f"{b['common_features']:.0f} | {q['queued']:.0f} / {q['run']:.0f} / "
                             f"{q['run_late']:.0f} / {q['dropped']:.0f} |")
        for v in (SEQUENTIAL, "dc-full-history"):
            if any(v in r for r in run["rows"]):
                lines += _stage_table(run, v, tag)
    return lines


def _stage_table(run: dict, variant: str, tag: str) -> list[str]:
    lines = []
    stages = [k for k in PROFILE_STAGES if any(k in r[variant]["stages_ms"] for r in run["rows"] if variant in r)]
    lines += ["", f"{variant}, mean ms per frame by stage ({tag}); `sum` = the stages' sum, `frame` = "
              "the mean frame time; receive / share: per frame, outside the frame time", "",
              "| corners | peers | " + " | ".join(stages) + " | sum | frame | receive | share |",
              "|---|---|" + "---|" * (len(stages) + 4)]
    for r in run["rows"]:
        if variant not in r:
            continue
        b = r[variant]
        st = b["stages_ms"]
        lines.append(f"| {r['corners']} | {r['peers']} | " + " | ".join(f"{st.get(k, 0.0):.2f}" for k in stages)
                     + f" | {sum(st.values()):.2f} | {b['mean_ms']:.2f} | {b['outside_frame_ms']['receive']:.2f} | "
                     f"{b['outside_frame_ms']['share']:.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--corners", default="25,50,150")
    ap.add_argument("--peers", default="2,3,5")
    ap.add_argument("--tag", default="after")
    ap.add_argument("--json", help="write this run's rows here")
    ap.add_argument("--compare", nargs="*", default=[], help="JSON files of earlier runs, shown before this one")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--no-run", action="store_true", help="only rebuild the markdown from --compare")
    ap.add_argument("--budgets", default="", help="also run dc-full-history with these --fusion-budget-ms, "
                    "e.g. 5,10,20")
    ap.add_argument("--scenario", default="ar_session")
    ap.add_argument("--ab", action="store_true", help="also run dc-full-history with its common features one at "
                    "a time (as before issue #27) on the same sensors, for a same-run ratio")
    args = ap.parse_args(argv)
    runs = {}
    for path in args.compare:
        got = json.loads(Path(path).read_text())
        runs[got["tag"]] = got
    if not args.no_run:
        command = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_profile --duration {args.duration:g} "
                   f"--seed {args.seed} --corners {args.corners} --peers {args.peers} --tag {args.tag}"
                   + (" --ab" if args.ab else "") + (f" --budgets {args.budgets}" if args.budgets else "")
                   + (f" --scenario {args.scenario}" if args.scenario != "ar_session" else ""))
        budgets = [float(b) for b in args.budgets.split(",") if b.strip()]
        rows = []
        with threadpool_limits(limits=1, user_api="blas"):
            for corners in (int(c) for c in args.corners.split(",")):
                for peers in (int(p) for p in args.peers.split(",")):
                    rows.append(cell(corners, peers, args.duration, args.seed, args.ab, budgets, args.scenario))
        run = {"tag": args.tag, "command": command, "rows": rows}
        runs[args.tag] = run
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(run, indent=1))
    head = ["# Per-frame stage profile of a cooperative agent (issue #27)", "",
            "ar_session (frames = shared), seed 0, every agent's frames pooled; single-threaded BLAS; wall time "
            "on a shared 2-core machine (ratios within one run are what compare)."]
    Path(args.out).write_text("\n".join(head + tables(runs)) + "\n")
    print(f"-> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
