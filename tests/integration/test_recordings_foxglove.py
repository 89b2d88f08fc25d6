"""Recordings that draw themselves: the sim, `zenvio run --mcap` and Zenoh traffic recordings carry
foxglove.* channels decodable from the descriptors embedded in the file (issue #19), and a
`zenvio record` killed with SIGKILL leaves a file readable up to its last chunk."""
from __future__ import annotations

import logging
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
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from zenvio.cli.run import recorded_seed_run
from zenvio.eval.rerun_log import count_rows, mcap_to_rrd
from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions
from zenvio.protocol import codec, keys, messages
from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol.traffic import TrafficWriter, read_recorded, record
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def _foxglove(path) -> tuple[dict, dict]:
    """({topic: [(log_time, decoded)]} of the foxglove.* channels, {topic: schema name}),
    decoded by mcap_protobuf from the file's embedded FileDescriptorSets."""
    got, names = {}, {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        fox = [c.topic for c in reader.get_summary().channels.values() if fx.is_foxglove_topic(c.topic)]
        for schema, channel, msg, dec in reader.iter_decoded_messages(topics=fox):
            got.setdefault(channel.topic, []).append((msg.log_time, dec))
            names[channel.topic] = schema.name
    return got, names


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _q(v) -> list[float]:
    return [v.x, v.y, v.z, v.w]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "sim.mcap"
    result = simulate(load_scenario("ar_table", duration_s=3.0, agents__count=2, frames="own"), 5)
    write_recording(out, result)
    return result, out


def test_sim_recording_has_truth_paths_transforms_and_landmarks(sim):
    result, path = sim
    got, names = _foxglove(path)
    assert names[fx.LANDMARKS_TOPIC] == "foxglove.PointCloud"
    (_, cloud), = got[fx.LANDMARKS_TOPIC]
    np.testing.assert_array_equal(fx.point_cloud_xyz(cloud), result.landmarks.p_FinW.astype(np.float32))
    assert names[fx.TF_TOPIC] == "foxglove.FrameTransform"
    tfs = [m for _, m in got[fx.TF_TOPIC]]
    for tr in result.truth:
        aid = tr.agent_id
        own = [m for m in tfs if (m.parent_frame_id, m.child_frame_id) == ("world", f"agent{aid}")]
        assert len(own) == 1
        np.testing.assert_allclose(_xyz(own[0].translation), tr.T_ownToWorld[:3, 3], atol=1e-12)
        R = Rotation.from_quat(_q(own[0].rotation)).as_matrix()
        np.testing.assert_allclose(R, tr.T_ownToWorld[:3, :3], atol=1e-9)
        body = [m for m in tfs if (m.parent_frame_id, m.child_frame_id) == (f"agent{aid}", f"agent{aid}/body")]
        t_body = np.array([fx.timestamp_ns(m.timestamp) for m in body]) / 1e9
        assert 15 < len(body) / (tr.t[-1] - tr.t[0]) <= 21  # decimated to ~20 Hz
        k = np.searchsorted(tr.t, t_body[3])
        np.testing.assert_allclose(_xyz(body[3].translation), tr.p_IinG[k], atol=1e-12)
        (_, tpath), = got[fx.agent_topic(aid, "truth/path")]
        assert names[fx.agent_topic(aid, "truth/path")] == "foxglove.PosesInFrame"
        assert tpath.frame_id == f"agent{aid}" and len(tpath.poses) == len(body)
        np.testing.assert_allclose(_xyz(tpath.poses[-1].position), tr.p_IinG[-1], atol=1e-12)
    # log times on the source clock (t0_ns = 0 for the simulator): the truth at its samples
    with open(path, "rb") as fh:
        stats = make_reader(fh).get_summary().statistics
    assert stats.message_start_time == 0 and stats.message_end_time == int(round(result.truth[0].t[-1] * 1e9))


def test_run_mcap_holds_the_estimates_and_rerun_draws_them(sim, tmp_path):
    result, path = sim
    out = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-m", "zenvio.cli.main", "run", "--input", str(path), "--report",
                           str(tmp_path / "r.json"), "--mcap", str(out), "-q"], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    expected = recorded_seed_run("indp-slam", path, quiet=True)  # deterministic: the same estimates
    got, names = _foxglove(out)
    for run in expected.runs:
        aid, est = run.agent_id, run.estimates
        assert names[fx.agent_topic(aid, "pose")] == "foxglove.PoseInFrame"
        poses = got[fx.agent_topic(aid, "pose")]
        assert len(poses) == len(est.t) > 10
        assert [lt for lt, _ in poses] == [int(round(t * 1e9)) for t in est.t]
        np.testing.assert_allclose([_xyz(m.pose.position) for _, m in poses], est.p_IinG, atol=1e-12)
        qs = np.array([_q(m.pose.orientation) for _, m in poses])
        np.testing.assert_allclose(qs, est.q_ItoG / np.linalg.norm(est.q_ItoG, axis=1, keepdims=True), atol=1e-12)
        assert {m.frame_id for _, m in poses} == {f"agent{aid}"}  # frames = "own"
        (_, p), = got[fx.agent_topic(aid, "path")]
        assert len(p.poses) == len(est.t)
        assert fx.agent_topic(aid, "truth/path") in got
    (_, cloud), = got[fx.LANDMARKS_TOPIC]
    assert len(fx.point_cloud_xyz(cloud)) == len(result.landmarks.ids)
    assert {(m.parent_frame_id, m.child_frame_id) for _, m in got[fx.TF_TOPIC]} == {("world", "agent0"),
                                                                                      ("world", "agent1")}

    # rerun's MCAP import turns them into 3-D archetypes, not only opaque columns
    rrd = mcap_to_rrd(out, tmp_path / "run.rrd")
    rows = count_rows(rrd)
    assert rows["foxglove/agent/0/pose"] == len(expected.runs[0].estimates.t)
    components = {}
    for chunk in RrdReader(rrd).stream():
        components.setdefault(chunk.entity_path.lstrip("/"), set()).update(chunk.to_record_batch().schema.names)
    assert "Points3D:positions" in components["foxglove/world/landmarks"]
    assert "InstancePoses3D:translations" in components["foxglove/agent/0/pose"]
    assert {"Transform3D:translation", "Transform3D:parent_frame"} <= components["foxglove/tf"]


