"""``--foxglove [PORT]``: the live view served over the Foxglove WebSocket protocol
(zenvio.protocol.foxglove_live), checked with a real WebSocket client (the ``websockets``
package): it negotiates the SDK's subprotocol, waits for the server's ``advertise``,
subscribes, receives binary MessageData frames (opcode 0x01, u32 subscription id, u64 log
time ns, payload) and decodes each payload with the protobuf schema the server advertised
(a base64 FileDescriptorSet), as Foxglove itself does."""
from __future__ import annotations

import asyncio
import base64
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from scipy.spatial.transform import Rotation

from tests.integration.procs import stop_process_groups
from zenvio.cli.live_view import LiveFleetView, TeeVisualizer
from zenvio.eval.rerun_log import RunVisualizer, count_rows
from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.foxglove_live import FoxgloveView
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
# foxglove-sdk 0.30 speaks "foxglove.sdk.v1"; older servers (and the spec) "foxglove.websocket.v1"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _message_class(channel: dict):
    """The protobuf class of an advertised channel, built from its FileDescriptorSet."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # dependencies first, whatever the set's order
        for f in list(pending):
            if all(any(d == g.name for g in fds.file if g not in pending) for d in f.dependency):
                pool.Add(f)
                pending.remove(f)
                break
        else:
            raise AssertionError(f"unresolvable schema of {channel['topic']}")
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _collect(url: str, want: dict[str, int], timeout_s: float, connect_timeout_s: float = 20.0):
    """Subscribe to the topics of ``want`` as they are advertised; return
    ({topic: [(log_time_ns, decoded message)]}, {topic: advertised channel}, server info)
    once each topic has its count of messages, or at the timeout."""
    deadline = time.monotonic() + connect_timeout_s
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=5)
            break
        except (OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)
    got: dict[str, list] = {t: [] for t in want}
    channels, subs, classes, info = {}, {}, {}, None
    deadline = time.monotonic() + timeout_s
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        while any(len(got[t]) < n for t, n in want.items()) and time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.05, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "serverInfo":
                    info = op
                elif op["op"] == "status" and "unknown channel" in op.get("message", "").lower():
                    # foxglove-sdk 0.30 advertises a channel created while a client is connected a
                    # moment before it accepts subscriptions to it: subscribe again, as a client should
                    cid = int(op["message"].rsplit(":", 1)[1])
                    sub_id = max(subs) + 1
                    topic = next(t for t, ch in channels.items() if ch["id"] == cid)
                    subs[sub_id] = topic
                    await asyncio.sleep(0.05)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": cid}]}))
                elif op["op"] == "advertise":
                    new = []
                    for ch in op["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in want and ch["topic"] not in subs.values():
                            sub_id = len(subs) + 1
                            subs[sub_id] = ch["topic"]
                            classes[ch["topic"]] = _message_class(ch)
                            new.append({"id": sub_id, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = subs[sub_id]
            got[topic].append((log_time, classes[topic].FromString(frame[13:])))
    return got, channels, info


def collect(url: str, want: dict[str, int], timeout_s: float = 20.0):
    return asyncio.run(_collect(url, want, timeout_s))


def _t(stamp) -> float:
    return stamp.seconds + 1e-9 * stamp.nanos  # google.protobuf.Timestamp


@pytest.mark.timeout(90)
def test_agent_serves_its_pose_transforms_and_landmarks_to_a_foxglove_client(tmp_path):
    """``zenvio agent --foxglove PORT`` on the live simulator: a client subscribes to the
    pose channel and decodes foxglove.PoseInFrame messages in the agent's frame, with the
    body transform on /tf and its SLAM points as a foxglove.PointCloud."""
    port = free_tcp_port()
    cmd = [PY, "-m", "zenvio.agent.node_cli", "--scenario", "ar_table", "--duration", "8", "--agent", "0",
           "--variant", "indp-slam", "--fleet", f"fx{port}", "--listen", loopback_endpoint(free_tcp_port()),
           "--speed", "1", "--linger", "0", "--state-hz", "4", "--foxglove", str(port),
           "--report", str(tmp_path / "agent.json")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL,
                            stderr=open(tmp_path / "agent.stderr", "wb"), start_new_session=True)
    try:
        got, channels, info = collect(f"ws://127.0.0.1:{port}", {"/foxglove/agent/0/pose": 5, "/foxglove/tf": 5,
                                                                 "/foxglove/agent/0/slam": 1}, timeout_s=25)
        assert proc.wait(30) == 0, (tmp_path / "agent.stderr").read_text()
    finally:
        stop_process_groups([proc])
    assert f"ws://127.0.0.1:{port}" in (tmp_path / "agent.stderr").read_text()  # the URL is printed
    assert info is not None and info["name"] == "zenvio agent 0"
    assert channels["/foxglove/agent/0/pose"]["schemaName"] == "foxglove.PoseInFrame"
    poses = got["/foxglove/agent/0/pose"]
    assert len(poses) >= 5, f"{len(poses)} poses received"
    times = []
    for log_time, m in poses:
        assert m.frame_id == "agent0"
        p = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        q = np.array([m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w])
        assert np.isfinite(p).all() and np.isfinite(q).all() and abs(np.linalg.norm(q) - 1) < 1e-6, (p, q)
        assert abs(log_time * 1e-9 - time.time()) < 120  # the SDK's log time: now
        times.append(_t(m.timestamp))
    assert np.all(np.diff(times) > 0) and 0 <= times[0] and times[-1] <= 8.5  # sensor time, one per frame
    tfs = [tr for _, m in got["/foxglove/tf"] for tr in m.transforms]
    assert tfs and all(tr.parent_frame_id == "agent0" and tr.child_frame_id == "agent0/body" for tr in tfs)
    # the transform at a pose's time is that pose
    by_t = {round(_t(m.timestamp), 6): m for _, m in poses}
    same = [(tr, by_t[round(_t(tr.timestamp), 6)]) for tr in tfs if round(_t(tr.timestamp), 6) in by_t]
    assert same
    for tr, m in same:
        assert np.allclose([tr.translation.x, tr.translation.y, tr.translation.z],
                           [m.pose.position.x, m.pose.position.y, m.pose.position.z])
    cloud = got["/foxglove/agent/0/slam"][-1][1]
    assert cloud.frame_id == "agent0" and cloud.point_stride == 16
    pts = np.frombuffer(cloud.data, np.dtype([("p", "<f4", 3), ("rgba", "u1", 4)]))["p"]
    assert len(pts) > 0 and np.isfinite(pts).all() and np.abs(pts).max() < 1e3
    report = json.loads((tmp_path / "agent.json").read_text())
    assert report["frames_done"] == report["frames_total"] > 0  # the view did not stop the run


def _merge(seq: int, t: float) -> messages.MergeResult:
    q = Rotation.from_euler("z", 0.7).as_quat()
    return messages.MergeResult("hub", seq, t, "0", [
        messages.AgentTransform("0", np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros((6, 6))),
        messages.AgentTransform("1", q, np.array([2.0, -1.0, 0.5]), np.eye(6) * 1e-3)], common_features=42)


@pytest.mark.timeout(60)
def test_hub_serves_each_merge_as_root_frames_and_a_log_line(tmp_path):
    """The hub's path (HubNode.publish_merge, where every MergeResult goes out): with a
    FoxgloveView the client gets agent<root> -> agent<id> transforms and the merge's log line."""
    view = FoxgloveView(free_tcp_port(), name="hub test")
    opts = HubOptions(fleet=f"fh{free_tcp_port()}", data_dir=str(tmp_path / "hub"))
    hub = HubNode(opts, ZenohOptions(listen=[loopback_endpoint(free_tcp_port())]), live=view)
    try:
        with hub:
            async def run():
                task = asyncio.ensure_future(_collect(view.url, {"/foxglove/tf": 1, "/foxglove/merge": 1},
                                                      timeout_s=15))
                for _ in range(100):  # until the client has subscribed to both channels
                    await asyncio.sleep(0.1)
                    hub.publish_merge(codec.encode(_merge(1, 1.7e9)))
                    if task.done():
                        break
                return await task
            got, _, _ = asyncio.run(run())
    finally:
        view.close()
    text = got["/foxglove/merge"][0][1]
    assert text.message == "merge 1: root 0, merged ['0', '1']" and text.level == 2  # INFO
    tf = {tr.child_frame_id: tr for tr in got["/foxglove/tf"][0][1].transforms}
    # the root agent's frame is the parent (as in the recordings), the root itself not repeated
    assert set(tf) == {"agent1"} and tf["agent1"].parent_frame_id == "agent0"
    t1 = tf["agent1"]
    assert np.allclose([t1.translation.x, t1.translation.y, t1.translation.z], [2.0, -1.0, 0.5])
    q = [t1.rotation.x, t1.rotation.y, t1.rotation.z, t1.rotation.w]
    assert np.isclose(abs(np.dot(q, Rotation.from_euler("z", 0.7).as_quat())), 1.0)
    assert abs(_t(t1.timestamp) - 1.7e9) < 1e-3  # the merge's own (hub wall) time


