"""One agent as a Zenoh process: source -> AgentPipeline -> publish; peers -> fusion sink.

Zenoh wiring only, no estimation math. Threads:

* main thread: reads the source (paced at real time x ``speed``, or as fast as
  possible), drives the estimator through :class:`agent.pipeline.AgentPipeline` (the
  same stepping as ``zenvio run``, so trajectories are identical), publishes state
  summaries, keyframes and non-overlapping history windows at configured rates, each
  built by zenvio.agent.shares (the same builders as the cooperative variants);
* worker thread: everything that arrives — the zenoh callbacks only enqueue (no zenoh
  calls inside callbacks, ARCHITECTURE.md "Zenoh") — decoded here, handed to the :class:`PeerSink`,
  membership updated from liveliness, history / feature-history queries answered.

Malformed payloads are refused, counted per (sender key, reason), logged once; so are
well-formed ones from the wrong sender or with implausible values (zenvio.protocol.plausibility:
the body's agent id against the key, the session epoch, sequence jumps, sensor times, quaternions,
standard deviations, ids). Every message this node publishes carries its session ``epoch``.
The cooperative variants' side (shares, their assembly, hub history) is agent/node_fusion.py.
"""
from __future__ import annotations

import logging
import queue
import resource
import threading
import time
import zlib
from collections import defaultdict, deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from zenvio.agent.estimator import state as sh
from zenvio.agent.frontend import FrontendOptions, Tracker
from zenvio.agent.pipeline import AgentPipeline, AgentRun, imu_slices
from zenvio.agent.shares import WindowPublisher, WindowRecorder, keyframe, state_summary
from zenvio.geometry.camera import undistort
from zenvio.geometry.so3 import rot_to_quat
from zenvio.lifecycle import EventLog, RejectLog
from zenvio.protocol import codec, keys, messages, sensor_images
from zenvio.protocol.codec import ProtocolError
from zenvio.protocol.plausibility import Implausible, SenderGuard, check_sender
from zenvio.protocol.traffic import BandwidthMeter, encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config
from zenvio.sensors import ImuData

log = logging.getLogger(__name__)


@dataclass
class NodeOptions:
    """fleet / agent_id: key chunks; speed: source pacing (1 = real time, None = as fast
    as possible); *_hz: publication rates in sensor time (0 = never); window_s: the longest
    a non-overlapping history window runs (one also goes out before an unsent clone would
    leave the sliding window, so the windows hold every frame); wait_peers: other agents to wait for (via
    liveliness) before the source starts, at most wait_timeout_s; linger_s: stay up after
    the source ends so that peers get the last messages and queries are answered.

    Cooperative variants only (run_cooperative_source; state_hz / keyframe_hz / window_s
    do not apply to them): share_hz: share rate in sensor time; drop_prob: probability
    of dropping each incoming peer state / keyframe / window message (draws seeded by
    impair_seed, see Impairment); delay_ms: sensor time between a peer's share and its
    first use; max_lead_s: lockstep, at most this far ahead (sensor time) of the live
    peers (0 = off), waiting at most lead_timeout_s (wall) for a silent peer;
    hub_history_s: dc-full-history asks the hub for matching history this often (sensor
    time, 0 = never; zenvio.agent.node_fusion.HubHistoryClient); serve_keyframe_history: keep
    the published keyframes (max_history_windows of them) and answer ``?kind=keyframe``
    history queries (capability keys.KEYFRAME_HISTORY_CAPABILITY: the hub recovers the
    keyframes it missed while down)."""

    fleet: str = "default"
    agent_id: str = "0"
    variant: str = "indp"
    speed: float | None = 1.0
    state_hz: float = 2.0
    keyframe_hz: float = 2.0
    window_s: float = 1.0
    wait_peers: int = 0
    wait_timeout_s: float = 20.0
    linger_s: float = 0.5
    max_history_windows: int = 10000
    software_version: str = "0.1.0"
    publish_sensors: bool = False
    sensors_from_zenoh: bool = False
    idle_timeout_s: float = 2.0
    # Cooperative variants (zenvio.agent.fusion): see run_cooperative_source.
    share_hz: float = 1.4
    drop_prob: float = 0.0
    delay_ms: float = 0.0
    impair_seed: int = 0
    max_lead_s: float = 0.0
    lead_timeout_s: float = 3.0
    hub_history_s: float = 1.0
    serve_keyframe_history: bool = True

    def __post_init__(self):
        keys.validate_name(self.fleet, "fleet")
        keys.validate_name(self.agent_id, "agent id")
        if self.speed is not None and not self.speed > 0:
            raise ValueError(f"speed {self.speed!r}: must be > 0 (or None for as fast as possible)")
        for name in ("state_hz", "keyframe_hz", "window_s", "wait_timeout_s", "linger_s", "idle_timeout_s",
                     "share_hz", "delay_ms", "max_lead_s", "lead_timeout_s", "hub_history_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} {getattr(self, name)!r}: must be >= 0")
        if not 0.0 <= self.drop_prob < 1.0:
            raise ValueError(f"drop_prob {self.drop_prob!r}: must be in [0, 1)")


class PeerSink(Protocol):
    """What the fusion layer receives from other agents (and the hub)."""

    def on_state(self, msg: messages.StateSummary) -> None: ...
    def on_keyframe(self, msg: messages.Keyframe) -> None: ...
    def on_window(self, msg: messages.HistoryWindow) -> None: ...
    def on_info(self, msg: messages.AgentInfo) -> None: ...
    def on_merge(self, msg: messages.MergeResult) -> None: ...
    def on_membership(self, role: str, member_id: str, joined: bool) -> None: ...


