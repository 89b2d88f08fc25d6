"""Zenoh traffic accounting and MCAP record / replay.

* :class:`BandwidthMeter`: bytes and messages sent / received per message type.
* :func:`record`: subscribe to key expressions and write every sample to an MCAP file,
  one channel per key, with the protobuf schema (a FileDescriptorSet of
  messages.proto) on every zenvio channel, so ``mcap info``, Foxglove and rerun read it.
* :func:`replay`: publish an MCAP file's messages back onto their keys, at the recorded
  timing (optionally scaled) or as fast as possible. The payload bytes are unchanged.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import zenoh
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap.writer import Writer

from zenvio.protocol import messages_pb2
from zenvio.protocol.codec import schema_name
from zenvio.protocol.keys import message_type_for_key

log = logging.getLogger(__name__)

PROTOBUF_ENCODING_PREFIX = "application/protobuf"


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


def record(session, keyexprs: list[str], out: str | Path, stop: threading.Event,
           max_messages: int | None = None, ready: threading.Event | None = None) -> RecordStats:
    """Record samples on ``keyexprs`` into ``out`` until ``stop`` is set (or max_messages).

    Samples are taken from a FIFO channel in this thread (no work inside zenoh callbacks).
    log_time is the receive time, ns since the epoch.
    """

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    subs = [session.declare_subscriber(k, zenoh.handlers.FifoChannel(10000)) for k in keyexprs]
    if ready is not None:
        ready.set()
    n = nbytes = 0
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="zenvio")
        schema_ids: dict[str, int] = {}
        channels: dict[str, int] = {}
        fds = file_descriptor_set()
        try:
            while not stop.is_set() and (max_messages is None or n < max_messages):
                got = False
                for sub in subs:
                    sample = sub.try_recv()
                    if sample is None:
                        continue
                    got = True
                    key = str(sample.key_expr)
                    schema = schema_from_encoding(sample.encoding)
                    if schema is None and message_type_for_key(key):
                        schema = f"zenvio.v1.{message_type_for_key(key)}"
                    if key not in channels:
                        if schema:
                            if schema not in schema_ids:
                                schema_ids[schema] = w.register_schema(schema, "protobuf", fds)
                            channels[key] = w.register_channel(key, "protobuf", schema_ids[schema])
                        else:
                            channels[key] = w.register_channel(key, "", 0, metadata={"encoding": str(sample.encoding)})
                    data = sample.payload.to_bytes()
                    now = time.time_ns()
                    w.add_message(channels[key], log_time=now, data=data, publish_time=now, sequence=n)
                    n += 1
                    nbytes += len(data)
                if not got:
                    time.sleep(0.001)
        finally:
            w.finish()
            for sub in subs:
                sub.undeclare()
    return RecordStats(n, len(channels), nbytes)


def read_recorded(path: str | Path):
    """Yield (key, schema_name or None, log_time_ns, payload bytes) from a recorded MCAP."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such recording: {path}")
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            yield channel.topic, (schema.name if schema else None), message.log_time, message.data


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
