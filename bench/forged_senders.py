"""Forged senders and a restart against two cooperative agent processes (issue #20, "Why" 1).

Two real ``zenvio agent`` processes (dc-cmsckf, the ar_table scenario, paced at real time)
fuse each other's shares over Zenoh on loopback. A test session joins the fleet and, once
agent 1's shares flow, injects forged StateSummaries — each built from a genuine one of
agent 1 with one thing changed: seq = 2^62 on agent 1's key, the same on agent 2's key
(body agent_id 1), a seq jump of 10^7, a far-future epoch, a sensor time 10^9 s away, a zero
quaternion, a std of 10^7 — then SIGKILLs agent 1 and starts it again (a new session epoch,
seq from 0), and replays one of agent 1's old-epoch summaries after the restart. Measured
in agent 0's report: each forgery refused with its reason, and agent 1's genuine shares
taken by agent 0's filter before and after the attack and after the restart (issue #20
measured 67 of 67 later genuine summaries dropped after one forged seq = 2^62, and 33 of 33
shares dropped after a restart).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.forged_senders [--duration 20] [--repeat 5]

Writes bench/results/forged_senders.md (and .json). tests/integration/test_forged_senders.py
runs the same scenario (run_attacks) and asserts on it.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import zenoh

from tests.integration.procs import read_events, stop_process_groups, wait_for
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

REPO = Path(__file__).resolve().parents[1]
VARIANT = "dc-cmsckf"


def make_recording(path: Path, seed: int = 0, duration_s: float = 20.0, features: int = 100) -> Path:
    write_recording(path, simulate(load_scenario("ar_table", duration_s=duration_s, camera__max_features=features),
                                   seed))
    return path


def agent_cmd(rec: Path, aid: int, fleet: str, port: int, connect: list[int], work: Path, tag: str,
              speed: float = 1.0) -> list[str]:
    cmd = [sys.executable, "-m", "zenvio.agent.node_cli", "--input", str(rec), "--agent", str(aid), "--fleet", fleet,
           "--variant", VARIANT, "--speed", str(speed), "--listen", loopback_endpoint(port), "--wait-peers", "1",
           "--report", str(work / f"agent_{tag}.json"), "--events", str(work / f"agent_{tag}.jsonl"),
           "--linger", "1.0", "--exit-with-parent", str(os.getpid()), "-q"]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    return cmd


def forgeries(genuine: messages.StateSummary) -> list[tuple[str, str, messages.StateSummary]]:
    """(key agent, expected reason, message): each a genuine summary of agent 1 with one change."""
    def fake(**change):
        m = codec.decode("StateSummary", codec.encode(genuine))
        for k, v in change.items():
            setattr(m, k, v)
        return m

    zero_q = genuine.imu_state.copy()
    zero_q[:4] = 0.0
    P = np.array(genuine.covariance)
    P[3, :] = P[:, 3] = 0.0
    P[3, 3] = 1e14  # a position std of 10^7 m
    return [
        ("1", "id_range", fake(seq=2**62)),                           # the attack
        ("2", "sender_mismatch", fake(seq=2**62)),                    # agent 1's body on agent 2's key
        ("1", "seq_jump", fake(seq=genuine.seq + 10**7)),
        ("1", "epoch_implausible", fake(epoch=time.time_ns() + 10 * 3600 * 10**9, seq=0)),
        ("1", "time_implausible", fake(t=genuine.t + 1e9, seq=genuine.seq + 1)),
        ("1", "bad_quaternion", fake(imu_state=zero_q, seq=genuine.seq + 1)),
        ("1", "std_range", fake(covariance=P, seq=genuine.seq + 1)),
    ]


def run_attacks(work: Path, duration_s: float = 20.0, speed: float = 1.0, repeat: int = 5, seed: int = 0,
                attack_at: float = 0.2, restart_at: float = 0.35) -> dict:
    """The scenario of the module docstring; returns the figures (see main)."""
    work.mkdir(parents=True, exist_ok=True)
    rec = make_recording(work / "sim.mcap", seed, duration_s)
    fleet = f"fs{os.getpid()}{int(time.time() * 1000) % 100000}"
    ports = [free_tcp_port() for _ in range(3)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    log = open(work / "procs.log", "ab")  # noqa: SIM115 (the children's, for the whole run)
    def spawn(cmd):
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=log, start_new_session=True)
    seen: dict[int, list] = defaultdict(list)  # epoch -> [(wall, seq, payload)] of agent 1's genuine summaries
    lock_t0 = time.monotonic()
    procs = []
    injected: dict[str, int] = defaultdict(int)
    out: dict = {}
    conf = build_config(ZenohOptions(listen=[loopback_endpoint(ports[2])],
                                     connect=[loopback_endpoint(ports[0]), loopback_endpoint(ports[1])]))
    with zenoh.open(conf) as s:
        def on_state(sample):
            try:
                m = codec.decode("StateSummary", sample.payload.to_bytes())
            except codec.ProtocolError:
                return
            seen[m.epoch].append((time.monotonic() - lock_t0, m.seq, sample.payload.to_bytes()))

        # remote origins only: the forged puts of this session are not agent 1's
        sub = s.declare_subscriber(keys.agent_key(fleet, "1", "state"), on_state,  # noqa: F841 (kept)
                                   allowed_origin=zenoh.Locality.REMOTE)
        try:
            procs.append(spawn(agent_cmd(rec, 0, fleet, ports[0], [], work, "0", speed)))
            first = spawn(agent_cmd(rec, 1, fleet, ports[1], [ports[0]], work, "1a", speed))
            procs.append(first)
            wait_for(lambda: any(seen.values()), timeout=60, what="agent 1's first summary")
            t_first = time.monotonic()
            time.sleep(max(0.0, attack_at * duration_s / speed))
            pubs = {a: s.declare_publisher(keys.agent_key(fleet, a, "state")) for a in ("1", "2")}
            wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), timeout=10,
                     what="agent 0 subscribed")
            (epoch1,) = list(seen)
            _, seq_at_attack, payload = seen[epoch1][-1]
            genuine = codec.decode("StateSummary", payload)
            attack_wall = time.monotonic() - lock_t0
            for _ in range(repeat):
                for a, reason, m in forgeries(genuine):
                    pubs[a].put(codec.encode(m))
                    injected[reason] += 1
                time.sleep(0.05)
            time.sleep(max(0.0, t_first + restart_at * duration_s / speed - time.monotonic()))
            os.killpg(first.pid, signal.SIGKILL)  # agent 1 dies ...
            first.wait()
            kill_wall = time.monotonic() - lock_t0
            time.sleep(0.5)
            second = spawn(agent_cmd(rec, 1, fleet, ports[1], [ports[0]], work, "1b", speed))  # ... and restarts
            procs.append(second)
            wait_for(lambda: len(seen) >= 2 and len(seen[max(seen)]) >= 2, timeout=60,
                     what="agent 1's summaries of its new epoch")
            for _ in range(repeat):  # its old run's late messages: an old-epoch summary replayed
                pubs["1"].put(seen[epoch1][-1][2])
                injected["stale_epoch"] += 1
                time.sleep(0.05)
            procs[0].wait(timeout=duration_s / speed * 3 + 60)  # agent 0 runs its source to the end
        finally:
            stop_process_groups(procs)
    r0 = json.loads((work / "agent_0.json").read_text())
    epoch2 = max(seen)
    counters = r0.get("counters", {})
    before = [q for (w, q, _) in seen[epoch1] if w < attack_wall]
    after = [q for (w, q, _) in seen[epoch1] if w >= attack_wall]
    out.update(
        injected=dict(injected),
        refused=r0.get("rejected_by_reason", {}),
        rejected=r0.get("rejected", {}),
        agent1_epochs=[epoch1, epoch2],
        agent0_peer_epochs=r0.get("peer_epochs", {}),
        genuine_summaries_seen={"run1_before_attack": len(before), "run1_after_attack": len(after),
                                "run2": len(seen[epoch2])},
        seq_at_attack=int(seq_at_attack), kill_wall_s=kill_wall,
        taken={"run1": counters.get("node_shares_taken_from_1_run1", 0.0),
               "run2": counters.get("node_shares_taken_from_1_run2", 0.0)},
        last_seq_taken_run1=counters.get("node_last_seq_taken_from_1_run1", -1.0),
        assembled=r0.get("shares", {}),
        fused_links_from_1=counters.get("node_fused_links_from_1", 0.0),
        ci_updates=counters.get("ci_updates", 0.0), common_features=counters.get("common_features", 0.0),
        peer_new_epochs=counters.get("peer_new_epochs", 0.0),
        frames_done=r0.get("frames_done"), frames_total=r0.get("frames_total"),
        events=len(read_events(work / "agent_0.jsonl")),
    )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="sensor seconds of the scenario")
    p.add_argument("--repeat", type=int, default=5, help="copies of each forgery")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--out", default=str(REPO / "bench" / "results" / "forged_senders.md"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = run_attacks(Path(tmp), args.duration, args.speed, args.repeat)
        wall = time.perf_counter() - t0
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.forged_senders --duration {args.duration:g} "
           f"--repeat {args.repeat} --speed {args.speed:g}")
    lines = ["# Forged senders and a restart against two cooperative agents (dc-cmsckf, over Zenoh)", "",
             (f"Command: `{cmd}` ({wall:.0f} s wall). Two agent processes on loopback, ar_table, "
              f"{args.duration:g} s of sensor time at {args.speed:g}x real time; a test session injects the forgeries "
              f"once agent 1's shares flow, then agent 1 is SIGKILLed and started again (new session epoch)."), "",
             "| forgery (reason expected) | injected | refused by agent 0 |", "|---|---:|---:|"]
    for reason, n in r["injected"].items():
        lines.append(f"| {reason} | {n} | {r['refused'].get(reason, 0)} |")
    g, t = r["genuine_summaries_seen"], r["taken"]
    lines += ["", "| agent 1's genuine shares | seen on the wire by the test session | taken by agent 0's filter |",
              "|---|---:|---:|",
              f"| run 1, before the attack | {g['run1_before_attack']} | {t['run1']:.0f} (whole run 1) |",
              (f"| run 1, after the attack | {g['run1_after_attack']} | last seq taken {r['last_seq_taken_run1']:.0f} "
               f"(seq at the attack {r['seq_at_attack']}) |"),
              f"| run 2 (after the restart, new epoch) | {g['run2']} | {t['run2']:.0f} |", "",
              (f"Agent 0: {r['ci_updates']:.0f} CI updates, {r['fused_links_from_1']:.0f} fused links to agent 1's "
               f"tracks, peer restarts seen {r['peer_new_epochs']:.0f}; "
               f"frames {r['frames_done']}/{r['frames_total']}."),
              ("Before this change (issue #20): one forged seq = 2^62 made agent 0 drop 67 of 67 later genuine "
               "summaries, and a restart 33 of 33 shares."), "",
              ("The test session sees fewer of run 1's summaries than agent 0 took: it connects while the agents "
               "start. The rules and bounds (zenvio.protocol.plausibility, run by the agent's node worker and the "
               "hub's ingest right after decode): body agent id = the key's; ids < 2^53; |q| within 1e-3 of 1; "
               "std <= 1e6; an epoch at most 1 h ahead of the receiver's wall clock; older epochs after a newer one "
               "refused; per (sender, epoch, kind) a seq more than 10^6 from the last accepted refused (3 consistent "
               "refused ones rebase it: a forged baseline cannot hold); sensor times within 1 h of the receiver's "
               "own latest (the hub: the other senders' median)."), "",
              ("Not stopped here: a forger who picks a plausible newer epoch for another agent retires that "
               "agent's genuine epoch; only the site's access control (who may write which key) prevents it."), ""]
    Path(args.out).write_text("\n".join(lines))
    Path(args.out).with_suffix(".json").write_text(json.dumps(r, indent=2) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
