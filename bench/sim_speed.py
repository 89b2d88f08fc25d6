"""How much faster than real time the simulator runs.

Real-time factor = scenario seconds / wall seconds with all agents generated (the
agents run simultaneously in reality, so 3 agents x 60 s is 60 s of real time);
agent-seconds / wall seconds is printed beside it.

    .venv/bin/python -m bench.sim_speed [--repeats N] [--out bench/results/sim_speed.md]

Generates 3 agents x 60 s at the CI-VIO Table I configuration (ar_table: 400 Hz IMU,
10 Hz camera, 25 features) and, side by side in the same run, the building and room
scenarios and the MCAP write. Single-threaded BLAS (threadpoolctl). Prints ratios; no
timed assertions.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

CASES = (
    ("ar_table (Table I: 400 Hz IMU, 10 Hz cam, 25 feats)", "ar_table", {}),
    ("ar_table, openvins landmarks", "ar_table", {"world": {"landmarks": "openvins"}}),
    ("building (occluding walls, 50 feats)", "building", {}),
    ("room (procedural loops, 50 feats)", "room", {}),
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sim_speed.md"))
    args = ap.parse_args(argv)

    rows = []
    with threadpool_limits(limits=1), tempfile.TemporaryDirectory() as tmp:
        for label, name, over in CASES:
            cfg = load_scenario(name, duration_s=args.duration, agents={"count": args.agents}, **over)
            best, best_w = float("inf"), float("inf")
            for r in range(args.repeats):
                t0 = time.perf_counter()
                res = simulate(cfg, seed=r)
                t1 = time.perf_counter()
                write_recording(Path(tmp) / "run.mcap", res)
                t2 = time.perf_counter()
                best, best_w = min(best, t1 - t0), min(best_w, t2 - t1)
            agent_s = sum(float(s.imu.t[-1] - s.imu.t[0]) for s in res.sensors)
            scen_s = max(float(s.imu.t[-1]) for s in res.sensors) - min(float(s.imu.t[0]) for s in res.sensors)
            feats = sum(len(f.track_ids) for s in res.sensors for f in s.frames) / sum(len(s.frames) for s in res.sensors)
            rows.append((label, scen_s, agent_s, best, scen_s / best, agent_s / best, best_w,
                         scen_s / (best + best_w), feats))
            print(f"{label:52s} {scen_s:4.0f} s x {len(res.sensors)} agents: simulate {best:5.2f} s = "
                  f"{scen_s / best:5.1f}x real time ({agent_s / best:5.1f}x per agent-s); + MCAP write "
                  f"{best_w:4.2f} s -> {scen_s / (best + best_w):5.1f}x; {feats:.1f} feats/frame", flush=True)
    cmd = "OMP_NUM_THREADS=1 .venv/bin/python -m bench.sim_speed " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Simulator speed",
        "",
        f"Command: `{cmd.strip()}` ({args.agents} agents x {args.duration:g} s, best of {args.repeats}, "
        f"single-threaded BLAS; 1-min load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
        "at the end: wall times grow with load, so compare rows of one run).",
        "",
        "Real-time factor = scenario seconds / wall seconds for all agents together "
        "(agent-seconds / wall seconds beside it).",
        "",
        "| scenario | scenario s | agent-s | simulate (s) | x real time | x per agent-s | MCAP write (s) "
        "| x real time incl. write | features/frame |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {a} | {b:.0f} | {c:.0f} | {d:.2f} | **{e:.1f}** | {f:.1f} | {g:.2f} | {h:.1f} | {i:.1f} |"
              for a, b, c, d, e, f, g, h, i in rows]
    lines.append("")
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