def _state(aid: str, seq: int, t: float) -> messages.StateSummary:
    q = Rotation.from_euler("z", 10 * seq, degrees=True).as_quat()
    imu = np.r_[q, [0.1 * seq, 1.0, 2.0], np.zeros(9)]
    slam = np.array([[1.0, 2.0, 3.0], [seq, 0.0, -1.0]])
    return messages.StateSummary(aid, seq, t, imu, np.array([t]), q[None], imu[None, 4:7],
                                 np.array([7, 8], np.int64), slam, np.eye(15 + 6 + 6) * 1e-4)


def _merge(seq: int) -> messages.MergeResult:
    return messages.MergeResult("hub", seq, 0.5 * seq, "0", [
        messages.AgentTransform("0", np.r_[0, 0, 0, 1.0], np.zeros(3), np.eye(6)),
        messages.AgentTransform("1", Rotation.from_euler("y", 5, degrees=True).as_quat(),
                                np.array([1.0, 2.0, float(seq)]), np.eye(6) * 1e-3)])


def _publish(session, fleet: str, n: int, period_s: float, stop: threading.Event | None = None) -> list:
    sent = []
    for seq in range(n):
        if stop is not None and stop.is_set():
            break
        st = _state("0", seq, 0.1 * seq)
        session.put(keys.agent_key(fleet, "0", "state"), codec.encode(st))
        sent.append(st)
        if seq % 5 == 4:
            session.put(keys.hub_key(fleet, "merge"), codec.encode(_merge(seq)))
        session.put(keys.agent_key(fleet, "1", "state"), b"not a StateSummary")  # recorded raw only
        time.sleep(period_s)
    return sent


def _wait_peer(session, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not session.info.peers_zid() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)


