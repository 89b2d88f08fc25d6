"""Real agent processes over Zenoh on loopback (multicast scouting off, free ports)."""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.integration.procs import read_events, stop_process_groups, wait_for
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable


def spawn(tmp: Path, agent_id: str, fleet: str, listen: int, connect: list[int], *extra: str) -> subprocess.Popen:
    cmd = [PY, "-m", "zenvio.agent.node_cli", "--synthetic", "120", "--id", agent_id, "--fleet", fleet,
           "--listen", loopback_endpoint(listen), "--events", str(tmp / f"{agent_id}.jsonl"),
           "--report", str(tmp / f"{agent_id}.json"), "--state-hz", "5", "--keyframe-hz", "5", *extra]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=open(tmp / f"{agent_id}.stderr", "ab"), start_new_session=True)


def events(tmp: Path, agent_id: str) -> list[dict]:
    return read_events(tmp / f"{agent_id}.jsonl")


def membership_events(tmp, who, kind, member, after=0.0):
    return [e for e in events(tmp, who) if e["event"] == kind and e.get("id") == member and e["wall"] >= after]


stop_all = stop_process_groups


@pytest.mark.timeout(90)
def test_three_agents_exchange_see_joins_and_leaves_and_survive_sigkill(tmp_path):
    fleet = f"t{os.getpid()}"
    ports = [free_tcp_port() for _ in range(4)]
    procs = {
        "a": spawn(tmp_path, "a", fleet, ports[0], []),
        "b": spawn(tmp_path, "b", fleet, ports[1], [ports[0]]),
        "c": spawn(tmp_path, "c", fleet, ports[2], [ports[0], ports[1]]),
    }
    try:
        for who in "abc":
            for other in "abc":
                if other != who:
                    wait_for(lambda: membership_events(tmp_path, who, "join", other), what=f"{who} sees {other} join")
        time.sleep(1.5)  # a few summaries at 5 Hz

        # SIGKILL c: a and b see it leave through liveliness within a second, and keep running.
        t_kill = time.time()
        os.killpg(procs["c"].pid, signal.SIGKILL)
        procs["c"].wait()
        for who in "ab":
            leave = wait_for(lambda: membership_events(tmp_path, who, "leave", "c"), timeout=5, what=f"{who} sees c leave")
            assert leave[0]["wall"] - t_kill < 1.0, f"{who} saw c leave {leave[0]['wall'] - t_kill:.3f} s after SIGKILL"
        time.sleep(0.3)
        assert procs["a"].poll() is None and procs["b"].poll() is None, "a survivor exited after a peer was killed"

        # The restarted c rejoins and is heard again.
        t_restart = time.time()
        procs["c"] = spawn(tmp_path, "c", fleet, ports[3], [ports[0], ports[1]])
        for who in "ab":
            wait_for(lambda: membership_events(tmp_path, who, "join", "c", after=t_restart), what=f"{who} sees c rejoin")
        time.sleep(1.5)

        # Clean leave of b is seen by a.
        t_term = time.time()
        os.killpg(procs["b"].pid, signal.SIGTERM)
        assert procs["b"].wait(timeout=15) == 0
        leave = wait_for(lambda: membership_events(tmp_path, "a", "leave", "b", after=t_term), timeout=5, what="a sees b leave")
        assert leave[0]["wall"] - t_term < 1.0
    finally:
        stop_all(procs.values())
    for who, p in procs.items():
        assert p.returncode == 0, f"{who} exited with {p.returncode}: {(tmp_path / f'{who}.stderr').read_text()[-2000:]}"
    reports = {w: json.loads((tmp_path / f"{w}.json").read_text()) for w in "abc"}
    # Each received the others' summaries and keyframes (c's second life counts for a and b).
    for who in "abc":
        for other in "abc":
            if other == who:
                continue
            got = reports[who]["received"].get(other, {})
            assert got.get("StateSummary", 0) >= 3 and got.get("Keyframe", 0) >= 3, (who, other, got)
    assert all(r["rejected_total"] == 0 for r in reports.values())
    by_type = reports["a"]["bandwidth"]["by_type"]
    assert by_type["StateSummary"]["sent_msgs"] > 0 and reports["a"]["bandwidth"]["received_Bps"] > 0


