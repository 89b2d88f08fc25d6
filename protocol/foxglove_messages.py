"""Foxglove's well-known schemas (``foxglove-schemas-protobuf``) built from numpy arrays.

zenvio's own channels carry arrays packed into ``bytes`` (the estimator reads them);
Foxglove and rerun draw only their well-known schemas. The recordings therefore write,
beside zenvio's channels, these messages (pure functions here, no I/O): through
``mcap_protobuf.writer.Writer`` (or ``mcap_protobuf.schema.register_schema``) each channel
embeds the message's FileDescriptorSet, so any reader decodes them from the file alone.

Topics (``topic(...)``, ``agent_topic(...)``):

===================================== ========================= ==================================
topic                                 schema                    what
===================================== ========================= ==================================
``/foxglove/agent/<id>/pose``         foxglove.PoseInFrame      an estimate / a live StateSummary /
                                                                a true IMU pose (sim: ``body``)
``/foxglove/agent/<id>/path``         foxglove.PosesInFrame     the estimated trajectory
``/foxglove/agent/<id>/`` +           foxglove.PosesInFrame     the true trajectory (written by
``truth/path``                                                  sim/ and eval/ only)
``/foxglove/agent/<id>/slam``         foxglove.PointCloud       an agent's SLAM points (live)
``/foxglove/agent/<id>/keyframe``     foxglove.PoseInFrame      a Keyframe's pose (live)
``/foxglove/tf``                      foxglove.FrameTransform   world->agent<id>, world->agent<id>
                                                                /body, root->agent<id> (merges)
``/foxglove/world/landmarks``         foxglove.PointCloud       the simulator's landmarks
``/foxglove/map``                     foxglove.PointCloud       a merged map's points
===================================== ========================= ==================================

Frame ids (``agent_frame``, ``body_frame``): ``"world"`` is the simulator's world (and a
shared-frame fleet's), ``"agent<id>"`` an agent's own estimation frame, ``"agent<id>/body"``
its IMU body. Quaternions are xyzw (ARCHITECTURE.md "Conventions"), as Foxglove's.

Timestamps (the messages' ``timestamp``) are int ns on the source's clock. Log times
(chosen by the writers, documented there): a sim recording (zenvio.sim.simulation_file)
logs every channel — zenvio's and these — at ``t0_ns + t``, the source clock; a Zenoh
traffic recording (zenvio.protocol.traffic) logs every channel at the receive time (epoch
ns, one clock for the whole file), with the message's own time in ``timestamp``.
"""
from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from scipy.spatial.transform import Rotation

PREFIX = "/foxglove"
TF_TOPIC = f"{PREFIX}/tf"
LANDMARKS_TOPIC = f"{PREFIX}/world/landmarks"
MAP_TOPIC = f"{PREFIX}/map"
WORLD_FRAME = "world"
SCHEMAS = ("foxglove.PoseInFrame", "foxglove.PosesInFrame", "foxglove.FrameTransform", "foxglove.PointCloud",
           "foxglove.CompressedImage")


def topic(*parts) -> str:
    """'/foxglove/' + the parts joined by '/': topic("world", "landmarks")."""
    return "/".join([PREFIX, *(str(p).strip("/") for p in parts)])


def agent_topic(agent_id, name: str) -> str:
    """/foxglove/agent/<id>/<name> (name e.g. "pose", "path", "slam")."""
    return topic("agent", agent_id, name)


def is_foxglove_topic(name: str) -> bool:
    """Whether a recording's channel is one of these (not a Zenoh key nor a zenvio channel)."""
    return str(name).startswith(PREFIX + "/")


def agent_frame(agent_id) -> str:
    """Frame id of an agent's own estimation frame: "agent<id>"."""
    return f"agent{agent_id}"


def body_frame(agent_id) -> str:
    """Frame id of an agent's IMU body: "agent<id>/body"."""
    return f"agent{agent_id}/body"


def timestamp(t_ns) -> Timestamp:
    """google.protobuf Timestamp of int ns (negative times clamp to 0)."""
    t_ns = max(int(t_ns), 0)
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def timestamp_ns(ts: Timestamp) -> int:
    """int ns of a google.protobuf Timestamp."""
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _pose(p, q) -> Pose:
    p = np.asarray(p, float).reshape(3)
    q = np.asarray(q, float).reshape(4)
    n = float(np.linalg.norm(q))
    if not n > 0 or not np.isfinite(n):
        raise ValueError(f"quaternion {q.tolist()}: not a rotation")
    q = q / n
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose_in_frame(t_ns: int, p, q_xyzw, frame_id: str) -> PoseInFrame:
    """One pose (p (3,), q (4,) xyzw, normalized here) in ``frame_id`` at t_ns."""
    return PoseInFrame(timestamp=timestamp(t_ns), frame_id=frame_id, pose=_pose(p, q_xyzw))


