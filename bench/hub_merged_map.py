"""The hub with CM consolidation on (its default) in a fleet over Zenoh (issue #21): merges
per minute, peak RSS against the memory budget, history-query latency while a CM solve runs
against while none does, and the merged map against the agents' own estimates.

One `zenvio sim` recording (ar_session, own frames), one agent process per device
(indp-slam, real time) and the hub, on loopback; a probe session asks the hub for a few
windows every 0.2 s and times each answer (client side). A query counts as "during a solve"
when it was sent while the hub's consolidation thread was inside a CM refinement (the hub's
`refine_started` / `merge` events, wall clock). Run twice: CM on (default) and
`--refine-period 0` (4-dof merges only), same recording.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.hub_merged_map --duration 45 \\
        --out bench/results/hub_merged_map.md
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.hub_faults import ENV, PY, REPO, session_to
from tests.integration.procs import stop_process_groups, wait_for
from zenvio.eval.report import merged_map_metrics
from zenvio.hub.service.history_queries import query_hub
from zenvio.protocol.zenoh_config import free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


def _spawn(cmd: list[str], log: Path):
    import subprocess

    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=open(log, "ab"),
                            start_new_session=True)


def one_run(tmp: Path, rec: Path, n_agents: int, refine: bool, budget_mb: float, fleet: str) -> dict:
    ph = free_tcp_port()
    data = tmp / "hub"
    hub = _spawn([PY, "-m", "zenvio.hub.service.cli", "--fleet", fleet, "--data-dir", str(data), "--listen",
                  loopback_endpoint(ph), "--events", str(tmp / "hub.jsonl"), "--report", str(tmp / "hub.json"),
                  "--consolidation-period", "2", "--memory-budget-mb", str(budget_mb),
                  *([] if refine else ["--refine-period", "0"])], tmp / "hub.log")
    procs = [hub]
    s = session_to(ph)
    lat: list[tuple[float, float]] = []  # (wall time sent, seconds to answer)
    stop = threading.Event()
    try:
        wait_for(lambda: query_hub(s, fleet, kind="status", timeout_s=2.0), 30, "the hub to answer")
        for k in range(n_agents):
            procs.append(_spawn([PY, "-m", "zenvio.agent.node_cli", "--input", str(rec), "--agent", str(k),
                                 "--fleet", fleet, "--connect", loopback_endpoint(ph), "--speed", "1",
                                 "--window-s", "1.0", "--report", str(tmp / f"agent_{k}.json"),
                                 "--estimates", str(tmp / f"agent_{k}.npz"), "--wait-peers", str(n_agents - 1)],
                                tmp / f"agent_{k}.log"))

        def probe():
            while not stop.is_set():
                t0 = time.time()
                try:
                    query_hub(s, fleet, kind="window", agent="0", limit=5, timeout_s=5.0)
                    lat.append((t0, time.time() - t0))
                except Exception:
                    lat.append((t0, float("nan")))
                stop.wait(0.2)

        th = threading.Thread(target=probe, daemon=True)
        t_start = time.time()
        th.start()
        for p in procs[1:]:
            p.wait(timeout=600)
        t_end = time.time()
        stop.set()
        th.join(10)
    finally:
        s.close()
        stop_process_groups([hub])
    events = [json.loads(x) for x in (tmp / "hub.jsonl").read_text().splitlines() if x.strip()]
    starts = {e["seq"]: e["wall"] for e in events if e.get("event") == "refine_started"}
    merges = [e for e in events if e.get("event") == "merge"]
    solving = [(starts[e["seq"]], e["wall"]) for e in merges if e.get("level") == "cm" and e["seq"] in starts]
    during = [d for t, d in lat if any(a <= t <= b for a, b in solving)]
    outside = [d for t, d in lat if not any(a <= t <= b for a, b in solving)]
    st = json.loads((tmp / "hub.json").read_text())
    minutes = (t_end - t_start) / 60.0
    results = {}
    for k in range(n_agents):
        est = np.load(tmp / f"agent_{k}.npz") if (tmp / f"agent_{k}.npz").is_file() else None
        if est is not None:
            from zenvio.sensors import PoseEstimates

            results[k] = {"estimates": PoseEstimates(est["t"], est["q_ItoG"], est["p_IinG"], est["covariance"])}
    mm = merged_map_metrics(rec, results, data / "merged_map") if refine else {}

    def q(x, p):
        x = [v for v in x if np.isfinite(v)]
        return float(np.percentile(x, p)) if x else None

    return {"refine": refine, "minutes": minutes, "merges": len(merges),
            "cm_merges": sum(e.get("level") == "cm" for e in merges),
            "merges_per_min": len(merges) / minutes, "cm_merges_per_min": len(solving) / minutes,
            "cm_solve_s_median": float(np.median([b - a for a, b in solving])) if solving else None,
            "peak_rss_mb": st.get("memory", {}).get("peak_rss_bytes", st.get("rss_bytes", 0)) / 1e6, "budget_mb": budget_mb,
            "queries": len(lat), "queries_during_solve": len(during),
            "query_ms_during_median": 1e3 * q(during, 50) if during else None,
            "query_ms_during_p95": 1e3 * q(during, 95) if during else None,
            "query_ms_outside_median": 1e3 * q(outside, 50) if outside else None,
            "query_ms_outside_p95": 1e3 * q(outside, 95) if outside else None,
            "failed_queries": int(sum(not np.isfinite(d) for _, d in lat)),
            "merged_map": mm}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=45.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-mb", type=float, default=768.0, help="the hub's memory budget (its default)")
    p.add_argument("--out", default=None)
    p.add_argument("--keep", default=None, metavar="DIR", help="keep the recording and the runs' folders here")
    p.add_argument("--only-cm", action="store_true", help="skip the 4-dof-only run")
    args = p.parse_args(argv)
    cfg = load_scenario("ar_session", duration_s=args.duration, frames="own")
    rows = []
    with tempfile.TemporaryDirectory(prefix="zv_hubmm_") as d:
        if args.keep:
            d = args.keep
            Path(d).mkdir(parents=True, exist_ok=True)
        rec = Path(d) / "rec.mcap"
        write_recording(rec, simulate(cfg, args.seed))
        for refine in ((True,) if args.only_cm else (True, False)):
            tmp = Path(d) / ("cm" if refine else "init")
            tmp.mkdir(exist_ok=True)
            rows.append(one_run(tmp, rec, cfg.agents.count, refine, args.budget_mb, f"hmm{int(refine)}{args.seed}"))
            print(json.dumps(rows[-1], default=float), file=sys.stderr)
    cm, init = rows if len(rows) == 2 else (rows[0], {k: None for k in rows[0]})
    fmt = lambda v, f="{:.1f}": "–" if v is None else f.format(v)  # noqa: E731
    lines = ["| | CM consolidation (default) | 4-dof only (`--refine-period 0`) |", "|---|---|---|"]
    for key, label, f in (("merges_per_min", "merges per minute", "{:.1f}"),
                          ("cm_merges_per_min", "CM-refined merges per minute", "{:.1f}"),
                          ("cm_solve_s_median", "CM refinement, median s", "{:.2f}"),
                          ("peak_rss_mb", "hub peak RSS, with its solve process (MB)", "{:.0f}"), ("budget_mb", "memory budget (MB)", "{:.0f}"),
                          ("queries", "history queries (probe)", "{:.0f}"),
                          ("queries_during_solve", "of them during a CM solve", "{:.0f}"),
                          ("query_ms_during_median", "query latency during a solve, median ms", "{:.1f}"),
                          ("query_ms_during_p95", "query latency during a solve, p95 ms", "{:.1f}"),
                          ("query_ms_outside_median", "query latency otherwise, median ms", "{:.1f}"),
                          ("query_ms_outside_p95", "query latency otherwise, p95 ms", "{:.1f}"),
                          ("failed_queries", "queries unanswered", "{:.0f}")):
        lines.append(f"| {label} | {fmt(cm[key], f)} | {fmt(init[key], f)} |")
    mm = cm["merged_map"]
    if mm:
        lines += ["", "Merged map of the last CM merge (keyframes in the root frame, no fitting) against the agents' "
                  "own estimates at the same times moved by its transforms:", "",
                  "| agent | keyframes | merged map ATE (cm) | own ATE (cm) |", "|---|---|---|---|"]
        for aid, r in sorted(mm.items()):
            lines.append(f"| {aid} | {r['keyframes']} | {100 * r['map_ate_pos_m']:.2f} | "
                         f"{100 * r.get('own_ate_pos_m', float('nan')):.2f} |")
    md = "\n".join(lines)
    print(md)
    if args.out:
        out = Path(args.out)
        out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float))
        cmd = "OMP_NUM_THREADS=1 .venv/bin/python -m bench.hub_merged_map " + " ".join(
            argv if argv is not None else sys.argv[1:])
        out.write_text(f"# The hub's CM consolidation in a fleet (ar_session, {cfg.agents.count} agents, own frames, "
                       f"{args.duration:g} s at real time, seed {args.seed})\n\nCommand: `{cmd}`\n\n"
                       "Latency: client side, a `kind=window;agent=0;limit=5` history query every 0.2 s from a "
                       "separate session; \"during a solve\": sent while the hub's consolidation thread ran a CM "
                       "refinement (its `refine_started`/`merge` events). Shared 2-core machine: compare the columns, "
                       "not the absolute times.\n\n" + md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
