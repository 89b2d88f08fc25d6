"""Foxglove-schema builders (zenvio.protocol.foxglove_messages), their MCAP round trip through
the embedded descriptors, the traffic writer's Foxglove views and the truncated-file salvage."""
from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer
from scipy.spatial.transform import Rotation

from zenvio.protocol import codec, messages
from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol.recording import is_complete, iter_decoded
from zenvio.protocol.traffic import TrafficWriter, read_recorded


def _decode_from_file(path):
    """{topic: [(schema name, log time, message)]}: the Foxglove channels decoded with classes
    built from the file's own FileDescriptorSets."""
    out, classes = {}, {}
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            if not fx.is_foxglove_topic(channel.topic):  # zenvio's own: kept as bytes
                out.setdefault(channel.topic, []).append((schema.name, msg.log_time, msg.data))
                continue
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(f)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            decoded = classes[schema.id].FromString(msg.data)
            out.setdefault(channel.topic, []).append((schema.name, msg.log_time, decoded))
    return out


def test_pose_path_transform_and_cloud_round_trip_through_an_mcap(tmp_path):
    rng = np.random.default_rng(3)
    q = Rotation.random(5, random_state=4).as_quat()
    p = rng.normal(size=(5, 3))
    pts = rng.normal(size=(40, 3)) * 5
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_quat(q[0]).as_matrix(), [1.0, -2.0, 0.5]
    path = tmp_path / "fx.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.write_message("/foxglove/agent/0/pose", fx.pose_in_frame(1_700_000_000_123_456_789, p[0], q[0] * 2.0,
                                                                   "agent0"), log_time=5, publish_time=5)
        w.write_message("/foxglove/agent/0/path", fx.poses_in_frame(7, p, q, "world"), log_time=7, publish_time=7)
        w.write_message(fx.TF_TOPIC, fx.frame_transform_of_matrix(9, "world", "agent0", T), log_time=9, publish_time=9)
        w.write_message(fx.LANDMARKS_TOPIC, fx.point_cloud(9, pts, "world"), log_time=9, publish_time=9)
        w.write_message(fx.MAP_TOPIC, fx.point_cloud(9, pts[:3], "world", rgba=[1.0, 0.5, 0.0, 1.0]),
                        log_time=9, publish_time=9)
        w.finish()
    got = _decode_from_file(path)
    name, lt, pose = got["/foxglove/agent/0/pose"][0]
    assert name == "foxglove.PoseInFrame" and lt == 5 and pose.frame_id == "agent0"
    assert fx.timestamp_ns(pose.timestamp) == 1_700_000_000_123_456_789
    o, x = pose.pose.orientation, pose.pose.position
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], q[0], atol=1e-15)  # normalized
    np.testing.assert_allclose([x.x, x.y, x.z], p[0], atol=0)
    name, _, path_msg = got["/foxglove/agent/0/path"][0]
    assert name == "foxglove.PosesInFrame" and len(path_msg.poses) == 5
    np.testing.assert_allclose([[a.position.x, a.position.y, a.position.z] for a in path_msg.poses], p, atol=0)
    name, _, tf = got[fx.TF_TOPIC][0]
    assert name == "foxglove.FrameTransform" and (tf.parent_frame_id, tf.child_frame_id) == ("world", "agent0")
    np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], T[:3, 3])
    r = tf.rotation
    assert abs(abs(np.dot([r.x, r.y, r.z, r.w], q[0])) - 1.0) < 1e-12
    name, _, cloud = got[fx.LANDMARKS_TOPIC][0]
    assert name == "foxglove.PointCloud" and cloud.point_stride == 12
    assert [(f.name, f.offset, f.type) for f in cloud.fields] == [(n, 4 * k, 7) for k, n in enumerate("xyz")]
    np.testing.assert_array_equal(np.frombuffer(cloud.data, "<f4").reshape(-1, 3), pts.astype(np.float32))
    _, _, colored = got[fx.MAP_TOPIC][0]
    assert colored.point_stride == 16
    np.testing.assert_array_equal(fx.point_cloud_xyz(colored), pts[:3].astype(np.float32))
    rgba = np.frombuffer(colored.data, np.uint8).reshape(-1, 16)[:, 12:]
    assert (rgba == [255, 128, 0, 255]).all()