class PeerInbox:
    """Default sink: keeps the latest message per (agent, type) and counts, thread-safe.
    The cooperative fusion layer replaces it (or reads from it)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], object] = {}
        self.counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))

    def _put(self, kind: str, msg) -> None:
        with self.lock:
            self.latest[(msg.agent_id if hasattr(msg, "agent_id") else msg.hub_id, kind)] = msg
            self.counts[getattr(msg, "agent_id", getattr(msg, "hub_id", "?"))][kind] += 1

    def on_state(self, msg): self._put("StateSummary", msg)
    def on_keyframe(self, msg): self._put("Keyframe", msg)
    def on_window(self, msg): self._put("HistoryWindow", msg)
    def on_info(self, msg): self._put("AgentInfo", msg)
    def on_merge(self, msg): self._put("MergeResult", msg)
    def on_membership(self, role, member_id, joined): pass

    def snapshot_counts(self) -> dict:
        with self.lock:
            return {a: dict(c) for a, c in self.counts.items()}


_SINK_METHOD = {"StateSummary": "on_state", "Keyframe": "on_keyframe", "HistoryWindow": "on_window",
                "AgentInfo": "on_info", "MergeResult": "on_merge"}


class Impairment:
    """Drops incoming peer fusion messages (state, keyframe, window) with probability p.

    The draw for the n-th message of one kind from one sender comes from a Generator
    seeded with (seed, receiver, sender, kind, n): the same run drops the same messages,
    whatever the thread timing. Control messages (AgentInfo, MergeResult) are not dropped.
    """

    KINDS = ("StateSummary", "Keyframe", "HistoryWindow")

    def __init__(self, p: float, seed: int, receiver: str):
        self.p, self.seed, self._crc = float(p), int(seed), zlib.crc32
        self.receiver = self._crc(str(receiver).encode())
        self._n: dict[tuple[str, str], int] = defaultdict(int)
        self.seen: dict[str, int] = defaultdict(int)
        self.dropped: dict[str, int] = defaultdict(int)

    @property
    def active(self) -> bool:
        return self.p > 0

    def drops(self, sender: str, kind: str) -> bool:
        if self.p <= 0 or kind not in self.KINDS:
            return False
        n = self._n[(sender, kind)]
        self._n[(sender, kind)] = n + 1
        u = np.random.default_rng([self.seed, self.receiver, self._crc(sender.encode()),
                                   self.KINDS.index(kind), n]).random()
        self.seen[kind] += 1
        if u < self.p:
            self.dropped[kind] += 1
            return True
        return False

    def report(self) -> dict:
        return {"drop_prob": self.p, "seen": dict(self.seen), "dropped": dict(self.dropped),
                "dropped_total": int(sum(self.dropped.values()))}


class LatestSlot:
    """A one-item, latest-wins hand-over from a zenoh callback to the main thread: a put
    over an item not yet taken replaces it and counts it as ``superseded``. Thread-safe;
    never holds more than one item, so a fast image stream cannot queue without bound."""

    def __init__(self):
        self._lock = threading.Lock()
        self._item = None
        self.received = 0
        self.superseded = 0

    def put(self, item) -> None:
        with self._lock:
            self.received += 1
            if self._item is not None:
                self.superseded += 1
            self._item = item

    def take(self):
        with self._lock:
            item, self._item = self._item, None
            return item


class AgentNode:
    """The Zenoh side of one agent. Use as a context manager (the session is always closed)."""

    def __init__(self, options: NodeOptions, zenoh_options: ZenohOptions, sink: PeerSink | None = None,
                 events: EventLog | None = None, info: messages.AgentInfo | None = None, live=None):
        self.options = options
        self.zenoh_options = zenoh_options
        self.sink = sink if sink is not None else PeerInbox()
        self.events = events or EventLog(None)
        self.meter = BandwidthMeter()
        self.rejects = RejectLog(log, f"agent {options.agent_id}")
        self.epoch = messages.new_epoch()  # this run's session epoch: in every message published
        self.guard = SenderGuard()  # who sent what, per (sender, epoch): zenvio.protocol.plausibility
        self.members: dict[tuple[str, str], float] = {}  # (role, id) -> monotonic join time
        self.members_lock = threading.Condition()
        self.info = info or messages.AgentInfo(options.agent_id, "agent", options.software_version,
                                            ["state", "keyframe", "window", "history"], None, options.variant)
        if not self.info.epoch:
            self.info.epoch = self.epoch
        if options.serve_keyframe_history and keys.KEYFRAME_HISTORY_CAPABILITY not in self.info.capabilities:
            self.info.capabilities.append(keys.KEYFRAME_HISTORY_CAPABILITY)
        self.history: deque[messages.HistoryWindow] = deque(maxlen=options.max_history_windows)
        self.keyframe_history: deque[messages.Keyframe] = deque(maxlen=options.max_history_windows)
        self.history_lock = threading.Lock()
        self._inbox: queue.Queue = queue.Queue(maxsize=10000)
        self.sensor_inbox: queue.Queue = queue.Queue()  # unbounded: sensor data is never dropped
        # raw images (sensors/image, image_raw): latest wins, the ones the agent cannot keep up with
        # are dropped and counted (run_zenoh_source); sensor_wake: something arrived
        self.image_slot = LatestSlot()
        self.sensor_wake = threading.Event()
        self._stop = threading.Event()
        self._session = None
        self._decls: list = []
        self._worker: threading.Thread | None = None
        self._publishers: dict[str, object] = {}
        self._want_info = threading.Event()
        self.last_merge: messages.MergeResult | None = None  # the hub's latest (hub/service/merge_trigger.py)
        # a live view (zenvio.protocol.foxglove_live.FoxgloveView or None): the latest pose, the
        # published summaries' SLAM points and the merges heard are logged to it (never blocks)
        self.live = live
        self._live_failed = False
        self._last_pose: tuple | None = None
        self.impairment = Impairment(options.drop_prob, options.impair_seed, options.agent_id)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def start(self) -> None:
        o = self.options
        self._session = zenoh.open(build_config(self.zenoh_options))
        s = self._session
        remote = zenoh.Locality.REMOTE
        # Subscribers and the queryable first, the liveliness token last: a peer that sees
        # our token can rely on our subscribers being declared.
        self._decls.append(s.declare_subscriber(keys.all_agents_key(o.fleet), self._on_sample, allowed_origin=remote))
        self._decls.append(s.declare_subscriber(keys.hub_key(o.fleet, "merge"), self._on_sample, allowed_origin=remote))
        self._decls.append(s.declare_queryable(keys.agent_history_key(o.fleet, o.agent_id), self._on_query, complete=True))
        for topic, kind in keys.AGENT_TOPICS.items():
            self._publishers[kind] = s.declare_publisher(
                keys.agent_key(o.fleet, o.agent_id, topic), encoding=encoding_for(kind),
                congestion_control=zenoh.CongestionControl.DROP)
        if o.sensors_from_zenoh:
            self._decls.append(s.declare_subscriber(keys.sensor_key(o.fleet, o.agent_id, "*"), self._on_sensor))
        if o.publish_sensors:
            for channel, kind in keys.SENSOR_CHANNELS.items():
                # Sensor streams are reliable and blocking: a lost IMU batch would change the estimate.
                self._publishers[kind] = s.declare_publisher(
                    keys.sensor_key(o.fleet, o.agent_id, channel), encoding=encoding_for(kind),
                    congestion_control=zenoh.CongestionControl.BLOCK)
        self._decls.append(s.liveliness().declare_subscriber(keys.alive_all_key(o.fleet), self._on_liveliness, history=True))
        self._token = s.liveliness().declare_token(keys.alive_key(o.fleet, "agent", o.agent_id))
        self._worker = threading.Thread(target=self._work, name=f"zenvio-node-{o.agent_id}", daemon=True)
        self._worker.start()
        self._want_info.set()
        self.events.emit("ready", id=o.agent_id)

    def close(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._inbox.put(None)
            self._worker.join(timeout=5.0)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        self.events.emit("closed", id=self.options.agent_id)

    # ------------------------------------------------------------------ callbacks: enqueue only
    def _enqueue(self, item) -> None:
        try:
            self._inbox.put_nowait(item)
        except queue.Full:
            self.rejects.refuse("inbox", ProtocolError("inbox full, dropped", reason="overload"))

    def _on_sample(self, sample) -> None:
        self._enqueue(("sample", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_sensor(self, sample) -> None:
        key = str(sample.key_expr)
        if key.rsplit("/", 1)[-1] in keys.IMAGE_CHANNELS:
            att = sample.attachment
            self.image_slot.put((key, sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                                 time.time_ns()))
        else:
            self.sensor_inbox.put((key, sample.payload.to_bytes()))
        self.sensor_wake.set()

    def _on_liveliness(self, sample) -> None:
        self._enqueue(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _on_query(self, query) -> None:
        self._enqueue(("query", query))

    # ------------------------------------------------------------------ worker thread
    def _work(self) -> None:
        while True:
            if self._want_info.is_set():
                self._want_info.clear()
                self.publish(self.info)
            try:
                item = self._inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            if item is None:
                return
            try:
                if item[0] == "sample":
                    self._handle_sample(item[1], item[2])
                elif item[0] == "alive":
                    self._handle_alive(item[1], item[2])
                elif item[0] == "query":
                    self._handle_query(item[1])
            except Exception as exc:  # a node stays alive through bad input
                self.rejects.refuse(str(item[1]) if len(item) > 1 else "?", exc)

    def _handle_sample(self, key: str, payload: bytes) -> None:
        kind = keys.message_type_for_key(key)
        if kind is None:
            self.rejects.refuse(key, ProtocolError(f"no message type for key {key}", reason="type"))
            return
        parsed = keys.parse_key(key)
        sender = parsed.member
        if parsed.fleet != self.options.fleet:
            self.rejects.refuse(key, Implausible(f"a key of fleet {parsed.fleet!r}", "sender_mismatch"))
            return
        if sender == self.options.agent_id:
            return  # our own id from elsewhere (a replay of our earlier run): not a peer
        if self.impairment.drops(sender, kind):
            return  # lost in the (simulated) network: never received, not metered
        self.meter.received(kind, len(payload))
        try:
            msg = codec.decode(kind, payload)
        except ProtocolError as exc:
            self.rejects.refuse(key, exc)
            return
        try:  # the sender (body against key), its epoch, sequence, times and values
            own = self._last_pose
            self.guard.admit(msg, sender, own_t=float(own[0]) if own is not None else None)
        except ProtocolError as exc:
            self.rejects.refuse(key, exc)
            return
        if kind == "MergeResult" and (self.last_merge is None or msg.seq >= self.last_merge.seq):
            self.last_merge = msg
        if kind == "MergeResult" and self.live is not None:
            self._to_live("log_merge", msg)
        getattr(self.sink, _SINK_METHOD[kind])(msg)

    def _handle_alive(self, key: str, joined: bool) -> None:
        try:
            parsed = keys.parse_key(key)
        except ValueError as exc:
            self.rejects.refuse(key, exc)
            return
        if parsed.fleet != self.options.fleet:
            self.rejects.refuse(key, Implausible(f"a token of fleet {parsed.fleet!r}", "sender_mismatch"))
            return
        member = (parsed.topic, parsed.member)
        if member == ("agent", self.options.agent_id):
            return
        with self.members_lock:
            if joined:
                self.members[member] = time.monotonic()
            else:
                self.members.pop(member, None)
            self.members_lock.notify_all()
        self.events.emit("join" if joined else "leave", role=parsed.topic, id=parsed.member)
        self.sink.on_membership(parsed.topic, parsed.member, joined)
        if joined:
            self._want_info.set()  # so the newcomer learns who we are

    def _handle_query(self, query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            schema = str(query.encoding)
            if schema.endswith("FeatureHistoryRequest"):
                req = codec.decode("FeatureHistoryRequest", payload)
                reply = self.feature_history(req)
                data = codec.encode(reply)
                query.reply(query.key_expr, data, encoding=encoding_for("FeatureHistoryResponse"))
                self.meter.sent("FeatureHistoryResponse", len(data))
            elif query.parameters.get("kind") == "keyframe" and self.options.serve_keyframe_history:
                req = codec.decode("HistoryRequest", payload)
                with self.history_lock:
                    kfs = [k for k in self.keyframe_history if req.t_start <= k.t <= req.t_end]
                for kf in kfs:
                    data = codec.encode(kf)
                    query.reply(query.key_expr, data, encoding=encoding_for("Keyframe"))
                    self.meter.sent("Keyframe(query)", len(data))
            else:
                req = codec.decode("HistoryRequest", payload)
                for window in self.windows_between(req.t_start, req.t_end):
                    data = codec.encode(window)
                    query.reply(query.key_expr, data, encoding=encoding_for("HistoryWindow"))
                    self.meter.sent("HistoryWindow(query)", len(data))
        except ProtocolError as exc:
            self.rejects.refuse(str(query.key_expr), exc)
            query.reply_err(str(exc))
        finally:
            query.drop()

    # ------------------------------------------------------------------ history served to peers
    def windows_between(self, t_start: float, t_end: float) -> list[messages.HistoryWindow]:
        with self.history_lock:
            return [w for w in self.history if w.t_end >= t_start and w.t_start <= t_end]

    def feature_history(self, req: messages.FeatureHistoryRequest) -> messages.FeatureHistoryResponse:
        """Observations of ``req.track_ids`` (all if empty) at times in [t_start, t_end],
        from the history windows kept (max_history_windows)."""
        ts, ids, uvs = [], [], []
        for w in self.windows_between(req.t_start, req.t_end):
            if len(w.obs_clone) == 0:
                continue
            t = w.clone_t[w.obs_clone]
            mask = (t >= req.t_start) & (t <= req.t_end)
            if len(req.track_ids):
                mask &= np.isin(w.obs_track_ids, req.track_ids)
            ts.append(t[mask]); ids.append(w.obs_track_ids[mask]); uvs.append(w.obs_uv[mask])
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)
        return messages.FeatureHistoryResponse(self.options.agent_id, req.request_id, cat(ts, (0,)),
                                            cat(ids, (0,)).astype(np.int64), cat(uvs, (0, 2)))

    # ------------------------------------------------------------------ publishing (main thread)
    def publish(self, msg) -> int:
        kind = codec.kind_of(msg)
        if hasattr(msg, "epoch") and not msg.epoch:
            msg.epoch = self.epoch  # (the builders are given it; anything else gets it here)
        data = codec.encode(msg)
        pub = self._publishers.get(kind)
        if pub is None:
            raise ValueError(f"this node does not publish {kind}")
        pub.put(data)
        self.meter.sent(kind, len(data))
        if kind == "StateSummary" and self.live is not None:
            self._to_live("log_state", msg)
        if kind == "Keyframe" and self.options.serve_keyframe_history:
            with self.history_lock:
                self.keyframe_history.append(msg)
        return len(data)

    def add_history_window(self, window: messages.HistoryWindow) -> None:
        """Keep ``window`` for history / feature-history queries (oldest dropped beyond
        max_history_windows)."""
        with self.history_lock:
            self.history.append(window)

    def wait_for_sensor_subscribers(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block until someone subscribes to our sensor streams (a recorder), or timeout."""
        pub = self._publishers["SensorInit"]
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            if time.monotonic() > deadline or (stop is not None and stop.is_set()):
                return False
            time.sleep(0.02)
        return True

    def agents_alive(self) -> set[str]:
        with self.members_lock:
            return {m for (role, m) in self.members if role == "agent"}

    def wait_for_agents(self, n: int, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block until at least ``n`` other agents are alive (liveliness), or timeout."""
        deadline = time.monotonic() + timeout_s
        with self.members_lock:
            while len({m for (r, m) in self.members if r == "agent"}) < n:
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self.members_lock.wait(min(left, 0.1))
        return True

    def query_feature_history(self, agent_id: str, req: messages.FeatureHistoryRequest, timeout_s: float = 2.0):
        """Ask another agent's history queryable (main / user thread only)."""
        key = keys.agent_history_key(self.options.fleet, agent_id)
        replies = self._session.get(key, payload=codec.encode(req), encoding=encoding_for("FeatureHistoryRequest"),
                                    timeout=timeout_s)
        out = []
        for r in replies:
            if r.ok is not None:
                out.append(codec.decode("FeatureHistoryResponse", r.ok.payload.to_bytes()))
        return out

    def query_history(self, agent_id: str, req: messages.HistoryRequest, timeout_s: float = 2.0):
        key = keys.agent_history_key(self.options.fleet, agent_id)

        # every reply comes on the same key: the default consolidation would keep only the last
        replies = self._session.get(key, payload=codec.encode(req), encoding=encoding_for("HistoryRequest"),
                                    consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        out = []
        for r in replies:
            if r.ok is None:
                continue
            w = codec.decode("HistoryWindow", r.ok.payload.to_bytes())
            try:
                check_sender(w, agent_id)  # its history queryable answers with its own windows only
            except ProtocolError as exc:
                self.rejects.refuse(key, exc)
                continue
            out.append(w)
        return out

    def report(self, seconds: float) -> dict:
        counts = self.sink.snapshot_counts() if hasattr(self.sink, "snapshot_counts") else {}
        out = {"bandwidth": self.meter.report(seconds), "received": counts,
               "rejected": dict(self.rejects.counts), "rejected_total": self.rejects.total,
               "rejected_by_reason": self.rejected_by_reason(), "epoch": self.epoch,
               "peer_epochs": dict(self.guard.epochs), "peer_new_epochs": dict(self.guard.new_epochs),
               "agents_alive": sorted(self.agents_alive()), "merge": self.merge_report()}
        if self.impairment.active:
            out["impairment"] = self.impairment.report()
        if hasattr(self.sink, "stats_report"):
            out["shares"] = self.sink.stats_report()
        return out

    def rejected_by_reason(self) -> dict[str, int]:
        """The refusals summed per reason over the senders' keys (RejectLog counts key|reason)."""
        out: dict[str, int] = defaultdict(int)
        for tag, n in dict(self.rejects.counts).items():
            out[tag.rsplit("|", 1)[-1]] += n
        return dict(out)

    @property
    def last_pose(self) -> tuple | None:
        """(t, q_ItoG, p_IinG) of the latest frame (set by the source loops, also logged to ``live``)."""
        return self._last_pose

    @last_pose.setter
    def last_pose(self, pose: tuple | None) -> None:
        self._last_pose = pose
        if self.live is not None and pose is not None:
            self._to_live("log_pose", self.options.agent_id, pose[0], pose[2], pose[1])

    def log_peer_frames(self, t: float, frames: dict) -> None:
        """The peers' frames this agent aligned (own-frame cooperation) to the live view:
        {peer id: (R_peerToOwn (3, 3), p_peerInOwn (3,))}."""
        if self.live is not None and frames:
            Ts = {}
            for j, (R, p) in frames.items():
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, p
                Ts[j] = T
            self._to_live("log_peer_frames", self.options.agent_id, t, Ts)

    def _to_live(self, method: str, *args) -> None:
        """One call on the live view; a failing view is logged once and never stops the agent."""
        try:
            getattr(self.live, method)(*args)
        except Exception as exc:
            if not self._live_failed:
                self._live_failed = True
                log.warning("agent %s: live view %s failed: %s", self.options.agent_id, method, exc)

    def session_anchor(self) -> messages.SessionAnchor | None:
        """This agent's anchor in the hub's latest merged map (MergeResult.anchors, schema 5):
        T_AtoSession at its newest merged keyframe, of this run's epoch; None before the hub's
        first CM refinement (or after a 4-dof-only merge)."""
        m = self.last_merge
        for a in (m.anchors if m is not None else []):
            if a.agent_id == self.options.agent_id and a.epoch in (0, self.epoch):
                return a
        return None

    def session_pose(self, q_ItoG: np.ndarray, p_IinG: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """An own-frame pose (q xyzw (4,), p (3,)) in the session (merged-map) frame through
        the session anchor -> (q_ItoSession, p_IinSession), or None without an anchor."""
        a = self.session_anchor()
        if a is None:
            return None
        R = Rotation.from_quat(a.q_AtoSession)
        return (R * Rotation.from_quat(q_ItoG)).as_quat(), R.apply(p_IinG) + a.p_AinSession

    def merge_report(self) -> dict | None:
        """This agent's transform into the common (root) frame from the hub's latest
        MergeResult: {"hub", "seq", "root", "merged", "q_AtoRoot", "p_AinRoot", "std"}, and
        with a session anchor "session": {"t_anchor", "q_AtoSession", "p_AinSession", "std",
        and the latest pose "t", "p_IinSession", "q_ItoSession"}."""
        m = self.last_merge
        if m is None:
            return None
        out = {"hub": m.hub_id, "seq": m.seq, "root": m.root_agent, "merged": False}
        a = self.session_anchor()
        if a is not None:
            ses = {"t_anchor": a.t, "q_AtoSession": a.q_AtoSession.tolist(), "p_AinSession": a.p_AinSession.tolist(),
                   "std": np.sqrt(np.clip(np.diag(a.covariance), 0, None)).tolist()}
            if self.last_pose is not None:
                t, q, p = self.last_pose
                qs, ps = self.session_pose(q, p)
                ses.update(t=t, p_IinSession=ps.tolist(), q_ItoSession=qs.tolist())
            out["session"] = ses
        for tr in m.transforms:
            if tr.agent_id == self.options.agent_id:
                out.update(merged=True, q_AtoRoot=tr.q_AtoRoot.tolist(), p_AinRoot=tr.p_AinRoot.tolist(),
                           std=np.sqrt(np.clip(np.diag(tr.covariance), 0, None)).tolist())
                if self.last_pose is not None:  # the latest pose in the common (root) frame
                    t, q, p = self.last_pose
                    R = Rotation.from_quat(tr.q_AtoRoot)
                    out.update(t=t, p_IinRoot=(R.apply(p) + tr.p_AinRoot).tolist(),
                               q_ItoRoot=(R * Rotation.from_quat(q)).as_quat().tolist())
        return out


# ====================================================================== source driving


class Pacer:
    """Releases sensor time t at wall time start + (t - t0) / speed (speed None: never waits)."""

    def __init__(self, speed: float | None, stop: threading.Event):
        self.speed, self.stop = speed, stop
        self._t0 = self._wall0 = None

    def wait_until(self, t: float) -> bool:
        if self._t0 is None:
            self._t0, self._wall0 = t, time.monotonic()
        if self.speed is None:
            return not self.stop.is_set()
        due = self._wall0 + (t - self._t0) / self.speed
        while True:
            left = due - time.monotonic()
            if self.stop.is_set():
                return False
            if left <= 0:
                return True
            self.stop.wait(min(left, 0.1))


class _Rate:
    """True once per 1/hz of sensor time (hz 0: never)."""

    def __init__(self, hz: float):
        self.period = 1.0 / hz if hz > 0 else None
        self.next_t = None

    def due(self, t: float) -> bool:
        if self.period is None:
            return False
        if self.next_t is None or t >= self.next_t - 1e-9:
            self.next_t = t + self.period if self.next_t is None else max(self.next_t + self.period, t)
            return True
        return False


class _Outputs:
    """What a non-cooperative agent publishes after each processed frame, through the one
    builder of each message (zenvio.agent.shares): summaries and keyframes at their rates
    (sensor time), and windows every window_s that also go out before an unsent clone would
    leave the sliding window (so they hold every frame)."""

    def __init__(self, node: AgentNode, pipeline, calibration):
        o = node.options
        self.node, self.pipeline, self.calibration = node, pipeline, calibration
        self.state_rate, self.kf_rate = _Rate(o.state_hz), _Rate(o.keyframe_hz)
        self.seq = 0
        self.recorder = WindowRecorder()
        self.windows = WindowPublisher(o.agent_id, o.window_s) if o.window_s > 0 else None

    def after_frame(self, k: int, imu, frame, last: bool) -> None:
        o, node, est = self.node.options, self.node, self.pipeline.estimator
        st = est.st
        if st is None:  # not initialized yet (a static start): nothing to publish
            return
        pose = self.pipeline.last_pose()
        node.last_pose = (float(pose[0]), np.asarray(pose[1], float), np.asarray(pose[2], float))
        xy = undistort(self.calibration.camera, frame.uv)  # the estimator's own rule
        if st.clones:
            self.recorder.record(st, frame.track_ids, xy, imu)
        if self.state_rate.due(frame.t):
            node.publish(state_summary(o.agent_id, self.seq, st, node.epoch))
            self.seq += 1
        if self.kf_rate.due(frame.t):
            node.publish(keyframe(o.agent_id, k, pose, frame.track_ids, xy, frame.descriptors, node.epoch))
        if self.windows is not None and self.windows.due(st, est.opts.num_clones, last):
            self.flush_window()

    def flush_window(self) -> None:
        st = self.pipeline.estimator.st
        if self.windows is None or st is None:
            return
        w = self.windows.take(self.recorder.window(self.node.options.agent_id, self.windows.next_id, st,
                                                   self.node.epoch))
        if w is not None:
            self.node.add_history_window(w)
            self.node.publish(w)


def run_source(node: AgentNode, sensors, stop: threading.Event, progress=None) -> dict:
    """Drive one agent's sensors through AgentPipeline, paced, publishing as configured
    (and, with ``publish_sensors``, its raw sensor stream for recording / replay).

    Returns {"run": AgentRun, "seconds": sensor time covered, "frames_done", "frames_total"}.
    """

    o = node.options
    aid = o.agent_id
    pipeline = AgentPipeline(o.variant, sensors.calibration, sensors.initial)
    frames = sensors.frames
    frame_times = np.array([f.t for f in frames])
    pacer = Pacer(o.speed, stop)
    out = _Outputs(node, pipeline, sensors.calibration)
    if o.publish_sensors:
        if sensors.initial is None:
            raise ValueError("--publish-sensors: this source has no initial state to announce (SensorInit carries "
                             "one); a dataset's sensors go on the wire with issue #22's live publisher")
        node.publish(messages.SensorInit(aid, sensors.calibration, sensors.initial, sensors.frame_mode))
    wall0 = time.perf_counter()
    done = 0
    for k, (imu, frame) in enumerate(zip(imu_slices(sensors.imu, frame_times), frames)):
        if not pacer.wait_until(frame.t):
            break
        if o.publish_sensors:
            node.publish(messages.ImuSamples(aid, k, imu))
            node.publish(messages.CameraObservations(aid, k, frame))
        pipeline.process_frame(imu, frame)
        done = k + 1
        out.after_frame(k, imu, frame, last=k == len(frames) - 1)
        if progress is not None:
            progress(k + 1, len(frames))
    out.flush_window()
    wall_s = time.perf_counter() - wall0
    covered = float(frame_times[done - 1] - frame_times[0]) if done > 1 else 0.0
    run = AgentRun(sensors.agent_id, o.variant, pipeline.estimates(), np.asarray(pipeline.frame_time_s),
                   wall_s, covered, pipeline.counters)
    return {"run": run, "seconds": covered, "frames_done": done, "frames_total": len(frames)}


def _ms_stats(values) -> dict:
    """n, mean, p50, p95, max of a list of milliseconds (n 0: none)."""
    if not values:
        return {"n": 0}
    a = np.asarray(values, float)
    return {"n": len(a), "mean": float(a.mean()), "p50": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


class _LiveImages:
    """Raw images from Zenoh through the front-end (run_zenoh_source): what was tracked,
    what was dropped by reason, how long it took. Every image the callback handed over is
    tracked or dropped exactly once: received == tracked + sum(dropped)."""

    def __init__(self, frontend: FrontendOptions | None = None):
        self.frontend = frontend or FrontendOptions()
        self.tracker: Tracker | None = None
        self.tracked = 0
        self.dropped: dict[str, int] = defaultdict(int)
        self.tracks: list[int] = []
        self.track_ms: list[float] = []
        self.receive_ms: list[float] = []     # publish (attachment) -> callback
        self.estimate_ms: list[float] = []    # publish (attachment) -> estimator updated
        self.local_ms: list[float] = []       # callback -> estimator updated (no clock sync needed)
        self.last_t: float | None = None
        self.inbox_max = 0

    def report(self, slot: LatestSlot) -> dict:
        dropped = {k: v for k, v in self.dropped.items() if v}
        if slot.superseded:
            dropped["superseded"] = slot.superseded
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
        return {"received": slot.received, "tracked": self.tracked, "dropped": sum(dropped.values()),
                "dropped_by_reason": dropped,
                "tracks_per_frame_mean": float(np.mean(self.tracks)) if self.tracks else 0.0,
                "track_ms": _ms_stats(self.track_ms),
                "latency_publish_to_receive_ms": _ms_stats(self.receive_ms),
                "latency_publish_to_estimate_ms": _ms_stats(self.estimate_ms),
                "latency_receive_to_estimate_ms": _ms_stats(self.local_ms),
                "images_pending_max": 1, "sensor_inbox_max": self.inbox_max, "peak_rss_mb": rss_mb}


def run_zenoh_source(node: AgentNode, stop: threading.Event, progress=None,
                     frontend: FrontendOptions | None = None) -> dict:
    """Take this agent's sensors from Zenoh (zv/<fleet>/agent/<id>/sensors/*: a live device,
    ``zenvio publish-sensors`` or ``zenvio replay``), process each frame on arrival with the
    IMU samples received up to and at its time, publish as configured. Ends
    ``idle_timeout_s`` after the last sensor message (or on ``stop``); waits at most
    ``wait_timeout_s`` for the first one.

    Two kinds of device: one that tracks itself (sensors/init + camera: CameraObservations)
    and one that sends raw images (sensors/calibration once and again now and then, then
    image or image_raw, protocol/sensor_images.py), tracked here by the front-end at the
    pace they arrive. Images go through a latest-wins slot (AgentNode.image_slot): one the
    agent could not take before the next arrived is dropped ("superseded"), as are images
    before the calibration, undecodable ones, ones of the wrong size and ones not after the
    last tracked; the IMU is kept in full (an unbounded queue, as before), so the frame
    after a drop integrates the whole gap. The result's "images" has the counts and
    latencies (_LiveImages.report).
    """

    o = node.options
    pipeline = out = calibration = None
    agent_num = None
    pend_t, pend_g, pend_a = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    first_t = last_t = None
    done = 0
    live = _LiveImages(frontend)
    wall0 = time.perf_counter()
    last_msg = time.monotonic()

    def step(imu_until: float, frame, frame_id: int) -> None:
        nonlocal pend_t, pend_g, pend_a, first_t, last_t, done
        n = int(np.searchsorted(pend_t, imu_until, side="right"))
        imu = ImuData(pend_t[:n], pend_g[:n], pend_a[:n])
        pend_t, pend_g, pend_a = pend_t[n:], pend_g[n:], pend_a[n:]
        pipeline.process_frame(imu, frame)
        out.after_frame(int(frame_id), imu, frame, last=False)
        first_t = frame.t if first_t is None else first_t
        last_t = frame.t
        done += 1
        if progress is not None:
            progress(done, 0)

    def on_message(key: str, payload: bytes) -> None:
        nonlocal pipeline, out, calibration, pend_t, pend_g, pend_a
        kind = keys.message_type_for_key(key)
        try:
            msg = codec.decode(kind, payload) if kind else None
        except ProtocolError as exc:
            node.rejects.refuse(key, exc)
            return
        if msg is None:
            return
        try:
            check_sender(msg, keys.parse_key(key).member)  # the body's agent id is the key's
        except ProtocolError as exc:
            node.rejects.refuse(key, exc)
            return
        node.meter.received(kind, len(payload))
        if isinstance(msg, (messages.SensorInit, messages.SensorCalibration)):
            if pipeline is None:
                calibration = msg.calibration
                initial = msg.initial if isinstance(msg, messages.SensorInit) else None  # None: static start
                pipeline = AgentPipeline(o.variant, msg.calibration, initial)
                out = _Outputs(node, pipeline, calibration)
                live.tracker = Tracker(calibration.camera, live.frontend)
                node.info = messages.AgentInfo(o.agent_id, "agent", o.software_version, node.info.capabilities,
                                               calibration, o.variant, msg.frame_mode)
        elif isinstance(msg, messages.ImuSamples):
            imu = msg.imu
            pend_t = np.concatenate([pend_t, imu.t])
            pend_g = np.concatenate([pend_g, imu.gyro])
            pend_a = np.concatenate([pend_a, imu.accel])
        elif isinstance(msg, messages.CameraObservations):
            if pipeline is None:
                node.rejects.refuse(key, ProtocolError("camera frame before SensorInit", reason="order"))
                return
            step(msg.frame.t, msg.frame, msg.frame_id)

    def on_image(key: str, payload: bytes, attachment, recv_ns: int) -> None:
        if pipeline is None:
            live.dropped["no_calibration"] += 1
            return
        try:
            t_ns, img = sensor_images.decode_image(key.rsplit("/", 1)[-1], payload)
        except ProtocolError as exc:
            node.rejects.refuse(key, exc)
            live.dropped["undecodable"] += 1
            return
        node.meter.received("image", len(payload))
        cam = calibration.camera
        if img.shape != (cam.height, cam.width):
            live.dropped["size"] += 1
            node.rejects.refuse(key, ProtocolError(f"image {img.shape[1]}x{img.shape[0]}, the calibration's "
                                                   f"{cam.width}x{cam.height}", reason="size"))
            return
        t = t_ns * 1e-9
        if live.last_t is not None and t <= live.last_t:
            live.dropped["out_of_order"] += 1
            return
        live.last_t = t
        frame = live.tracker.track(t, img)
        live.track_ms.append(live.tracker.last.ms)
        live.tracks.append(len(frame.track_ids))
        step(t, frame, live.tracked)
        live.tracked += 1
        end_ns = time.time_ns()
        live.local_ms.append((end_ns - recv_ns) / 1e6)
        pub_ns = sensor_images.wall_from_attachment(attachment)
        if pub_ns is not None:
            live.receive_ms.append((recv_ns - pub_ns) / 1e6)
            live.estimate_ms.append((end_ns - pub_ns) / 1e6)

    while not stop.is_set():
        node.sensor_wake.clear()
        got = False
        live.inbox_max = max(live.inbox_max, node.sensor_inbox.qsize())
        while not stop.is_set():  # every IMU / calibration message first: an image needs the IMU before it
            try:
                key, payload = node.sensor_inbox.get_nowait()
            except queue.Empty:
                break
            got = True
            on_message(key, payload)
        item = node.image_slot.take()
        if item is not None:
            got = True
            on_image(*item)
        if got:
            last_msg = time.monotonic()
            continue
        timeout = o.wait_timeout_s if pipeline is None else o.idle_timeout_s
        if time.monotonic() - last_msg > timeout:
            break
        node.sensor_wake.wait(0.05)
    if node.image_slot.take() is not None:  # stopped with one image not taken
        live.dropped["shutdown"] += 1
    if out is not None:
        out.flush_window()
    wall_s = time.perf_counter() - wall0
    covered = float(last_t - first_t) if done > 1 else 0.0
    images = live.report(node.image_slot) if node.image_slot.received else None
    if pipeline is None:
        return {"run": None, "seconds": 0.0, "frames_done": 0, "frames_total": 0, "images": images}
    try:
        agent_num = int(o.agent_id)
    except ValueError:
        agent_num = -1
    run = AgentRun(agent_num, o.variant, pipeline.estimates(), np.asarray(pipeline.frame_time_s), wall_s, covered,
                   pipeline.counters)
    return {"run": run, "seconds": covered, "frames_done": done, "frames_total": done, "images": images}


def run_synthetic(node: AgentNode, duration_s: float, stop: threading.Event, rate_hz: float = 10.0,
                  seed: int = 0, progress=None, num_clones: int = 11) -> dict:
    """A trivial source for wiring tests: no estimator, a State whose pose random-walks (a
    clone per frame, the oldest dropped beyond ``num_clones``) and 20 random observations per
    frame, published as summaries, keyframes and windows at the node's rates through the same
    builders as a real agent (zenvio.agent.shares), paced like a sensor stream."""
    o = node.options
    rng = np.random.default_rng(seed)
    pacer = Pacer(o.speed, stop)
    state_rate, kf_rate = _Rate(o.state_hz), _Rate(o.keyframe_hz)
    st = sh.make_state(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 1e-4 * np.eye(15),
                       np.eye(3), np.zeros(3), 0.0)
    recorder = WindowRecorder()
    windows = WindowPublisher(o.agent_id, o.window_s) if o.window_s > 0 else None
    no_imu = ImuData(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    n = int(duration_s * rate_hz)
    seq = 0
    M = 20
    for k in range(n):
        t = k / rate_hz
        if not pacer.wait_until(t):
            break
        st.t = t
        st.imu.p_IinG = st.imu.p_IinG + rng.normal(scale=0.01, size=3)
        sh.augment_clone_inplace(st, t)
        if len(st.clones) > num_clones:
            sh.marginalize_inplace(st, next(iter(st.clones.values())).var)
        ids, uv = np.arange(k, k + M, dtype=np.int64), rng.normal(size=(M, 2))
        recorder.record(st, ids, uv, no_imu)
        if state_rate.due(t):
            node.publish(state_summary(o.agent_id, seq, st, node.epoch))
            seq += 1
        if kf_rate.due(t):
            i = st.imu_var.idx
            pose = (t, rot_to_quat(st.imu.R_ItoG), st.imu.p_IinG, sh.marginal(st, np.arange(i, i + 6)))
            node.publish(keyframe(o.agent_id, k, pose, ids, uv, rng.integers(0, 256, (M, 32), dtype=np.uint8),
                                  node.epoch))
        if windows is not None and windows.due(st, num_clones, last=k == n - 1):
            w = windows.take(recorder.window(o.agent_id, windows.next_id, st, node.epoch))
            if w is not None:
                node.add_history_window(w)
                node.publish(w)
        if progress is not None:
            progress(k + 1, n)
    return {"run": None, "seconds": duration_s, "frames_done": n, "frames_total": n}
