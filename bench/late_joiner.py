"""A late joiner with the hub against the same agent hearing every peer from the start.

ar_table (150 tracked features, frames = "shared"); agents 0 and 1 move from t = 0, agent
2 starts at t = --late on the same clock, all with ``dc-full-history``:

- with the hub (real processes over Zenoh, paced at --speed x real time): the hub and
  agents 0 and 1 start; agent 2's process starts only when they are --late seconds into
  their motion (it was not listening before), so what they shared until then — and while
  it starts up — reaches it only through the hub: a descriptor query with its keyframe
  about once a second, then the matched agents' windows around the match and their
  AgentInfo (calibration), zenvio.agent.node_fusion.HubHistoryClient; from then on it also hears
  them live;
- hearing everyone (the reference): the in-process fleet, where agent 2 receives every
  share agents 0 and 1 made, from their start — at the same share rate as the Zenoh run
  (FusionOptions.share_every = camera rate / --share-hz), so that the one difference is
  where the past comes from;
- indp-slam for agent 2 alone (the floor without cooperation).

Issue #7's bound: the late joiner's ATE with the hub at most 1.25x the reference.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.late_joiner [--seeds 1] [--duration 30] [--late 15]

Writes bench/results/late_joiner.md (and .json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from tests.integration.procs import stop_process_groups, wait_for
from zenvio.agent.fusion.inprocess import run_fleet_inprocess
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.node import NodeOptions
from zenvio.agent.pipeline import run_agent
from zenvio.cli.run import parse_seeds
from zenvio.eval.metrics import ate, nees
from zenvio.protocol.recording import read_sensors
from zenvio.protocol.zenoh_config import free_tcp_port, loopback_endpoint
from zenvio.sensors import PoseEstimates
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import read_truth, write_recording

REPO = Path(__file__).resolve().parents[1]
VARIANT = "dc-full-history"
LATE_ID = 2


def _agent_cmd(rec: Path, aid: int, fleet: str, port: int, connect: list[int], work: Path, peers: int,
               speed: float, share_hz: float) -> list[str]:

    cmd = [sys.executable, "-m", "zenvio.agent.node_cli", "--input", str(rec), "--agent", str(aid), "--fleet", fleet,
           "--variant", VARIANT, "--speed", str(speed), "--listen", loopback_endpoint(port),
           "--wait-peers", str(peers), "--share-hz", str(share_hz)]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    return cmd + ["--report", str(work / f"agent_{aid}.json"), "--estimates", str(work / f"agent_{aid}.npz"),
                  "--events", str(work / f"agent_{aid}.jsonl"), "--linger", "1.0", "--exit-with-parent", str(os.getpid())]


def run_late_joiner(work: Path, seed: int = 1, duration_s: float = 30.0, late_s: float = 15.0,
                    features: int = 150, speed: float = 1.0, share_hz: float | None = None) -> dict:
    """Run the three cases of the module docstring in ``work``; returns ATE / NEES of the
    late agent per case ("hub", "ref", "indp") and its counters with the hub.
    share_hz: the agents' share rate (None: the node's default)."""

    work.mkdir(parents=True, exist_ok=True)
    rec = work / "sim.mcap"
    cfg = load_scenario("ar_table", duration_s=duration_s, camera__max_features=features,
                        agents__start_times_s=[0.0, 0.0, late_s])
    write_recording(rec, simulate(cfg, seed))
    truth = {int(t.agent_id): t for t in read_truth(rec)[0]}[LATE_ID]
    sensors = read_sensors(rec)
    late_sensors = next(s for s in sensors if int(s.agent_id) == LATE_ID)
    share_hz = NodeOptions().share_hz if share_hz is None else float(share_hz)
    share_every = max(1, round(late_sensors.calibration.camera_rate_hz / share_hz))
    with threadpool_limits(1):
        ref = next(r for r in run_fleet_inprocess(VARIANT, sensors, FusionOptions(share_every=share_every))
                   if r.agent_id == LATE_ID)
        indp = run_agent("indp-slam", late_sensors)

    fleet = f"lj{os.getpid()}s{seed}"
    ports = [free_tcp_port() for _ in range(4)]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    hub_cmd = [sys.executable, "-m", "zenvio.hub.service.cli", "--fleet", fleet, "--data-dir", str(work / "hub"),
               "--listen", loopback_endpoint(ports[0]), "--events", str(work / "hub.jsonl"),
               "--consolidation-period", "5", "--exit-with-parent", str(os.getpid())]
    log_path = work / "procs.log"
    procs = []
    with open(log_path, "wb") as log:
        spawn = lambda cmd: subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=log, start_new_session=True)
        try:
            procs.append(spawn(hub_cmd))
            wait_for(lambda: (work / "hub.jsonl").exists() and "ready" in (work / "hub.jsonl").read_text(), 30,
                  "the hub to be ready")
            early = [spawn(_agent_cmd(rec, a, fleet, ports[1 + a], ports[:1 + a], work, 1, speed, share_hz)) for a in (0, 1)]
            procs += early
            events = lambda a: (work / f"agent_{a}.jsonl").read_text() if (work / f"agent_{a}.jsonl").exists() else ""
            wait_for(lambda: all('"start"' in events(a) for a in (0, 1)), 60, "the early agents to start")
            time.sleep(late_s / speed)  # sensor time late_s of theirs: the late agent's first frame
            joiner = spawn(_agent_cmd(rec, LATE_ID, fleet, ports[3], ports[:3], work, 0, speed, share_hz))
            procs.append(joiner)
            for p in early + [joiner]:
                if p.wait(timeout=300 + duration_s / speed) != 0:
                    raise RuntimeError(f"an agent failed: {log_path.read_text()[-3000:]}")
        finally:
            stop_process_groups(procs)
    est = np.load(work / f"agent_{LATE_ID}.npz")
    joined = PoseEstimates(est["t"], est["q_ItoG"], est["p_IinG"], est["covariance"])
    judge = lambda e: {k: v for k, v in (ate(e, truth) | nees(e, truth)).items() if np.isscalar(v)}
    report = json.loads((work / f"agent_{LATE_ID}.json").read_text())
    return {"seed": seed, "duration_s": duration_s, "late_s": late_s, "features": features,
            "hub": judge(joined), "ref": judge(ref.estimates), "indp": judge(indp.estimates),
            "counters": report["counters"], "speed": speed, "share_hz": share_hz, "share_every": share_every}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="1", help="seeds, e.g. 0-2 or 1,3")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--late", type=float, default=15.0, help="start time of the late agent, s")
    p.add_argument("--features", type=int, default=150)
    p.add_argument("--speed", type=float, default=1.0, help="pacing of the Zenoh run (x real time)")
    p.add_argument("--share-hz", type=float, default=None, help="agents' share rate (default: the node's)")
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "late_joiner.md"))
    args = p.parse_args(argv)

    rows = []
    for seed in parse_seeds(args.seeds):
        with tempfile.TemporaryDirectory(prefix="late_joiner_") as tmp:
            r = run_late_joiner(Path(tmp), seed, args.duration, args.late, args.features, args.speed, args.share_hz)
        rows.append(r)
        print(f"seed {seed}: hub {r['hub']['ate_pos_m']:.4f} m, everyone {r['ref']['ate_pos_m']:.4f} m, "
              f"indp-slam {r['indp']['ate_pos_m']:.4f} m", file=sys.stderr)
    out = Path(args.out)
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.late_joiner --seeds {args.seeds} --duration {args.duration:g} "
           f"--late {args.late:g} --features {args.features} --speed {args.speed:g}"
           + (f" --share-hz {args.share_hz:g}" if args.share_hz else ""))
    lines = ["# Late joiner: history from the hub (dc-full-history)", "", f"Command: `{cmd}`", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "",
             "| seed | with hub: ATE m / deg | hearing everyone: ATE m / deg | hub / everyone | indp-slam ATE m | "
             "NEES pos (hub) | hub keyframes / window clones fetched | history features fused |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        h, f, i, c = r["hub"], r["ref"], r["indp"], r["counters"]
        lines.append(f"| {r['seed']} | {h['ate_pos_m']:.4f} / {h['ate_rot_deg']:.3f} | {f['ate_pos_m']:.4f} / "
                     f"{f['ate_rot_deg']:.3f} | {h['ate_pos_m'] / f['ate_pos_m']:.2f} | {i['ate_pos_m']:.4f} | "
                     f"{h['nees_pos']:.2f} | {c.get('hub_history_keyframes_added', 0):.0f} / "
                     f"{c.get('hub_history_window_clones_added', 0):.0f} | {c.get('history_features', 0):.0f} |")
    ratio = float(np.mean([r["hub"]["ate_pos_m"] for r in rows]) / np.mean([r["ref"]["ate_pos_m"] for r in rows]))
    lines += ["", f"Mean ATE with the hub / hearing everyone: **{ratio:.2f}** (goal <= 1.25: "
              f"{'met' if ratio <= 1.25 else 'NOT met'}). The late agent moves {args.duration - args.late:g} s; "
              f"shares at {rows[0]['share_hz']:g} Hz (in process: every {rows[0]['share_every']} frames)."]
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
