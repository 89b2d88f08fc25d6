"""A live view in Foxglove: the Foxglove WebSocket protocol served through the Foxglove SDK.

``--foxglove [PORT]`` on ``zenvio agent``, ``hub``, ``fleet`` and ``demo`` (default port 8765,
Foxglove's) starts one :class:`FoxgloveView`: its own ``foxglove.Context`` (never the SDK's
global one, so several servers in one process keep their channels apart) and a WebSocket
server on it. Open ``ws://127.0.0.1:PORT`` in Foxglove ("Open connection", Foxglove
WebSocket). Channels, all of the well-known ``foxglove.*`` protobuf schemas of the SDK:

======================================  =======================  ===============================
topic                                   schema                   what
======================================  =======================  ===============================
``/foxglove/agent/<id>/pose``           foxglove.PoseInFrame     the agent's latest pose, frame
                                                                 ``agent<id>``
``/foxglove/agent/<id>/slam``           foxglove.PointCloud      its SLAM features (``agent<id>``)
``/foxglove/agent/<id>/keyframe``       foxglove.PoseInFrame     each keyframe's pose
``/foxglove/agent/<id>/path``           foxglove.PosesInFrame    a whole estimated trajectory
                                                                 (after a run)
``/foxglove/tf``                        foxglove.FrameTransforms ``agent<id>`` -> ``agent<id>/body``
                                                                 per pose; per merge
                                                                 ``agent<root>`` -> ``agent<id>``
                                                                 for every merged agent; peer
                                                                 frames an agent aligned itself
``/foxglove/merge``                     foxglove.Log             "merge N: root R, merged [...]"
``/foxglove/map``                       foxglove.PointCloud      map points without an agent
======================================  =======================  ===============================

Topic names and frame ids are those of the recordings (zenvio.protocol.foxglove_messages),
so one Foxglove layout opens a live session and a recorded one alike.

Message timestamps are the sender's clock (sensor time in s for poses and maps, the hub's
wall clock for its merges); log times are the SDK's (now). The methods are the ones
``zenvio.cli.live_view.LiveFleetView`` calls on a visualizer (those of
``zenvio.eval.rerun_log.RunVisualizer``: log_pose, log_landmarks, log_keyframe,
log_merge_event, log_estimate, agent_color, close), so one bridge drives rerun, Foxglove
or both.

Never in the estimator's way: every call returns at once (the SDK queues per client and
drops the oldest data when a client falls behind), and nothing is built or encoded for a
channel no client subscribes to (``has_sinks``). Calls are thread-safe.

Floor: protocol (ARCHITECTURE.md "Floors"): imports numpy, scipy, foxglove and the ground
floor only, so the agent (agent/node.py), the hub's service and the top-floor commands all
use it; ``eval`` is not needed and not imported.
"""
from __future__ import annotations

import argparse
import logging
import threading

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformsChannel,
    LogChannel,
    PointCloudChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
)
from foxglove.messages import (
    FrameTransform,
    FrameTransforms,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    Timestamp,
    Vector3,
)
from scipy.spatial.transform import Rotation

from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol.foxglove_messages import agent_frame

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765  # Foxglove's
ROOT_FRAME = "root"  # the parent of merged frames when the merge's root agent is not known
TF_TOPIC = fx.TF_TOPIC
MERGE_TOPIC = fx.topic("merge")
MAX_TRAJECTORY_POSES = 5000
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
_F32, _U8 = PackedElementFieldNumericType.Float32, PackedElementFieldNumericType.Uint8
_CLOUD_FIELDS = [PackedElementField(name="x", offset=0, type=_F32), PackedElementField(name="y", offset=4, type=_F32),
                 PackedElementField(name="z", offset=8, type=_F32), PackedElementField(name="red", offset=12, type=_U8),
                 PackedElementField(name="green", offset=13, type=_U8),
                 PackedElementField(name="blue", offset=14, type=_U8),
                 PackedElementField(name="alpha", offset=15, type=_U8)]
_CLOUD_DTYPE = np.dtype([("p", "<f4", 3), ("rgba", "u1", 4)])


def _stamp(t: float | None) -> Timestamp | None:
    if t is None or not np.isfinite(t):
        return None
    t = max(float(t), 0.0)
    sec = int(t)
    return Timestamp(sec, min(int(round((t - sec) * 1e9)), 999_999_999))


def _pose(p, q) -> Pose:
    p, q = np.asarray(p, float).reshape(3), np.asarray(q, float).reshape(4)
    return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _transform(parent: str, child: str, p, q, t: float | None) -> FrameTransform:
    """child's pose in parent: p the child's origin in parent, q (x, y, z, w) rotating child into parent."""
    p, q = np.asarray(p, float).reshape(3), np.asarray(q, float).reshape(4)
    return FrameTransform(timestamp=_stamp(t), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=p[0], y=p[1], z=p[2]),
                          rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _agent_of_entity(entity: str) -> str | None:
    """The agent id in a rerun-style entity path ``world/agent/<id>/...`` (RunVisualizer's)."""
    parts = str(entity).split("/")
    return parts[2] if len(parts) >= 3 and parts[:2] == ["world", "agent"] else None


