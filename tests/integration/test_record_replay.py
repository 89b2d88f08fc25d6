"""`zenvio record` of a live agent (sensor stream + outputs), replayed into a fresh agent."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from zenvio.protocol.keys import fleet_all_key
from zenvio.protocol.traffic import record, replay
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

REPO = Path(__file__).resolve().parents[2]


def _agent(tmp: Path, name: str, fleet: str, listen: int, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "zenvio.agent.node_cli", "--agent", "0", "--fleet", fleet, "--variant", "indp-slam",
           "--listen", loopback_endpoint(listen), "--estimates", str(tmp / f"{name}.npz"),
           "--report", str(tmp / f"{name}.json"), "--events", str(tmp / f"{name}.jsonl"), "--linger", "0", *extra]
    return subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL,
                            stderr=open(tmp / f"{name}.stderr", "wb"), start_new_session=True)


def _wait_event(tmp: Path, name: str, event: str, timeout: float = 30.0) -> None:
    path, deadline = tmp / f"{name}.jsonl", time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and any(json.loads(x)["event"] == event for x in path.read_text().splitlines() if x):
            return
        time.sleep(0.05)
    raise AssertionError(f"{name}: no {event!r} event; stderr: {(tmp / f'{name}.stderr').read_text()[-2000:]}")


@pytest.mark.timeout(180)
def test_replayed_traffic_gives_a_fresh_agent_the_live_estimate(tmp_path):
    sim_file, traffic = tmp_path / "sim.mcap", tmp_path / "traffic.mcap"
    write_recording(sim_file, simulate(load_scenario("ar_table", duration_s=4.0), 2))
    fleet = f"r{os.getpid()}"

    # Live: the agent reads the sim file, publishes its sensor stream and outputs; we record.
    rec_port = free_tcp_port()
    with zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(rec_port)]))) as rs:
        stop, ready = threading.Event(), threading.Event()
        stats = {}
        th = threading.Thread(target=lambda: stats.update(s=record(rs, [fleet_all_key(fleet)], traffic, stop, ready=ready)))
        th.start()
        ready.wait(5)
        live = _agent(tmp_path, "live", fleet, free_tcp_port(), "--input", str(sim_file), "--fast",
                      "--publish-sensors", "--connect", loopback_endpoint(rec_port))
        assert live.wait(timeout=120) == 0, (tmp_path / "live.stderr").read_text()[-3000:]
        time.sleep(0.5)
        stop.set()
        th.join(10)
    with open(traffic, "rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {f"zv/{fleet}/agent/0/sensors/{c}" for c in ("init", "imu", "camera")} | {f"zv/{fleet}/agent/0/state"} <= topics
    assert {"zenvio.v1.SensorInit", "zenvio.v1.ImuSamples", "zenvio.v1.CameraObservations",
            "zenvio.v1.StateSummary"} <= {s.name for s in summary.schemas.values()}

    # Replay: a fresh agent takes its sensors from Zenoh; we replay the recording into it.
    port = free_tcp_port()
    fresh = _agent(tmp_path, "fresh", fleet, port, "--sensors-from-zenoh", "--idle-timeout", "1.5",
                   "--wait-timeout", "60")
    try:
        _wait_event(tmp_path, "fresh", "start")
        with zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)]))) as tx:
            token = tx.liveliness().get(f"zv/{fleet}/alive/agent/0", timeout=5)
            assert any(r.ok is not None for r in token), "fresh agent not reachable"
            time.sleep(0.3)
            n = replay(tx, traffic, speed=None)
        assert n == stats["s"].messages
        assert fresh.wait(timeout=120) == 0, (tmp_path / "fresh.stderr").read_text()[-3000:]
    finally:
        if fresh.poll() is None:
            fresh.kill()
    with np.load(tmp_path / "live.npz") as a, np.load(tmp_path / "fresh.npz") as b:
        assert len(a["t"]) > 10
        for k in ("t", "q_ItoG", "p_IinG", "covariance"):
            assert np.array_equal(a[k], b[k]), f"replayed estimate differs in {k}"
    fresh_report = json.loads((tmp_path / "fresh.json").read_text())
    assert fresh_report["rejected_total"] == 0
    assert fresh_report["received"] == {}  # its own id's recorded outputs are not taken as a peer's