@pytest.mark.timeout(60)
def test_bad_payloads_are_refused_counted_logged_once_and_history_is_served(tmp_path):
    fleet = f"g{os.getpid()}"
    port, my_port = free_tcp_port(), free_tcp_port()
    proc = spawn(tmp_path, "a", fleet, port, [], "--window-s", "0.5")
    try:
        conf = build_config(ZenohOptions(listen=[loopback_endpoint(my_port)], connect=[loopback_endpoint(port)]))
        with zenoh.open(conf) as s:
            token = s.liveliness().declare_token(keys.alive_key(fleet, "agent", "evil"))  # noqa: F841 (kept alive)
            wait_for(lambda: membership_events(tmp_path, "a", "join", "evil"), what="a sees the test peer")
            time.sleep(0.3)
            good = codec.encode(messages.StateSummary("evil", 0, 1.0, np.r_[0, 0, 0, 1.0, np.zeros(12)], np.zeros(0),
                                                   np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, np.int64),
                                                   np.zeros((0, 3)), np.eye(15)))
            # A well-formed payload from a future schema version (valid CRC).
            body = codec.decode("StateSummary", good)
            m = codec._enc_StateSummary(body)
            m.schema_version = codec.SCHEMA_VERSION + 1
            raw = m.SerializeToString()
            wrong_version = raw + codec._CRC_TAG + struct.pack("<I", zlib.crc32(raw))
            bad = [b"", b"\x00garbage" * 10, good[: len(good) // 2], wrong_version, b"\x08" * (3 * 1024 * 1024)]
            key = keys.agent_key(fleet, "evil", "state")
            for _ in range(5):
                for payload in bad:
                    s.put(key, payload)
            s.put(keys.agent_key(fleet, "evil", "keyframe"), b"nonsense")
            s.put(key, good)
            time.sleep(1.0)
            # History served by the queryable: windows and feature history of given tracks.
            req = messages.HistoryRequest("evil", 1, 0.0, 1e9)
            windows = [codec.decode("HistoryWindow", r.ok.payload.to_bytes())
                       for r in s.get(keys.agent_history_key(fleet, "a"), payload=codec.encode(req),
                                      encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("zenvio.v1.HistoryRequest"),
                                      timeout=5) if r.ok is not None]
            assert windows and all(w.agent_id == "a" for w in windows)
            ends = [w.t_end for w in windows]
            assert all(w2.t_start >= w1.t_end - 1e-9 for w1, w2 in zip(windows, windows[1:])), "windows overlap"
            tracks = windows[0].obs_track_ids[:3]
            freq = messages.FeatureHistoryRequest("evil", 2, tracks, 0.0, ends[-1])
            replies = [codec.decode("FeatureHistoryResponse", r.ok.payload.to_bytes())
                       for r in s.get(keys.agent_history_key(fleet, "a"), payload=codec.encode(freq),
                                      encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(
                                          "zenvio.v1.FeatureHistoryRequest"), timeout=5) if r.ok is not None]
            assert len(replies) == 1 and replies[0].request_id == 2
            assert set(replies[0].obs_track_ids.tolist()) == set(tracks.tolist())
        assert proc.poll() is None, "the node died on bad input"
    finally:
        stop_all([proc])
    assert proc.returncode == 0
    report = json.loads((tmp_path / "a.json").read_text())
    rejected = report["rejected"]
    assert sum(v for k, v in rejected.items() if k.startswith(keys.agent_key(fleet, "evil", "state"))) == 5 * len(bad)
    reasons = {k.split("|")[1] for k in rejected}
    assert {"crc", "size", "version"} <= reasons
    assert report["received"]["evil"]["StateSummary"] == 1  # the good one got through
    log = (tmp_path / "a.stderr").read_text()
    refusal_lines = [line for line in log.splitlines() if "refused payload" in line]
    assert len(refusal_lines) == len(rejected), "each (sender, reason) is logged once"
