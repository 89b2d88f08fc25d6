"""`zenvio fleet`: one process per agent, clean shutdown, identity with `zenvio run`."""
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
import psutil
import pytest
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from threadpoolctl import threadpool_limits

from zenvio.agent.pipeline import run_agent
from zenvio.protocol import codec
from zenvio.protocol.recording import read_sensors
from zenvio.protocol.traffic import read_recorded, replay
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

REPO = Path(__file__).resolve().parents[2]


def _fleet_cmd(tmp: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "zenvio.cli.fleet", "--report", str(tmp / "report.json"), "--workdir",
            str(tmp / "work"), "--fleet", f"f{os.getpid()}", "-q", *extra]


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_fleet_signal_stops_every_agent_no_orphans(tmp_path, sig):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(_fleet_cmd(tmp_path, "--synthetic-agents", "3", "--synthetic", "120", "--speed", "1"),
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    parent = psutil.Process(proc.pid)
    deadline = time.monotonic() + 30
    agents = []
    while time.monotonic() < deadline:
        agents = [c for c in parent.children(recursive=True) if "zenvio.agent.node_cli" in " ".join(c.cmdline())]
        started = [p for p in (tmp_path / "work").glob("agent_*.jsonl") if '"start"' in p.read_text()]
        if len(agents) == 3 and len(started) == 3:
            break
        time.sleep(0.1)
    assert len(agents) == 3, "fleet did not start one process per agent"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err.decode()[-2000:]
    gone, alive = psutil.wait_procs(agents, timeout=5)
    for p in alive:
        p.kill()
    assert not alive, f"orphan agent processes: {[p.pid for p in alive]}"
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["fleet"]["interrupted"] is True


@pytest.mark.timeout(60)
def test_agents_stop_when_the_fleet_process_is_killed_outright(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(_fleet_cmd(tmp_path, "--synthetic-agents", "2", "--synthetic", "120", "--speed", "1"),
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    deadline = time.monotonic() + 30
    agents = []
    while time.monotonic() < deadline and len(agents) < 2:
        agents = [c for c in parent.children(recursive=True) if "zenvio.agent.node_cli" in " ".join(c.cmdline())]
        time.sleep(0.1)
    assert len(agents) == 2
    proc.kill()  # no chance to clean up
    proc.wait()
    _, alive = psutil.wait_procs(agents, timeout=10)
    for p in alive:  # do not leave them behind if the assertion fails
        p.kill()
    assert not alive, f"agents outlived a SIGKILLed fleet: {[p.pid for p in alive]}"


@pytest.mark.timeout(120)
def test_fleet_records_traffic_with_schemas_and_replay_reproduces_it(tmp_path):
    rec = tmp_path / "traffic.mcap"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run(_fleet_cmd(tmp_path, "--synthetic-agents", "2", "--synthetic", "3", "--speed", "2",
                                    "--record", str(rec)), cwd=REPO, env=env, capture_output=True, timeout=90)
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    report = json.loads((tmp_path / "report.json").read_text())
    for row in report["agents"]:
        other = str(1 - int(row["id"]))
        assert row["received"][other]["StateSummary"] > 0 and row["received"][other]["Keyframe"] > 0
        bw = row["bandwidth"]
        assert bw["sent_Bps"] > 0 and {"StateSummary", "Keyframe", "HistoryWindow"} <= set(bw["by_type"])
    with open(rec, "rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {s.name for s in summary.schemas.values()}
    assert {"zenvio.v1.StateSummary", "zenvio.v1.Keyframe", "zenvio.v1.HistoryWindow"} <= schemas
    assert all(s.encoding == "protobuf" for s in summary.schemas.values())
    topics = {c.topic for c in summary.channels.values()}
    assert {"zv/f%d/agent/0/state" % os.getpid(), "zv/f%d/agent/1/keyframe" % os.getpid()} <= topics

    # The schema in the file alone decodes the messages (what Foxglove / mcap tools do).

    sch = next(s for s in summary.schemas.values() if s.name == "zenvio.v1.StateSummary")
    fds = descriptor_pb2.FileDescriptorSet.FromString(sch.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("zenvio.v1.StateSummary"))
    recorded = list(read_recorded(rec))
    state = [d for k, s, t, d in recorded if k.endswith("/state")]
    assert state and cls.FromString(state[0]).schema_version == codec.SCHEMA_VERSION

    # Replay into a fresh session: the same payloads arrive, byte for byte, in order per key.


    port = free_tcp_port()
    with zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(port)]))) as rx, \
            zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)]))) as tx:
        got = []
        lock = threading.Lock()

        def on(sample):
            with lock:
                got.append((str(sample.key_expr), sample.payload.to_bytes()))

        sub = rx.declare_subscriber("zv/**", on)  # noqa: F841
        deadline = time.monotonic() + 10
        while not tx.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        n = replay(tx, rec, speed=None)
        deadline = time.monotonic() + 10
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.02)
    assert n == len(recorded)
    assert sorted(got) == sorted((k, d) for k, s, t, d in recorded)


@pytest.mark.timeout(200)
@pytest.mark.parametrize("variant", ["indp", "indp-slam"])
def test_fleet_trajectories_identical_to_run(tmp_path, variant):
    rec = tmp_path / "sim.mcap"
    write_recording(rec, simulate(load_scenario("ar_table", duration_s=4.0), 1))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run(_fleet_cmd(tmp_path, "--input", str(rec), "--variant", variant, "--fast"),
                         cwd=REPO, env=env, capture_output=True, timeout=180)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    for sensors in read_sensors(rec):
        # Same BLAS threading as the agent processes (OMP_NUM_THREADS=1): bit-identical sums.
        with threadpool_limits(1):
            ref = run_agent(variant, sensors).estimates
        with np.load(tmp_path / "work" / f"agent_{sensors.agent_id}.npz") as z:
            assert np.array_equal(z["t"], ref.t)
            assert np.array_equal(z["q_ItoG"], ref.q_ItoG) and np.array_equal(z["p_IinG"], ref.p_IinG)
            assert np.array_equal(z["covariance"], ref.covariance)
    report = json.loads((tmp_path / "report.json").read_text())
    assert len(report["agents"]) == len(read_sensors(rec))
    assert all(a["bandwidth"]["sent_Bps"] > 0 for a in report["agents"])