def poses_in_frame(t_ns: int, p, q_xyzw, frame_id: str) -> PosesInFrame:
    """A path: p (N, 3), q (N, 4) xyzw in ``frame_id``, stamped t_ns (its last pose's time)."""
    p = np.asarray(p, float).reshape(-1, 3)
    q = np.asarray(q_xyzw, float).reshape(-1, 4)
    if len(p) != len(q):
        raise ValueError(f"path: {len(p)} positions, {len(q)} orientations")
    return PosesInFrame(timestamp=timestamp(t_ns), frame_id=frame_id, poses=[_pose(a, b) for a, b in zip(p, q)])


def frame_transform(t_ns: int, parent: str, child: str, p_childInParent, q_childToParent) -> FrameTransform:
    """The child frame's pose in the parent's (Foxglove's parent -> child transform):
    ``p_childInParent`` (3,), ``q_childToParent`` (4,) xyzw."""
    pose = _pose(p_childInParent, q_childToParent)
    return FrameTransform(timestamp=timestamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=pose.position, rotation=pose.orientation)


def frame_transform_of_matrix(t_ns: int, parent: str, child: str, T_childToParent) -> FrameTransform:
    """FrameTransform of a (4, 4) homogeneous transform mapping child coordinates into the parent's."""
    T = np.asarray(T_childToParent, float).reshape(4, 4)
    return frame_transform(t_ns, parent, child, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat())


_XYZ = [PackedElementField(name=n, offset=4 * k, type=PackedElementField.FLOAT32) for k, n in enumerate("xyz")]


def point_cloud(t_ns: int, points, frame_id: str, rgba=None) -> PointCloud:
    """Points (N, 3) as packed little-endian float32 x, y, z (stride 12), or with ``rgba``
    ((N, 4) or (4,), floats in [0, 1] or uint8) x, y, z + uint8 red, green, blue, alpha
    (stride 16); Foxglove's PackedElementField layout. Non-finite points are dropped."""
    pts = np.asarray(points, float).reshape(-1, 3)
    keep = np.isfinite(pts).all(axis=1)
    pts = pts[keep]
    fields = list(_XYZ)
    if rgba is None:
        data, stride = np.ascontiguousarray(pts, dtype="<f4").tobytes(), 12
    else:
        c = np.asarray(rgba)
        if c.dtype.kind == "f":
            c = np.clip(np.round(c * 255.0), 0, 255)
        c = np.broadcast_to(c.astype(np.uint8).reshape(-1, 4) if c.ndim == 2 else c.astype(np.uint8), (len(keep), 4))
        rec = np.zeros(len(pts), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
        rec["xyz"], rec["rgba"] = pts, c[keep]
        data, stride = rec.tobytes(), 16
        fields += [PackedElementField(name=n, offset=12 + k, type=PackedElementField.UINT8)
                   for k, n in enumerate(("red", "green", "blue", "alpha"))]
    return PointCloud(timestamp=timestamp(t_ns), frame_id=frame_id, pose=_pose(np.zeros(3), [0, 0, 0, 1]),
                      point_stride=stride, fields=fields, data=data)


def point_cloud_xyz(msg: PointCloud) -> np.ndarray:
    """(N, 3) float32 points of a PointCloud written by ``point_cloud`` (x, y, z float32 fields)."""
    off = {f.name: f.offset for f in msg.fields}
    raw = np.frombuffer(msg.data, np.uint8).reshape(-1, msg.point_stride)
    return np.stack([raw[:, off[n]:off[n] + 4].copy().view("<f4")[:, 0] for n in "xyz"], axis=1)


def compressed_image(t_ns: int, data: bytes, frame_id: str, fmt: str | None = None) -> CompressedImage:
    """JPEG / PNG bytes as a CompressedImage (format "jpeg" or "png", detected when not given)."""
    data = bytes(data)
    if fmt is None:
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            fmt = "png"
        elif data[:2] == b"\xff\xd8":
            fmt = "jpeg"
        else:
            raise ValueError("compressed_image: neither JPEG nor PNG bytes (give fmt)")
    return CompressedImage(timestamp=timestamp(t_ns), frame_id=frame_id, data=data, format=fmt)


def decimate(t, rate_hz: float) -> np.ndarray:
    """Indices of ``t`` (s, increasing) keeping at most one sample per 1/rate_hz (the first
    of each interval, and always the last sample)."""
    t = np.asarray(t, float)
    if not len(t):
        return np.zeros(0, int)
    bins = np.floor((t - t[0]) * float(rate_hz)).astype(np.int64)
    idx = np.flatnonzero(np.r_[True, np.diff(bins) > 0])
    return idx if idx[-1] == len(t) - 1 else np.r_[idx, len(t) - 1]
