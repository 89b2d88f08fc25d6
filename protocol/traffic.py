"""Zenoh traffic accounting and MCAP record / replay.

* :class:`BandwidthMeter`: bytes and messages sent / received per message type.
* :func:`record`: subscribe to key expressions and write every sample to an MCAP file,
  one channel per key, with the protobuf schema (a FileDescriptorSet of
  messages.proto) on every zenvio channel, so ``mcap info``, Foxglove and rerun read it.
  Beside each raw message, channels in Foxglove's well-known schemas decoded from it
  (:func:`foxglove_of_sample`; topics in zenvio.protocol.foxglove_messages): a
  StateSummary's pose (PoseInFrame ``/foxglove/agent/<id>/pose``, frame "agent<id>") and
  SLAM points (PointCloud ``.../slam``), a Keyframe's pose (``.../keyframe``), a
  MergeResult's transforms root -> agent (FrameTransform ``/foxglove/tf``, frames
  "agent<root>" -> "agent<id>"; MergeResult carries no map points, so no ``/foxglove/map``).
  A message that does not decode is still recorded raw (counted in ``undecodable``).
* :class:`TrafficWriter`: that MCAP writing on its own (``record`` and ``zenvio hub
  --record`` use it): thread-safe, and it closes a chunk and flushes the file at least
  every ``FLUSH_S`` seconds, so a recorder killed with SIGKILL leaves a file readable up to
  its last chunk (``read_recorded`` / ``recording.iter_messages`` salvage it).
* :func:`replay`: publish an MCAP file's messages back onto their keys, at the recorded
  timing (optionally scaled) or as fast as possible. The payload bytes are unchanged;
  the Foxglove channels are not replayed.

Log times: every channel, raw and Foxglove, at the receive time (epoch ns): one clock for
the whole file, which replay paces by. The agents' own times (StateSummary.t, Keyframe.t,
MergeResult.t: float seconds on the publisher's clock, whose epoch the recorder does not
know) go in the Foxglove messages' ``timestamp`` fields.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import zenoh
from google.protobuf import descriptor_pb2
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from zenvio.protocol import codec, messages_pb2
from zenvio.protocol import foxglove_messages as fx
from zenvio.protocol.codec import schema_name
from zenvio.protocol.keys import message_type_for_key, parse_key
from zenvio.protocol.recording import is_complete, iter_messages

log = logging.getLogger(__name__)

PROTOBUF_ENCODING_PREFIX = "application/protobuf"
FLUSH_S = 0.5  # a chunk is closed and the file flushed at least this often (s)


class BandwidthMeter:
    """Thread-safe counters of wire bytes per direction and message type."""

    def __init__(self):
        self._lock = threading.Lock()
        self._bytes = {"sent": defaultdict(int), "received": defaultdict(int)}
        self._msgs = {"sent": defaultdict(int), "received": defaultdict(int)}

    def add(self, direction: str, kind: str, nbytes: int) -> None:
        with self._lock:
            self._bytes[direction][kind] += int(nbytes)
            self._msgs[direction][kind] += 1

    def sent(self, kind: str, nbytes: int) -> None:
        self.add("sent", kind, nbytes)

    def received(self, kind: str, nbytes: int) -> None:
        self.add("received", kind, nbytes)

    def totals(self) -> dict:
        with self._lock:
            return {d: (sum(self._bytes[d].values()), sum(self._msgs[d].values())) for d in self._bytes}

    def report(self, seconds: float) -> dict:
        """{"sent_Bps", "received_Bps", "by_type": {type: {sent_Bps, received_Bps, sent_msgs,
        received_msgs, mean_msg_bytes}}, "seconds"} over ``seconds`` (> 0)."""
        s = max(float(seconds), 1e-9)
        with self._lock:
            kinds = sorted(set(self._bytes["sent"]) | set(self._bytes["received"]))
            by_type = {}
            for k in kinds:
                sb, rb = self._bytes["sent"].get(k, 0), self._bytes["received"].get(k, 0)
                sm, rm = self._msgs["sent"].get(k, 0), self._msgs["received"].get(k, 0)
                by_type[k] = {"sent_Bps": sb / s, "received_Bps": rb / s, "sent_msgs": sm,
                              "received_msgs": rm, "mean_msg_bytes": (sb + rb) / max(sm + rm, 1)}
            return {"sent_Bps": sum(self._bytes["sent"].values()) / s,
                    "received_Bps": sum(self._bytes["received"].values()) / s,
                    "by_type": by_type, "seconds": float(seconds)}


# --------------------------------------------------------------------------- schemas


def file_descriptor_set() -> bytes:
    """Serialized FileDescriptorSet of messages.proto (self-contained, no imports)."""

    fds = descriptor_pb2.FileDescriptorSet()
    messages_pb2.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds.SerializeToString()


def encoding_for(kind: str):
    """zenoh Encoding 'application/protobuf;zenvio.v1.<kind>' for a message type."""

    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema_name(kind))


def schema_from_encoding(encoding: str) -> str | None:
    """'application/protobuf;zenvio.v1.Keyframe' -> 'zenvio.v1.Keyframe'."""
    enc = str(encoding)
    if enc.startswith(PROTOBUF_ENCODING_PREFIX) and ";" in enc:
        return enc.split(";", 1)[1] or None
    return None


# --------------------------------------------------------------------------- record


@dataclass
class RecordStats:
    messages: int
    channels: int
    bytes: int
    foxglove: int = 0  # Foxglove messages written beside the raw ones
    undecodable: int = 0  # raw messages recorded without Foxglove views (did not decode)
    dropped: int = 0  # samples lost because the recorder's queue was full


def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


def foxglove_of_sample(key: str, payload: bytes) -> list[tuple[str, object]]:
    """(topic, Foxglove message) views of one zenvio sample (module docstring); [] for a
    key or message type without one. Raises (ProtocolError, ValueError) for a payload that
    does not decode."""
    kind = message_type_for_key(key)
    if kind not in ("StateSummary", "Keyframe", "MergeResult"):
        return []
    m = codec.decode(kind, payload)
    if kind == "StateSummary":
        aid, t = parse_key(key).member or m.agent_id, _ns(m.t)
        out = [(fx.agent_topic(aid, "pose"), fx.pose_in_frame(t, m.imu_state[4:7], m.imu_state[:4],
                                                                fx.agent_frame(aid)))]
        if len(m.slam_p_FinG):
            out.append((fx.agent_topic(aid, "slam"), fx.point_cloud(t, m.slam_p_FinG, fx.agent_frame(aid))))
        return out
    if kind == "Keyframe":
        aid = parse_key(key).member or m.agent_id
        return [(fx.agent_topic(aid, "keyframe"), fx.pose_in_frame(_ns(m.t), m.p_IinG, m.q_ItoG, fx.agent_frame(aid)))]
    root = fx.agent_frame(m.root_agent)
    return [(fx.TF_TOPIC, fx.frame_transform(_ns(m.t), root, fx.agent_frame(tr.agent_id), tr.p_AinRoot, tr.q_AtoRoot))
            for tr in m.transforms if str(tr.agent_id) != str(m.root_agent)]


class TrafficWriter:
    """Zenoh samples into an MCAP file (module docstring): one raw channel per key plus the
    Foxglove views of each sample. ``write`` may be called from any thread; ``tick`` (or
    any ``write``) closes the chunk and flushes the file when ``flush_s`` has passed;
    ``close`` finishes the file and returns the RecordStats."""

    def __init__(self, out: str | Path, flush_s: float = FLUSH_S, foxglove: bool = True):
        self.path = Path(out)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s, self.foxglove = float(flush_s), bool(foxglove)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh)
        self._w.start(profile="", library="zenvio")
        self._lock = threading.Lock()
        self._fds = file_descriptor_set()
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._fox_schemas: dict[str, int] = {}
        self._fox_channels: dict[str, int] = {}
        self._seq: dict[int, int] = defaultdict(int)
        self.messages = self.bytes = self.foxglove_messages = self.undecodable = self.dropped = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self._warned = False

    def _raw_channel(self, key: str, encoding) -> int:
        if key not in self._channels:
            schema = schema_from_encoding(encoding) if encoding is not None else None
            if schema is None and message_type_for_key(key):
                schema = f"zenvio.v1.{message_type_for_key(key)}"
            if schema:
                if schema not in self._schema_ids:
                    self._schema_ids[schema] = self._w.register_schema(schema, "protobuf", self._fds)
                self._channels[key] = self._w.register_channel(key, "protobuf", self._schema_ids[schema])
            else:
                self._channels[key] = self._w.register_channel(key, "", 0, metadata={"encoding": str(encoding)})
        return self._channels[key]

    def _add(self, channel: int, log_time: int, data: bytes) -> None:
        self._w.add_message(channel, log_time=log_time, data=data, publish_time=log_time,
                            sequence=self._seq[channel])
        self._seq[channel] += 1

    def write(self, key: str, payload: bytes, encoding=None, receive_ns: int | None = None) -> None:
        """One sample: its raw payload on channel ``key`` (schema from ``encoding``, or from the
        key's message type), then its Foxglove views, all at ``receive_ns`` (default: now)."""
        now = time.time_ns() if receive_ns is None else int(receive_ns)
        data = bytes(payload)
        views = []
        if self.foxglove:
            try:
                views = foxglove_of_sample(key, data)
            except Exception as exc:  # recorded raw all the same
                self.undecodable += 1
                if not self._warned:
                    self._warned = True
                    log.warning("record: %s: no Foxglove view (%s); recorded raw", key, exc)
        with self._lock:
            if self._closed:
                return
            self._add(self._raw_channel(key, encoding), now, data)
            self.messages += 1
            self.bytes += len(data)
            for topic, msg in views:
                if topic not in self._fox_channels:
                    name = type(msg).DESCRIPTOR.full_name
                    if name not in self._fox_schemas:
                        self._fox_schemas[name] = register_schema(self._w, type(msg))
                    self._fox_channels[topic] = self._w.register_channel(topic, "protobuf", self._fox_schemas[name])
                self._add(self._fox_channels[topic], now, msg.SerializeToString())
                self.foxglove_messages += 1
            self._tick_locked()

    def _tick_locked(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._w.flush()  # closes the chunk in progress (with its message indexes), flushes the file
            self._last_flush = time.monotonic()

    def tick(self) -> None:
        """Close the chunk and flush the file if ``flush_s`` has passed since the last time."""
        with self._lock:
            if not self._closed:
                self._tick_locked()

    def stats(self) -> RecordStats:
        return RecordStats(self.messages, len(self._channels), self.bytes, self.foxglove_messages,
                           self.undecodable, self.dropped)

    def close(self) -> RecordStats:
        with self._lock:
            if not self._closed:
                self._closed = True
                try:
                    self._w.finish()
                finally:
                    self._fh.close()
        return self.stats()


def record(session, keyexprs: list[str], out: str | Path, stop: threading.Event,
           max_messages: int | None = None, ready: threading.Event | None = None,
           flush_s: float = FLUSH_S) -> RecordStats:
    """Record samples on ``keyexprs`` into ``out`` until ``stop`` is set (or max_messages).

    The subscribers' callbacks only enqueue (key, payload, encoding, receive time) into one
    queue (ARCHITECTURE.md "Zenoh"); this thread blocks on it (with a timeout, to see
    ``stop`` and to flush on the timer) and writes through a :class:`TrafficWriter`.
    log_time is the receive time, ns since the epoch. A full queue (100 000 samples) drops
    and counts (``RecordStats.dropped``): a recorder never blocks the network.
    """

    writer = TrafficWriter(out, flush_s=flush_s)
    q: queue.Queue = queue.Queue(maxsize=100_000)
    dropped = [0]

    def on_sample(sample) -> None:
        try:
            q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()))
        except queue.Full:
            dropped[0] += 1

    subs = []
    try:
        subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]
        if ready is not None:
            ready.set()
        wait = min(0.1, writer.flush_s)
        while not stop.is_set() and (max_messages is None or writer.messages < max_messages):
            try:
                key, data, enc, now = q.get(timeout=wait)
            except queue.Empty:
                writer.tick()
                continue
            writer.write(key, data, enc, now)
    finally:
        for sub in subs:
            sub.undeclare()
        writer.dropped = dropped[0]
        if dropped[0]:
            log.warning("record: %d samples dropped (the recorder fell behind)", dropped[0])
        stats = writer.close()
    return stats