def test_traffic_recording_decodes_states_and_merges_to_foxglove(tmp_path):
    fleet, out = f"fx{os.getpid()}", tmp_path / "traffic.mcap"
    port = free_tcp_port()
    with zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(port)]))) as rs, \
            zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)]))) as tx:
        stop, ready, stats = threading.Event(), threading.Event(), {}
        th = threading.Thread(target=lambda: stats.update(s=record(rs, [keys.fleet_all_key(fleet)], out, stop,
                                                                   ready=ready)))
        th.start()
        ready.wait(5)
        _wait_peer(tx)
        sent = _publish(tx, fleet, 20, 0.01)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not out.stat().st_size:
            time.sleep(0.05)
        time.sleep(0.5)
        stop.set()
        th.join(10)
    s = stats["s"]
    assert s.messages == 20 + 20 + 4 and s.undecodable == 20 and s.dropped == 0
    got, names = _foxglove(out)
    assert names[fx.agent_topic("0", "pose")] == "foxglove.PoseInFrame"
    poses = got[fx.agent_topic("0", "pose")]
    assert len(poses) == len(sent)
    for (lt, m), st in zip(poses, sent):
        assert m.frame_id == "agent0" and fx.timestamp_ns(m.timestamp) == int(round(st.t * 1e9))
        np.testing.assert_allclose(_xyz(m.pose.position), st.imu_state[4:7], atol=1e-12)
        np.testing.assert_allclose(_q(m.pose.orientation), st.imu_state[:4], atol=1e-12)
        assert lt > 1_600_000_000 * 10**9  # receive time, epoch ns
    clouds = got[fx.agent_topic("0", "slam")]
    np.testing.assert_array_equal(fx.point_cloud_xyz(clouds[3][1]), sent[3].slam_p_FinG.astype(np.float32))
    tfs = [m for _, m in got[fx.TF_TOPIC]]
    assert len(tfs) == 4 and {(m.parent_frame_id, m.child_frame_id) for m in tfs} == {("agent0", "agent1")}
    assert [m.translation.z for m in tfs] == [4.0, 9.0, 14.0, 19.0]
    assert fx.agent_topic("1", "pose") not in got  # the bad payloads are recorded raw only
    raw = list(read_recorded(out))
    assert len(raw) == s.messages and sum(k.endswith("agent/1/state") for k, *_ in raw) == 20


@pytest.mark.timeout(120)
def test_a_killed_recorder_leaves_a_salvageable_file_that_replays(tmp_path, caplog):
    fleet, out = f"fk{os.getpid()}", tmp_path / "killed.mcap"
    port = free_tcp_port()
    rec = subprocess.Popen([sys.executable, "-m", "zenvio.cli.main", "record", keys.fleet_all_key(fleet), "--out",
                            str(out), "--listen", loopback_endpoint(port)], cwd=REPO, env=ENV,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        with zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)]))) as tx:
            deadline = time.monotonic() + 20
            while not tx.info.peers_zid() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert tx.info.peers_zid(), "the recorder did not come up"
            time.sleep(0.5)  # its subscriber declared
            t0 = time.monotonic()
            _publish(tx, fleet, 1000, 0.02, stop=_Timer(2.0))
            assert time.monotonic() - t0 > 1.5
            time.sleep(0.2)
            os.killpg(rec.pid, signal.SIGKILL)
            rec.wait(10)
    finally:
        if rec.poll() is None:
            os.killpg(rec.pid, signal.SIGKILL)
            rec.wait(10)
    assert rec.returncode == -signal.SIGKILL
    assert out.stat().st_size > 0
    with caplog.at_level(logging.WARNING):
        salvaged = list(read_recorded(out))
    assert len(salvaged) > 0 and "salvaged" in caplog.text
    wanted = {keys.agent_key(fleet, a, "state") for a in "01"} | {keys.hub_key(fleet, "merge")}
    assert {k for k, *_ in salvaged} <= wanted

    port2 = free_tcp_port()
    proc = subprocess.run([sys.executable, "-m", "zenvio.cli.main", "replay", str(out), "--fast", "--wait", "0.1",
                           "--listen", loopback_endpoint(port2)], cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"replayed {len(salvaged)} messages" in proc.stderr and "truncated" in proc.stderr
    assert "Traceback" not in proc.stderr


class _Timer:
    """A stop flag that sets itself after ``s`` seconds (an Event's is_set interface)."""

    def __init__(self, s: float):
        self._end = time.monotonic() + s

    def is_set(self) -> bool:
        return time.monotonic() >= self._end


def test_hub_record_writes_each_published_merge_with_its_transforms(tmp_path):
    node = HubNode(HubOptions(fleet="hr", data_dir=str(tmp_path / "hub")), ZenohOptions())  # offline: no session
    node.recorder = TrafficWriter(tmp_path / "hub.mcap", flush_s=0.0)  # as `zenvio hub --record`
    try:
        for seq in (4, 9):
            node.publish_merge(codec.encode(_merge(seq)))
    finally:
        stats = node.recorder.close()
        node.store.close()
    assert (stats.messages, stats.foxglove) == (2, 2)
    assert [k for k, *_ in read_recorded(tmp_path / "hub.mcap")] == ["zv/hr/hub/merge"] * 2
    got, names = _foxglove(tmp_path / "hub.mcap")
    assert names[fx.TF_TOPIC] == "foxglove.FrameTransform"
    assert [(m.parent_frame_id, m.child_frame_id, m.translation.z) for _, m in got[fx.TF_TOPIC]] == \
        [("agent0", "agent1", 4.0), ("agent0", "agent1", 9.0)]