def _state(aid: str, seq: int, t: float, p) -> messages.StateSummary:
    return messages.StateSummary(aid, seq, t, np.r_[0, 0, 0, 1.0, p, np.zeros(9)], np.zeros(0), np.zeros((0, 4)),
                              np.zeros((0, 3)), np.arange(3), np.eye(3) + float(seq), np.eye(24) * 1e-4)


@pytest.mark.timeout(60)
def test_fleet_bridge_serves_fleet_traffic_to_foxglove_and_rerun_at_once(tmp_path):
    """The bridge of ``zenvio fleet/demo --foxglove``: LiveFleetView over a tee of rerun's
    visualizer and a FoxgloveView; state summaries from the wire reach the Foxglove client
    as poses and landmarks, and the rerun recording gets them too."""
    view = FoxgloveView(free_tcp_port(), name="fleet test")
    fleet = f"fb{free_tcp_port()}"
    live = LiveFleetView(TeeVisualizer(RunVisualizer("t", "save", tmp_path / "live.rrd"), view), fleet)
    session = zenoh.open(build_config(ZenohOptions(connect=[live.endpoint])))
    try:
        pub = session.declare_publisher(keys.agent_key(fleet, "1", "state"), encoding=encoding_for("StateSummary"))
        merge_pub = session.declare_publisher(keys.hub_key(fleet, "merge"))
        t_end = time.monotonic() + 10
        while not (pub.matching_status.matching and merge_pub.matching_status.matching):
            assert time.monotonic() < t_end, "the view's subscribers"
            time.sleep(0.02)

        async def run():
            task = asyncio.ensure_future(_collect(view.url, {"/foxglove/agent/1/pose": 3, "/foxglove/agent/1/slam": 1,
                                                             "/foxglove/merge": 1}, timeout_s=15))
            k = 0
            while not task.done() and k < 200:
                await asyncio.sleep(0.05)
                pub.put(codec.encode(_state("1", k, 0.5 * k, [0.1 * k, 1.0, 0.0])))
                if k % 10 == 9:
                    merge_pub.put(codec.encode(_merge(k, time.time())))
                k += 1
            return await task
        got, _, _ = asyncio.run(run())
    finally:
        session.close()
        live.close()
    poses = [m for _, m in got["/foxglove/agent/1/pose"]]
    assert len(poses) >= 3 and all(m.frame_id == "agent1" for m in poses)
    k = round(_t(poses[-1].timestamp) / 0.5)
    assert np.allclose([poses[-1].pose.position.x, poses[-1].pose.position.y], [0.1 * k, 1.0])
    cloud = got["/foxglove/agent/1/slam"][0][1]
    pts = np.frombuffer(cloud.data, np.dtype([("p", "<f4", 3), ("rgba", "u1", 4)]))
    d = pts["p"] - np.eye(3)  # a summary's SLAM points: eye(3) + seq
    assert cloud.frame_id == "agent1" and len(pts) == 3 and np.allclose(d, d[0, 0])
    assert (pts["rgba"][:, 3] == 255).all()
    assert got["/foxglove/merge"][0][1].message.startswith("merge ")
    rows = count_rows(tmp_path / "live.rrd")
    assert rows["world/agent/1/pose/body"] == live.counts["StateSummary"] > 0