def test_small_builders():
    assert fx.agent_topic(3, "truth/path") == "/foxglove/agent/3/truth/path"
    assert fx.is_foxglove_topic(fx.TF_TOPIC) and not fx.is_foxglove_topic("zv/f/agent/0/state")
    assert (fx.agent_frame(2), fx.body_frame(2)) == ("agent2", "agent2/body")
    png = fx.compressed_image(3, b"\x89PNG\r\n\x1a\n....", "agent0/camera")
    assert png.format == "png" and fx.compressed_image(3, b"\xff\xd8\xff..", "c").format == "jpeg"
    with pytest.raises(ValueError):
        fx.compressed_image(3, b"GIF89a", "c")
    with pytest.raises(ValueError):
        fx.pose_in_frame(0, np.zeros(3), np.zeros(4), "world")
    idx = fx.decimate(np.arange(0, 2.0, 0.005), 20.0)  # 200 Hz -> 20 Hz
    assert len(idx) == 41 and idx[-1] == 399
    assert np.all(np.diff(np.arange(0, 2.0, 0.005)[idx[:-1]]) > 0.049)
    assert fx.point_cloud(0, [[0, 0, np.nan], [1, 2, 3]], "world").data == np.float32([1, 2, 3]).tobytes()


def _state(t: float, slam: int = 4) -> messages.StateSummary:
    rng = np.random.default_rng(1)
    q = Rotation.from_euler("z", 30, degrees=True).as_quat()
    imu = np.r_[q, [1.0, 2.0, 3.0], np.zeros(9)]
    dim = 15 + 6 + 3 * slam
    return messages.StateSummary("0", 1, t, imu, np.array([t]), q[None], np.zeros((1, 3)),
                                 np.arange(slam, dtype=np.int64), rng.normal(size=(slam, 3)), np.eye(dim) * 1e-4)


def test_traffic_writer_views_raw_fallback_and_salvage(tmp_path, caplog):
    out = tmp_path / "traffic.mcap"
    w = TrafficWriter(out, flush_s=0.0)  # every write closes a chunk
    st = _state(2.5)
    w.write("zv/f/agent/0/state", codec.encode(st), receive_ns=1_000)
    merge = messages.MergeResult("hub", 1, 3.0, "0", [
        messages.AgentTransform("0", np.r_[0, 0, 0, 1.0], np.zeros(3), np.eye(6)),
        messages.AgentTransform("1", Rotation.from_euler("x", 10, degrees=True).as_quat(), np.array([1.0, 0, 0]),
                                np.eye(6) * 1e-3)])
    w.write("zv/f/hub/merge", codec.encode(merge), receive_ns=2_000)
    w.write("zv/f/agent/1/state", b"\x00garbage", receive_ns=3_000)  # recorded raw, no view
    partial = tmp_path / "killed.mcap"
    shutil.copy(out, partial)  # what a SIGKILL now would leave: no footer
    with open(partial, "ab") as fh:
        fh.write(b"\x05" + (1000).to_bytes(8, "little") + b"half a record")  # a chunk cut short
    stats = w.close()
    assert (stats.messages, stats.foxglove, stats.undecodable) == (3, 3, 1)
    got = _decode_from_file(out)
    _, lt, pose = got["/foxglove/agent/0/pose"][0]
    assert lt == 1_000 and fx.timestamp_ns(pose.timestamp) == 2_500_000_000 and pose.frame_id == "agent0"
    np.testing.assert_allclose([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z], [1, 2, 3])
    o = pose.pose.orientation
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], st.imu_state[:4])
    cloud = got["/foxglove/agent/0/slam"][0][2]
    np.testing.assert_array_equal(fx.point_cloud_xyz(cloud), st.slam_p_FinG.astype(np.float32))
    (_, _, tf), = got[fx.TF_TOPIC]  # the root's identity is not a transform
    assert (tf.parent_frame_id, tf.child_frame_id, tf.translation.x) == ("agent0", "agent1", 1.0)
    assert got["zv/f/agent/1/state"][0][1] == 3_000
    # replay reads only the raw samples
    assert [k for k, *_ in read_recorded(out)] == ["zv/f/agent/0/state", "zv/f/hub/merge", "zv/f/agent/1/state"]
    assert len(list(read_recorded(out, foxglove=True))) == 6

    assert is_complete(out) and not is_complete(partial)
    with caplog.at_level(logging.WARNING):
        salvaged = list(read_recorded(partial))
    assert [k for k, *_ in salvaged] == ["zv/f/agent/0/state", "zv/f/hub/merge", "zv/f/agent/1/state"]
    assert "salvaged 6 messages" in caplog.text
    decoded = [m for t, _lt, m in iter_decoded(partial, ["/foxglove/agent/0/pose"])]
    assert len(decoded) == 1 and decoded[0].frame_id == "agent0"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mcap"):
        list(read_recorded(empty))