def read_recorded(path: str | Path, foxglove: bool = False):
    """Yield (key, schema_name or None, log_time_ns, payload bytes) from a recorded MCAP, in
    log-time order: the raw samples (and with ``foxglove`` the Foxglove views too). A file
    truncated before its footer (a killed recorder) is read up to its last complete chunk,
    with a logged warning saying how many messages were salvaged."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such recording: {path}")
    for schema, channel, message in iter_messages(path):
        if foxglove or not fx.is_foxglove_topic(channel.topic):
            yield channel.topic, (schema.name if schema else None), message.log_time, message.data


def recording_is_truncated(path: str | Path) -> bool:
    """Whether a recording lacks its footer (``read_recorded`` then salvages it)."""
    return not is_complete(path)


def replay(session, path: str | Path, speed: float | None = 1.0, stop: threading.Event | None = None) -> int:
    """Publish every recorded message on its key; speed None = as fast as possible.

    Returns the number of messages put.
    """

    n = 0
    t0_rec = t0_wall = None
    for key, schema, log_time, data in read_recorded(path):
        if stop is not None and stop.is_set():
            break
        if speed:
            if t0_rec is None:
                t0_rec, t0_wall = log_time, time.monotonic()
            due = t0_wall + (log_time - t0_rec) * 1e-9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        enc = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema) if schema else zenoh.Encoding.ZENOH_BYTES
        # BLOCK: a replay is a batch job; it must not silently lose messages under load.
        session.put(key, data, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK)
        n += 1
    return n
