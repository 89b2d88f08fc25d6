"""`zenvio hub` as a real process beside real agent processes on loopback (multicast off,
free ports): SIGKILL + restart loses no window and no keyframe (counted by id; keyframes
from an agent that serves keyframe history), consolidation resumes, agents run
throughout; a stalled consolidation never delays history queries or ingest."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.integration.procs import read_events, stop_process_groups, wait_for
from zenvio.hub.service.history_queries import query_hub
from zenvio.hub.service.store import HistoryStore, expand_id_runs
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def spawn_agent(tmp: Path, aid: str, fleet: str, port: int, connect: list[int], seconds: float,
                keyframe_history: bool = False) -> subprocess.Popen:
    # keyframe_history=False plays an agent that does not serve keyframe history (older
    # builds, or --no-keyframe-history): the hub must say so rather than miscount.
    entry = ["-m", "zenvio.agent.node_cli"] + ([] if keyframe_history else ["--no-keyframe-history"])
    cmd = [PY, *entry, "--synthetic", str(seconds), "--id", aid, "--fleet", fleet,
           "--listen", loopback_endpoint(port), "--window-s", "0.5", "--keyframe-hz", "2", "--speed", "1",
           "--stay", "--events", str(tmp / f"agent{aid}.jsonl"), "--report", str(tmp / f"agent{aid}.json")]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=open(tmp / f"agent{aid}.stderr", "ab"), start_new_session=True)


def spawn_hub(tmp: Path, fleet: str, port: int, connect: list[int], *extra: str) -> subprocess.Popen:
    cmd = [PY, "-m", "zenvio.hub.service.cli", "--fleet", fleet, "--data-dir", str(tmp / "hubdata"), "--listen",
           loopback_endpoint(port), "--events", str(tmp / "hub.jsonl"), "--report", str(tmp / "hub.json"), *extra]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=open(tmp / "hub.stderr", "ab"), start_new_session=True)


stop = stop_process_groups


def agent_window_ids(session, fleet: str, aid: str) -> set[int]:
    """What the agent itself holds (its history queryable): the truth to count against."""

    req = messages.HistoryRequest("test", 1, -1e6, 1e9, aid)
    replies = session.get(keys.agent_history_key(fleet, aid), payload=codec.encode(req),
                          encoding=encoding_for("HistoryRequest"), consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=5.0)
    return {codec.decode("HistoryWindow", r.ok.payload.to_bytes()).window_id for r in replies if r.ok is not None}


def agent_keyframe_ids(session, fleet: str, aid: str) -> set[int]:
    """The keyframe ids an agent that serves keyframe history says it published."""

    req = messages.HistoryRequest("test", 2, -1e6, 1e9, aid)
    replies = session.get(keys.agent_history_key(fleet, aid) + "?kind=keyframe", payload=codec.encode(req),
                          encoding=encoding_for("HistoryRequest"), consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=5.0)
    return {codec.decode("Keyframe", r.ok.payload.to_bytes()).frame_id for r in replies if r.ok is not None}


@pytest.mark.timeout(120)
def test_hub_sigkill_restart_loses_no_window_and_consolidation_resumes(tmp_path):
    fleet = f"hk{os.getpid()}"
    pa, pb, ph, ph2, po = (free_tcp_port() for _ in range(5))
    agents = {"0": spawn_agent(tmp_path, "0", fleet, pa, [], 14.0),
              "1": spawn_agent(tmp_path, "1", fleet, pb, [pa], 14.0, keyframe_history=True)}
    hub_args = ["--consolidation-period", "0.7", "--recovery-interval", "2"]
    hub = spawn_hub(tmp_path, fleet, ph, [pa, pb], *hub_args)
    merges: list[tuple[float, messages.MergeResult]] = []
    lock = threading.Lock()

    def on_merge(sample):
        msg = codec.decode("MergeResult", sample.payload.to_bytes())
        with lock:
            merges.append((time.time(), msg))

    session = zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(po)], connect=[
        loopback_endpoint(pa), loopback_endpoint(pb)])))
    sub = session.declare_subscriber(keys.hub_key(fleet, "merge"), on_merge)
    db = tmp_path / "hubdata" / "history.sqlite"
    procs = [*agents.values(), hub]
    try:
        def stored(kind="window"):
            if not db.exists():
                return {}
            with HistoryStore(db) as s:
                return {a: s.ids(kind, int(a)) for a in agents}

        wait_for(lambda: all(len(v) >= 4 for v in stored().values()) and len(stored()) == 2, 30, "windows stored")
        wait_for(lambda: merges, 10, "a first MergeResult")
        # SIGKILL the hub mid-run: the agents keep publishing while it is down.
        os.killpg(hub.pid, signal.SIGKILL)
        hub.wait()
        t_kill = time.time()
        at_kill, kf_at_kill = stored(), stored("keyframe")["1"]
        seq_before = max(m.seq for _, m in merges)
        time.sleep(2.5)
        assert all(p.poll() is None for p in agents.values()), "an agent exited while the hub was down"
        published_while_down = {a: agent_window_ids(session, fleet, a) - at_kill[a] for a in agents}
        assert all(len(v) >= 3 for v in published_while_down.values()), published_while_down
        kf_while_down = agent_keyframe_ids(session, fleet, "1") - kf_at_kill
        assert len(kf_while_down) >= 3, kf_while_down
        t_restart = time.time()
        hub = spawn_hub(tmp_path, fleet, ph2, [pa, pb], *hub_args)
        procs[-1] = hub
        # every agent finishes its source; the hub catches up with everything, counted by id
        for a in agents:
            wait_for(lambda: any(e["event"] == "source_done" for e in read_events(tmp_path / f"agent{a}.jsonl")),
                     40, f"agent {a} source done")
        truth = {a: agent_window_ids(session, fleet, a) for a in agents}
        assert all(truth[a] == set(range(len(truth[a]))) and len(truth[a]) >= 25 for a in agents), truth

        def hub_ids():
            got = {}
            for a in agents:
                got[a] = {att["record_id"] for att, _ in query_hub(session, fleet, kind="window", agent=a)}
            return got

        wait_for(lambda: hub_ids() == truth, 20, "the restarted hub holds every window id")
        kf_truth = agent_keyframe_ids(session, fleet, "1")
        # keyframes come back by recovery sweeps (every 2 s), after the windows; on a loaded CI
        # machine, with the hub's CM solve process starting beside two agents, 20 s was once too few
        wait_for(lambda: {att["record_id"] for att, _ in query_hub(session, fleet, kind="keyframe", agent="1")}
                 == kf_truth, 40, "the restarted hub holds every keyframe id of agent 1")
        wait_for(lambda: any(t > t_restart and m.seq > seq_before for t, m in merges), 15,
                 "a MergeResult after the restart")
        assert all(p.poll() is None for p in agents.values()), "an agent exited during the hub's restart"
        status = query_hub(session, fleet, kind="status")[0][0]
    finally:
        sub.undeclare()
        session.close()
        stop(procs)
    # the restarted hub says how many it recovered: at least those published while it was down
    ev = [e for e in read_events(tmp_path / "hub.jsonl") if e["event"] == "recovered" and e["wall"] > t_kill]
    for a in agents:
        n = sum(e["windows"] for e in ev if e["agent"] == a)
        assert n >= len(published_while_down[a]), (a, n, published_while_down[a])
        assert status["recovered"][a] == n
    # keyframes: every one published while the hub was down came back (by id), and the
    # status says who can be asked
    n_kf = sum(e.get("keyframes", 0) for e in ev if e["agent"] == "1")
    assert n_kf >= len(kf_while_down) and status["recovered_keyframes"]["1"] == n_kf, (n_kf, kf_while_down)
    assert status["keyframe_recovery"] == {"0": "unsupported", "1": "supported"}
    assert kf_while_down <= set(expand_id_runs(status["keyframe_id_runs"]["1"]))
    # windows stored once each, with their payloads intact
    clone_t = {}
    with HistoryStore(db) as s:
        for a in agents:
            recs = s.query("window", int(a))
            assert sorted(r.record_id for r in recs) == sorted(truth[a])
            ws = sorted((codec.decode("HistoryWindow", r.payload) for r in recs), key=lambda w: w.window_id)
            assert all(w.agent_id == a for w in ws)
            clone_t[a] = np.concatenate([w.clone_t for w in ws])
    assert [m.seq for _, m in merges] == sorted(m.seq for _, m in merges), "merge seq went backwards"
    for a, p in agents.items():
        assert p.returncode == 0, (tmp_path / f"agent{a}.stderr").read_text()[-2000:]
        rep = json.loads((tmp_path / f"agent{a}.json").read_text())
        assert rep["frames_done"] == rep["frames_total"] and not rep["interrupted"]
        # one builder, one meaning: consecutive windows hold every frame's clone exactly once
        np.testing.assert_allclose(clone_t[a], np.arange(rep["frames_total"]) / 10.0)
    assert status["rejected_total"] == 0


@pytest.mark.timeout(90)
def test_stalled_consolidation_never_blocks_history_queries_or_ingest(tmp_path):
    fleet = f"hs{os.getpid()}"
    pa, ph, po = (free_tcp_port() for _ in range(3))
    stall_s = 6.0
    agent = spawn_agent(tmp_path, "0", fleet, pa, [], 20.0)
    hub = spawn_hub(tmp_path, fleet, ph, [pa], "--consolidation-period", "0.5", "--consolidation-windows", "0",
                    "--consolidation-stall", str(stall_s))
    session = zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(po)], connect=[loopback_endpoint(pa)])))
    try:
        # This session reaches the hub through gossip: wait until its queries get there.
        wait_for(lambda: query_hub(session, fleet, kind="status", timeout_s=1.0), 30, "the hub to answer queries")
        started = wait_for(lambda: [e for e in read_events(tmp_path / "hub.jsonl") if e["event"] == "merge_started"],
                           30, "a consolidation to start")
        t_started = started[0]["wall"]
        latencies, stored, running = [], [], []
        while time.time() < t_started + stall_s - 1.5:
            t0 = time.perf_counter()
            rows = query_hub(session, fleet, kind="window", agent="0")
            latencies.append(time.perf_counter() - t0)
            status_rows = query_hub(session, fleet, kind="status")
            assert status_rows, "the hub did not answer a status query while merging"
            st = status_rows[0][0]
            stored.append(len(rows))
            running.append(st["merge_running"])
            time.sleep(0.3)
        done = [e for e in read_events(tmp_path / "hub.jsonl") if e["event"] == "merge"]
        assert agent.poll() is None and hub.poll() is None
        wait_for(lambda: [e for e in read_events(tmp_path / "hub.jsonl") if e["event"] == "merge"], 15,
                 "the stalled merge to complete")
    finally:
        session.close()
        stop([agent, hub])
    assert len(latencies) >= 5 and all(running), running
    assert not done, "the stall ended early: the test did not overlap it"
    # every query answered while the merge was running, each within a small part of the stall
    assert max(latencies) < stall_s / 6, latencies
    # ingest kept storing the agent's new windows during the stall
    assert stored[-1] >= stored[0] + 4, stored
