"""`zenvio demo --rerun ...`: the live view (zenvio.demo.LiveFleetView) turns fleet traffic
over Zenoh into a rerun recording while the fleet runs -- per-agent poses, keyframes and
merge events -- saved to a .rrd (mode save) or served over gRPC to a viewer that
connects late (mode serve; here rerun's own CLI as a headless client)."""
from __future__ import annotations

import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from tests.integration.procs import wait_for
from zenvio.cli.demo import LiveFleetView, attach_live_view
from zenvio.cli.fleet import FleetOptions, run_fleet
from zenvio.eval.rerun_log import RunVisualizer, count_rows, read_column
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port


def _state(aid: str, seq: int, t: float, p) -> messages.StateSummary:
    return messages.StateSummary(aid, seq, t, np.r_[0, 0, 0, 1.0, p, np.zeros(9)], np.zeros(0), np.zeros((0, 4)),
                              np.zeros((0, 3)), np.arange(3), np.eye(3) + float(seq), np.eye(24) * 1e-4)


@pytest.mark.timeout(60)
def test_live_view_logs_poses_keyframes_and_merges_into_the_rrd(tmp_path):
    fleet = f"lv{free_tcp_port()}"
    live = LiveFleetView(RunVisualizer("t", "save", tmp_path / "live.rrd"), fleet)
    session = zenoh.open(build_config(ZenohOptions(connect=[live.endpoint])))
    try:
        pubs = {(a, topic): session.declare_publisher(keys.agent_key(fleet, a, topic), encoding=encoding_for(kind))
                for a in ("0", "1") for topic, kind in (("state", "StateSummary"), ("keyframe", "Keyframe"))}
        pubs["merge"] = session.declare_publisher(keys.hub_key(fleet, "merge"))
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "the view's subscribers")
        for k in range(10):
            for a in ("0", "1"):
                pubs[(a, "state")].put(codec.encode(_state(a, k, 0.5 * k, [0.1 * k, int(a), 0.0])))
        for k in range(3):
            kf = messages.Keyframe("1", 5 * k, 0.5 * k, np.array([0, 0, 0, 1.0]), np.array([k, 1.0, 0]), np.eye(6),
                                np.arange(4), np.zeros((4, 2)), np.zeros((4, 32), np.uint8))
            pubs[("1", "keyframe")].put(codec.encode(kf))
        wait_for(lambda: live.counts["StateSummary"] == 20 and live.counts["Keyframe"] == 3, 10,
                 f"the states and keyframes logged (got {live.counts})")
        q = Rotation.from_euler("z", 0.7).as_quat()
        merge = messages.MergeResult("hub", 1, time.time(), "0", [
            messages.AgentTransform("0", np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros((6, 6))),
            messages.AgentTransform("1", q, np.array([2.0, -1.0, 0.5]), np.eye(6) * 1e-3)], common_features=42)
        pubs["merge"].put(codec.encode(merge))
        wait_for(lambda: live.counts == {"StateSummary": 20, "Keyframe": 3, "MergeResult": 1}, 10,
                 f"everything logged (got {live.counts})")
        # after the run: the fleet's estimate files, whole trajectories in the agents' frames
        n = 7
        np.savez(tmp_path / "agent_1.npz", t=np.arange(n) * 0.5, q_ItoG=np.tile([0, 0, 0, 1.0], (n, 1)),
                 p_IinG=np.zeros((n, 3)), covariance=np.tile(np.eye(6) * 1e-3, (n, 1, 1)),
                 frame_time_s=np.zeros(n), wall_s=1.0, sim_duration_s=3.0)
        assert live.log_estimates(tmp_path) == 1
    finally:
        session.close()
        live.close()
    rows = count_rows(tmp_path / "live.rrd")
    assert rows["world/agent/0/pose/body"] == rows["world/agent/1/pose/body"] == 10
    assert rows["world/agent/1/keyframes"] == 3 and rows["events/merge"] == 1
    assert rows["world/agent/0/slam"] == 10  # the summaries' SLAM points, per state
    assert rows["world/agent/1/estimate/body"] == 7 and rows["world/agent/1/estimate/cov"] == 7
    _, p = read_column(tmp_path / "live.rrd", "world/agent/1/pose/body", "Transform3D:translation")
    assert np.allclose(p[-1], [0.9, 1.0, 0.0])
    # the merge placed agent 1's frame in the root's (the viewer world), at the newest sim time
    t, tr = read_column(tmp_path / "live.rrd", "world/agent/1", "Transform3D:translation")
    assert np.allclose(tr[-1], [2.0, -1.0, 0.5]) and np.isclose(t[-1], 4.5)
    assert live.merges == [{"seq": 1, "t": 4.5, "merged": [0, 1]}] and live.skipped == 0


def _rerun_client(url: str, save: Path, home: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("rerun")
    return subprocess.Popen([str(exe), url, "--port", str(free_tcp_port()), "--save", str(save)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={"RERUN_ANALYTICS": "0", "PATH": "/usr/bin:/bin", "HOME": str(home)})


@pytest.mark.timeout(120)
def test_live_view_serves_a_running_fleet_with_hub_to_a_late_viewer(tmp_path):
    """The demo's wiring (attach_live_view) on a real fleet: 2 agent processes and the hub
    connect to the view; it serves gRPC; a headless rerun client that connects after the
    fleet ended still receives every pose, and the tee'd .rrd holds the same."""

    viz = RunVisualizer("t", "serve", tmp_path / "fleet.rrd", port=free_tcp_port())
    live = LiveFleetView(viz, f"ls{free_tcp_port()}")
    options = FleetOptions(fleet=live.fleet, hub=True, workdir=str(tmp_path / "work"), quiet=True, synthetic_s=5.0,
                           speed=2.0, window_s=0.5, hub_consolidation_s=0.5)
    attach_live_view(options, live)
    client = None
    try:
        result = run_fleet(2, options)
        assert all(c == 0 for c in result["exit_codes"].values()), result["exit_codes"]
        wait_for(lambda: live.counts["MergeResult"] >= 1, 10, "a merge event")
        time.sleep(0.5)  # the last messages in flight
        viz.flush()
        client = _rerun_client(viz.url, tmp_path / "received.rrd", tmp_path)
        n0 = live.counts["StateSummary"]
        sent = {str(r["id"]): r["bandwidth"]["by_type"] for r in result["report"]["agents"]}
        want = {f"world/agent/{a}/pose/body": sent[a]["StateSummary"]["sent_msgs"] for a in ("0", "1")}
        got = {}
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and {k: got.get(k) for k in want} != want:
            time.sleep(0.2)
            got = _rows(tmp_path / "received.rrd")
    finally:
        live.close()
        if client is not None:
            client.terminate()
            client.wait(10)
    hub = result["report"]["hub"]
    assert hub["merges"] >= 1
    for a in ("0", "1"):
        # every summary and keyframe each agent sent reached the view
        assert got[f"world/agent/{a}/pose/body"] == sent[a]["StateSummary"]["sent_msgs"], (got, sent)
        assert got[f"world/agent/{a}/keyframes"] == sent[a]["Keyframe"]["sent_msgs"]
    assert got["events/merge"] >= 1 and n0 == sum(s["StateSummary"]["sent_msgs"] for s in sent.values())
    tee = count_rows(tmp_path / "fleet.rrd")
    assert tee["world/agent/0/pose/body"] == got["world/agent/0/pose/body"]


def _rows(path: Path) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rows = count_rows(path)
        except Exception:
            return {}
    return rows