@pytest.mark.timeout(90)
def test_fleet_flag_serves_every_agent_and_the_hubs_merges(tmp_path):
    """``zenvio fleet --foxglove PORT`` (2 synthetic agents and the hub as processes): the
    fleet's bridge serves both agents' poses and the hub's merges with root -> agent frames."""
    port = free_tcp_port()
    cmd = [PY, "-m", "zenvio.cli.fleet", "--synthetic-agents", "2", "--synthetic", "4", "--speed", "1", "--hub",
           "--hub-consolidation", "0.5", "--fleet", f"ff{port}", "--foxglove", str(port),
           "--report", str(tmp_path / "fleet.json"), "--workdir", str(tmp_path / "work")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL,
                            stderr=open(tmp_path / "fleet.stderr", "wb"), start_new_session=True)
    try:
        got, channels, info = collect(f"ws://127.0.0.1:{port}", {"/foxglove/agent/0/pose": 3,
                                                                 "/foxglove/agent/1/pose": 3,
                                                                 "/foxglove/merge": 1}, timeout_s=30)
        assert proc.wait(60) == 0, (tmp_path / "fleet.stderr").read_text()
    finally:
        stop_process_groups([proc])
    assert info["name"] == "zenvio fleet"
    for a in ("0", "1"):
        poses = [m for _, m in got[f"/foxglove/agent/{a}/pose"]]
        assert len(poses) >= 3 and all(m.frame_id == f"agent{a}" for m in poses)
        assert all(np.isfinite([m.pose.position.x, m.pose.position.y, m.pose.position.z]).all() for m in poses)
    merge_line = got["/foxglove/merge"][0][1].message
    assert merge_line.startswith("merge ") and "root 0" in merge_line
