"""Cooperative fusion over Zenoh (`zenvio fleet`, one process per agent) against the same
fleet in one process (zenvio.agent.fusion.inprocess.run_fleet_inprocess), on ar_table.

Per seed, side by side on the same recording: indp-slam (in process, the floor), the
variant in process (its defaults: a share every frame, delivered one frame later; and,
when FusionOptions has ``share_every``, also at the Zenoh share rate), the variant over
Zenoh (clean) and over Zenoh with network impairment (default 10 % of the incoming peer
messages dropped, 200 ms delay in sensor time). ATE / NEES from eval (no alignment,
frames = "shared"); uplink per agent: bytes published per second of sensor time, one
copy per message (what a publisher puts; in process the copies to each peer are divided
out). Then the uplink per message type of the default 25-feature scenario (the budget
of issue #4 / #5: at most 100 kB/s per agent).

Pacing of the Zenoh runs: as fast as possible (`--fast`) with the fleet's lockstep
(`--max-lead`, default 0.6 s: an agent waits before a frame at t until every live peer
was heard at t - 0.6 s), and the delay is applied in sensor time (a share made at t is
handed to the filter at the first frame >= t + delay), so what the filter sees does
not depend on how fast the processes run.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.fleet_fusion [--variant dc-full-window]
        [--seeds 0-2] [--duration 20] [--features 150] [--drop 0.1] [--delay-ms 200]

Each finished (variant, seed, setting) is cached in bench/cache/fleet_fusion/*.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.fusion.inprocess import run_fleet_inprocess
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.pipeline import run_agent
from zenvio.cli.fleet import FleetOptions, run_fleet
from zenvio.cli.run import parse_seeds
from zenvio.eval.report import evaluate_agent
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

ROOT = Path(__file__).resolve().parent
CACHE = ROOT / "cache" / "fleet_fusion"
RESULTS = ROOT / "results" / "fleet_fusion.md"


def _key(**kw) -> str:
    return hashlib.sha1(json.dumps(kw, sort_keys=True).encode()).hexdigest()[:16]


def _cached(name: str, kw: dict, fn):
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{name}_{_key(**kw)}.json"
    if path.exists():
        return json.loads(path.read_text())
    out = fn()
    out["params"] = kw
    path.write_text(json.dumps(out, indent=1))
    return out


def _rows_inprocess(runs, truths, n_agents) -> dict:
    rows = []
    for run, truth in zip(runs, truths):
        row = evaluate_agent(run.estimates, truth, frame_times_s=run.frame_time_s,
                             sim_duration_s=run.sim_duration_s, wall_s=run.wall_s)
        c = run.counters
        dur = run.sim_duration_s
        by_type = {k[len("sent_bytes_"):]: v / max(n_agents - 1, 1) / dur for k, v in c.items()
                   if k.startswith("sent_bytes_")}
        rows.append({"id": run.agent_id, "ate_pos_m": row["ate_pos_m"], "ate_rot_deg": row["ate_rot_deg"],
                     "nees_pos": row["nees_pos"], "nees_ori": row["nees_ori"],
                     "path_length_m": row["path_length_m"],
                     "uplink_Bps": sum(by_type.values()) if by_type else None, "by_type": by_type,
                     "common_features": c.get("common_features", 0.0)})
    return {"agents": rows}


def _rows_fleet(report) -> dict:
    rows = []
    for r in report["agents"]:
        c = r.get("counters", {})
        rows.append({"id": r["id"], "ate_pos_m": r["ate_pos_m"], "ate_rot_deg": r["ate_rot_deg"],
                     "nees_pos": r["nees_pos"], "nees_ori": r["nees_ori"], "path_length_m": r["path_length_m"],
                     "uplink_Bps": r["bandwidth"]["sent_Bps"],
                     "by_type": {k: v["sent_Bps"] for k, v in r["bandwidth"]["by_type"].items()},
                     "common_features": c.get("common_features", 0.0),
                     "handover_lag_s": c.get("node_handover_lag_mean_s"),
                     "dropped": (r.get("impairment") or {}).get("dropped_total", 0),
                     "lockstep_wait_s": c.get("node_lockstep_wait_s", 0.0)})
    return {"agents": rows, "wall_s": report["fleet"]["wall_s"]}


def run_seed(variant: str, seed: int, duration: float, features: int, drop: float, delay_ms: float,
             share_hz: float, max_lead: float) -> dict:

    res = simulate(load_scenario("ar_table", duration_s=duration, camera__max_features=features), seed)
    sensors, truths = res.sensors, res.truth
    n = len(sensors)
    base = dict(variant=variant, seed=seed, duration=duration, features=features)
    out = {}
    with threadpool_limits(1):
        out["indp-slam"] = _cached("indp", {**base, "variant": "indp-slam"}, lambda: _rows_inprocess(
            [run_agent("indp-slam", s) for s in sensors], truths, n))
        out["in-process"] = _cached("inproc", base, lambda: _rows_inprocess(
            run_fleet_inprocess(variant, sensors, measure_bandwidth=True), truths, n))
        rate = sensors[0].calibration.camera_rate_hz
        every = max(1, int(round(rate / share_hz))) if share_hz > 0 else 1
        if "share_every" in {f.name for f in dataclasses.fields(FusionOptions)} and every > 1:
            out[f"in-process, share every {every}"] = _cached(
                "inproc_every", {**base, "every": every}, lambda: _rows_inprocess(
                    run_fleet_inprocess(variant, sensors, FusionOptions(share_every=every), measure_bandwidth=True),
                    truths, n))
    with tempfile.TemporaryDirectory(prefix="zenvio-bench-fleet-") as tmp:
        rec = Path(tmp) / "sim.mcap"
        write_recording(rec, res)

        def fleet(drop_p, delay, name):
            opts = FleetOptions(variant=variant, fleet=f"bench{seed}{name}", speed=None, quiet=True,
                                workdir=str(Path(tmp) / name), share_hz=share_hz, drop_prob=drop_p,
                                delay_ms=delay, impair_seed=seed, max_lead_s=max_lead)
            got = run_fleet(rec, opts)
            bad = {a: c for a, c in got["exit_codes"].items() if c != 0}
            if bad:
                raise RuntimeError(f"fleet {name}: agents exited with {bad}; logs in {got['workdir']}")
            return _rows_fleet(got["report"])

        z = {**base, "share_hz": share_hz, "max_lead": max_lead}
        out["Zenoh"] = _cached("zenoh", z, lambda: fleet(0.0, 0.0, "clean"))
        out[f"Zenoh, {drop:.0%} drop + {delay_ms:.0f} ms"] = _cached(
            "zenoh_imp", {**z, "drop": drop, "delay_ms": delay_ms}, lambda: fleet(drop, delay_ms, "impaired"))
    return out


def default_uplink(variant: str, seed: int, duration: float, share_hz: float, max_lead: float) -> dict:
    """The uplink per message type over Zenoh on the default scenario (25 features)."""

    def go():
        with tempfile.TemporaryDirectory(prefix="zenvio-bench-fleet-") as tmp:
            rec = Path(tmp) / "sim.mcap"
            write_recording(rec, simulate(load_scenario("ar_table", duration_s=duration), seed))
            got = run_fleet(rec, FleetOptions(variant=variant, fleet=f"bench{seed}default", speed=None, quiet=True,
                                              workdir=str(Path(tmp) / "w"), share_hz=share_hz, max_lead_s=max_lead))
            return _rows_fleet(got["report"])

    return _cached("default_uplink", dict(variant=variant, seed=seed, duration=duration, share_hz=share_hz,
                                          max_lead=max_lead), go)


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="dc-full-window", help="a cooperative variant (dc-full-history once it exists)")
    p.add_argument("--seeds", default="0-2")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--features", type=int, default=150)
    p.add_argument("--drop", type=float, default=0.1)
    p.add_argument("--delay-ms", type=float, default=200.0)
    p.add_argument("--share-hz", type=float, default=1.4)
    p.add_argument("--max-lead", type=float, default=0.6)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    t0 = time.monotonic()
    per_seed = {}
    for seed in seeds:
        per_seed[seed] = run_seed(args.variant, seed, args.duration, args.features, args.drop, args.delay_ms,
                                  args.share_hz, args.max_lead)
        print(f"seed {seed} done ({time.monotonic() - t0:.0f} s)", flush=True)
    uplink = default_uplink(args.variant, seeds[0], args.duration, args.share_hz, args.max_lead)

    settings = list(per_seed[seeds[0]])
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.fleet_fusion --variant {args.variant} --seeds {args.seeds} "
           f"--duration {args.duration:g} --features {args.features} --drop {args.drop:g} --delay-ms "
           f"{args.delay_ms:g} --share-hz {args.share_hz:g} --max-lead {args.max_lead:g}")
    lines = [f"# {args.variant} over Zenoh vs in process (ar_table, frames = shared)", "",
             f"Command: `{cmd}`", "",
             f"{len(seeds)} seeds x 3 agents, {args.duration:g} s, {args.features} tracked features per frame. "
             "ATE m / deg (no alignment), NEES raw 3-dof (consistent = 3, distributed variants sit below), "
             "uplink kB/s per agent per second of sensor time, one copy per message. Zenoh runs: "
             f"`--fast` with lockstep `--max-lead {args.max_lead:g}` s, shares at {args.share_hz:g} Hz (sensor time) "
             "of summary + keyframe + the clones new since the last share; delay applied in sensor time "
             "(see bench/fleet_fusion.py and agent/node.py). In process: a share every frame, one frame later "
             "(FusionOptions defaults). Handover lag: sensor time from a share's creation to its first use "
             "by a peer (mean). 150 features because with the default ~25 too few landmarks are shared for "
             "any two-view verification (nothing is fused, in process or over Zenoh); the uplink budget is for "
             "the default scenario (table below), at 150 features windows and keyframes are 6x larger.", "",
             "| setting | ATE m (per seed) | ATE m | ATE deg | NEES pos / ori | uplink kB/s | common features / agent | handover lag s | dropped msgs / agent |",
             "|---|---|---|---|---|---|---|---|---|"]
    summary = {}
    for s in settings:
        rows_by_seed = [per_seed[k][s]["agents"] for k in seeds]
        allrows = [r for rows in rows_by_seed for r in rows]
        per = ", ".join(f"{_mean(rows, 'ate_pos_m'):.4f}" for rows in rows_by_seed)
        up = _mean(allrows, "uplink_Bps")
        lag = _mean(allrows, "handover_lag_s")
        summary[s] = (_mean(allrows, "ate_pos_m"), _mean(allrows, "nees_pos"), _mean(allrows, "nees_ori"))
        lines.append(f"| {s} | {per} | {_mean(allrows, 'ate_pos_m'):.4f} | {_mean(allrows, 'ate_rot_deg'):.3f} | "
                     f"{summary[s][1]:.2f} / {summary[s][2]:.2f} | "
                     f"{'-' if np.isnan(up) else f'{up / 1e3:.1f}'} | "
                     f"{_mean(allrows, 'common_features'):.0f} | {'-' if np.isnan(lag) else f'{lag:.3f}'} | "
                     f"{_mean(allrows, 'dropped') if 'dropped' in allrows[0] else float('nan'):.0f} |".replace("| nan |", "| - |"))
    path = [r["path_length_m"] for r in per_seed[seeds[0]]["indp-slam"]["agents"]]
    lines += ["", f"Path length per agent, seed {seeds[0]} (m): {', '.join(f'{x:.1f}' for x in path)}", ""]
    zen, imp = settings[-2], settings[-1]
    ind, inp = summary["indp-slam"], summary["in-process"]
    lines += [f"Ratios (same run): ATE Zenoh / in-process = {summary[zen][0] / inp[0]:.2f}; "
              f"impaired / clean Zenoh = {summary[imp][0] / summary[zen][0]:.2f}; "
              f"impaired / indp-slam = {summary[imp][0] / ind[0]:.2f}. "
              f"Impaired NEES {summary[imp][1]:.2f} / {summary[imp][2]:.2f} (<= 3: "
              f"{'met' if max(summary[imp][1:]) <= 3 else 'NOT met'}); impaired ATE below indp-slam: "
              f"{'yes' if summary[imp][0] < ind[0] else 'NO'}, and at or above the clean run: "
              f"{'yes' if summary[imp][0] >= summary[zen][0] else 'no'} "
              f"({summary[imp][0]:.5f} vs {summary[zen][0]:.5f} m; per-seed spread above).", ""]
    kinds = sorted({k for r in uplink["agents"] for k in r["by_type"]})
    lines += [f"## Uplink on the default scenario (25 features, 10 Hz camera, {args.duration:g} s, seed {seeds[0]}, "
              f"{args.variant}, shares at {args.share_hz:g} Hz)", "",
              "| agent | total kB/s | " + " | ".join(kinds) + " |", "|---|---:|" + "---:|" * len(kinds)]
    for r in uplink["agents"]:
        lines.append(f"| {r['id']} | {r['uplink_Bps'] / 1e3:.1f} | " +
                     " | ".join(f"{r['by_type'].get(k, 0) / 1e3:.1f}" for k in kinds) + " |")
    worst = max(r["uplink_Bps"] for r in uplink["agents"])
    lines += ["", f"Worst agent {worst / 1e3:.1f} kB/s (budget <= 100 kB/s: {'met' if worst <= 100e3 else 'NOT met'}).",
              ""]
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    if out.suffix == ".md":
        out.parent.mkdir(parents=True, exist_ok=True)
        _write_section(out, args.variant, text)
    return 0


def _write_section(path: Path, variant: str, text: str) -> None:
    """One section per variant in the results file (a run replaces its own variant's)."""
    mark = "<!-- variant: {} -->"
    sections = {}
    if path.exists():
        for part in path.read_text(encoding="utf-8").split("<!-- variant: ")[1:]:
            name, body = part.split(" -->", 1)
            sections[name] = body.strip("\n")
    sections[variant] = text
    order = sorted(sections, key=lambda v: (v != "dc-full-window", v))
    path.write_text("\n\n".join(mark.format(v) + "\n" + sections[v] for v in order) + "\n", encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