def merge_transforms(msg) -> dict[str, np.ndarray]:
    """A MergeResult's transforms as {agent id: T_agentToRoot (4, 4)}."""
    out = {}
    for tr in msg.transforms:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(tr.q_AtoRoot).as_matrix()
        T[:3, 3] = tr.p_AinRoot
        out[str(tr.agent_id)] = T
    return out


def merge_text(msg) -> str:
    return f"merge {msg.seq}: root {msg.root_agent}, merged {sorted(str(tr.agent_id) for tr in msg.transforms)}"


class FoxgloveView:
    """One Foxglove WebSocket server with its own context and the channels above (created
    on first use; a connected client is told of each new one). ``url``: ws://host:port."""

    mode = "foxglove"

    def __init__(self, port: int | None = DEFAULT_PORT, host: str = "127.0.0.1", name: str = "zenvio",
                 agents=()):
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=int(port or 0), context=self.context)
        self.host, self.port = host, int(self.server.port)
        self.url = f"ws://{host}:{self.port}"
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.logged: dict[str, int] = {}
        # Channels known before a client connects are in its first advertise; one created
        # later is advertised a moment before the SDK (0.30) accepts subscriptions to it.
        self._channel(TF_TOPIC, FrameTransformsChannel)
        self._channel(MERGE_TOPIC, LogChannel)
        for a in agents:
            self.declare_agent(a)

    def declare_agent(self, agent_id) -> None:
        """Create an agent's channels now (pose, landmarks, keyframe) rather than on first use."""
        self._channel(fx.agent_topic(agent_id, "pose"), PoseInFrameChannel)
        self._channel(fx.agent_topic(agent_id, "slam"), PointCloudChannel)
        self._channel(fx.agent_topic(agent_id, "keyframe"), PoseInFrameChannel)

    # -- channels --------------------------------------------------------------------------
    def _channel(self, topic: str, kind):
        ch = self._channels.get(topic)
        if ch is None:
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    ch = self._channels[topic] = kind(topic, context=self.context)
        return ch

    def _wanted(self, topic: str, kind):
        """The channel of ``topic`` if someone subscribes to it, else None (nothing to encode)."""
        if self._closed:
            return None
        ch = self._channel(topic, kind)
        return ch if ch.has_sinks() else None

    def _log(self, ch, msg) -> None:
        ch.log(msg)
        topic = ch.topic()
        self.logged[topic] = self.logged.get(topic, 0) + 1

    def agent_color(self, agent_id) -> list[int]:
        try:
            k = int(agent_id)
        except (TypeError, ValueError):
            k = sum(str(agent_id).encode())
        return list(_PALETTE[k % len(_PALETTE)])

    # -- what the agents, the hub and the fleet bridge log -----------------------------------
    def log_pose(self, agent_id, t: float, p, q) -> None:
        """The pose of agent ``agent_id`` at time t (s): p_IinG (3,), q_ItoG (x, y, z, w) in its own frame."""
        frame = agent_frame(agent_id)
        ch = self._wanted(fx.agent_topic(agent_id, "pose"), PoseInFrameChannel)
        if ch is not None:
            self._log(ch, PoseInFrame(timestamp=_stamp(t), frame_id=frame, pose=_pose(p, q)))
        tf = self._wanted(TF_TOPIC, FrameTransformsChannel)
        if tf is not None:
            self._log(tf, FrameTransforms(transforms=[_transform(frame, fx.body_frame(agent_id), p, q, t)]))

    def log_landmarks(self, points, colors=None, entity: str | None = None, t: float | None = None,
                      agent_id=None) -> None:
        """Map points (L, 3) m in agent ``agent_id``'s frame (or the agent named by a rerun
        entity ``world/agent/<id>/...``; neither: the root frame, topic ``/foxglove/map``)."""
        aid = agent_id if agent_id is not None else (_agent_of_entity(entity) if entity else None)
        topic, frame = (fx.agent_topic(aid, "slam"), agent_frame(aid)) if aid is not None \
            else (fx.MAP_TOPIC, ROOT_FRAME)
        ch = self._wanted(topic, PointCloudChannel)
        if ch is None:
            return
        pts = np.asarray(points, float).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        buf = np.zeros(len(pts), _CLOUD_DTYPE)
        buf["p"] = pts
        c = np.asarray(self.agent_color(aid) if colors is None and aid is not None else
                       ((150, 150, 150) if colors is None else colors), np.uint8)
        buf["rgba"][:, :3] = c.reshape(-1, 3)[:, :3] if c.ndim == 2 and len(c) == len(pts) else c.reshape(-1)[:3]
        buf["rgba"][:, 3] = 255
        self._log(ch, PointCloud(timestamp=_stamp(t), frame_id=frame, pose=_pose(np.zeros(3), [0, 0, 0, 1.0]),
                                 point_stride=_CLOUD_DTYPE.itemsize, fields=_CLOUD_FIELDS, data=buf.tobytes()))

    def log_keyframe(self, agent_id, frame_id, t: float, p, q=None) -> None:
        ch = self._wanted(fx.agent_topic(agent_id, "keyframe"), PoseInFrameChannel)
        if ch is not None:
            self._log(ch, PoseInFrame(timestamp=_stamp(t), frame_id=agent_frame(agent_id),
                                      pose=_pose(p, [0, 0, 0, 1.0] if q is None else q)))

    def log_frames(self, parent: str, transforms: dict, t: float | None = None) -> None:
        """Frames placed in ``parent``: {child frame: T_childToParent (4, 4)} on /tf."""
        tf = self._wanted(TF_TOPIC, FrameTransformsChannel)
        if tf is None or not transforms:
            return
        out = []
        for child, T in transforms.items():
            T = np.asarray(T, float)
            out.append(_transform(parent, child, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat(), t))
        self._log(tf, FrameTransforms(transforms=out))

    def log_peer_frames(self, agent_id, t: float, transforms: dict) -> None:
        """The peers' frames agent ``agent_id`` aligned: ``agent<id>`` -> ``agent<peer>`` on /tf,
        transforms {peer id: T_peerToOwn (4, 4)}."""
        self.log_frames(agent_frame(agent_id), {agent_frame(j): T for j, T in transforms.items()}, t)

    def log_merge_event(self, t: float, text: str, transforms: dict | None = None, root=None) -> None:
        """A hub merge: a Log line on /foxglove/merge and ``agent<root>`` -> ``agent<id>`` on
        /foxglove/tf for every other merged agent, transforms {agent id: T_agentToRoot (4, 4)}
        (RunVisualizer's form); without ``root`` the parent frame is ``root``."""
        ch = self._wanted(MERGE_TOPIC, LogChannel)
        if ch is not None:
            self._log(ch, Log(timestamp=_stamp(t), level=LogLevel.Info, message=str(text), name="zenvio.hub"))
        parent = agent_frame(root) if root is not None else ROOT_FRAME
        self.log_frames(parent, {agent_frame(a): T for a, T in (transforms or {}).items()
                                 if agent_frame(a) != parent}, t)

    def log_merge(self, msg) -> None:
        """A MergeResult (protocol.messages) as log_merge_event, stamped with its own time."""
        self.log_merge_event(float(msg.t), merge_text(msg), merge_transforms(msg), root=msg.root_agent)

    def log_state(self, msg) -> None:
        """A StateSummary the agent publishes: its SLAM features as landmarks."""
        if len(msg.slam_p_FinG):
            self.log_landmarks(msg.slam_p_FinG, agent_id=msg.agent_id, t=float(msg.t))

    def log_estimate(self, agent_id, t, p, q, cov=None, frame: str = "own", **_) -> None:
        """A whole estimated trajectory (after a run) as PosesInFrame, at most
        MAX_TRAJECTORY_POSES of them (evenly thinned)."""
        ch = self._wanted(fx.agent_topic(agent_id, "path"), PosesInFrameChannel)
        t, p, q = np.asarray(t, float), np.asarray(p, float).reshape(-1, 3), np.asarray(q, float).reshape(-1, 4)
        if ch is None or not len(t):
            return
        idx = np.unique(np.linspace(0, len(t) - 1, min(len(t), MAX_TRAJECTORY_POSES)).astype(int))
        self._log(ch, PosesInFrame(timestamp=_stamp(t[-1]), frame_id=agent_frame(agent_id),
                                   poses=[_pose(p[i], q[i]) for i in idx]))

    # -- lifetime -----------------------------------------------------------------------------
    def flush(self) -> None:
        pass

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.server.stop()
        except Exception as exc:  # a stopped view never fails the run
            log.warning("foxglove: stopping %s: %s", self.url, exc)

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def add_foxglove_arg(parser: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT]``: serve the live view (port 8765 when given without a value)."""
    parser.add_argument("--foxglove", nargs="?", type=int, const=DEFAULT_PORT, default=None, metavar="PORT",
                        help=f"serve a live Foxglove view over WebSocket on 127.0.0.1:PORT (default {DEFAULT_PORT}; "
                             "open ws://127.0.0.1:PORT in Foxglove)")


def view_from_args(args: argparse.Namespace, name: str, agents=()) -> FoxgloveView | None:
    """The FoxgloveView asked for by ``--foxglove`` (None without it); the command prints its URL."""
    port = getattr(args, "foxglove", None)
    if port is None:
        return None
    if not 0 <= port < 65536:
        raise ValueError(f"--foxglove {port}: not a TCP port")
    try:
        view = FoxgloveView(port, name=name, agents=agents)
    except Exception as exc:  # a busy port: one line, not a traceback
        raise ValueError(f"--foxglove {port}: cannot serve: {exc}") from exc
    log.info("%s: Foxglove live view on %s", name, view.url)
    return view
