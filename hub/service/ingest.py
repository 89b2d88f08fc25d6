"""The hub's ingest: agents' keyframes, windows and infos, decoded and stored durably.

Payloads arrive on the ingest thread's queue (the Zenoh callbacks only enqueue); each is
decoded (refused and counted when malformed, or when its body's agent id is not the key's),
written to SQLite (zenvio.hub.service.store, WAL: every committed row survives SIGKILL) and,
for keyframes, to the in-memory descriptor index. A gap in an agent's window ids asks the
recovery for the missing ones; every new window counts towards the next consolidation.
"""
from __future__ import annotations

import logging
import queue
import threading
from collections import defaultdict

from zenvio.hub.service.consolidate import places_keyframe
from zenvio.hub.service.gaps import to_ns
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.codec import ProtocolError

log = logging.getLogger(__name__)

KEYFRAME_HISTORY_CAPABILITY = keys.KEYFRAME_HISTORY_CAPABILITY  # AgentInfo.capabilities: answers ?kind=keyframe
INGEST_QUEUE = 20000  # payloads waiting; beyond, dropped (a dropped window is refetched by the recovery)


class Ingest:
    """Decodes and stores what the agents publish; counts what it received and stored."""

    def __init__(self, node):
        self._node = node
        self.queue: queue.Queue = queue.Queue(maxsize=INGEST_QUEUE)
        self._lock = threading.Lock()
        self._max_window: dict[str, int] = {}
        self.received: dict[str, int] = defaultdict(int)
        self.stored_new: dict[str, int] = defaultdict(int)
        self.conflicts: dict[str, int] = defaultdict(int)

    def enqueue(self, key: str, payload: bytes) -> None:
        """From a Zenoh callback: never blocks."""
        try:
            self.queue.put_nowait((key, payload))
        except queue.Full:
            self._node.rejects.refuse("ingest", ProtocolError("ingest queue full, dropped", reason="overload"))

    def loop(self) -> None:
        """The ingest thread: until a None arrives on the queue."""
        while True:
            item = self.queue.get()
            if item is None:
                return
            key, payload = item
            try:
                self.ingest(key, payload)
            except Exception as exc:  # the hub stays alive through bad input
                self._node.rejects.refuse(key, exc)

    def ingest(self, key: str, payload: bytes) -> None:
        node = self._node
        parsed = keys.parse_key(key)
        kind = parsed.message_type
        if kind not in ("HistoryWindow", "Keyframe", "AgentInfo"):
            return
        node.meter.received(kind, len(payload))
        try:
            msg = codec.decode(kind, payload)
        except ProtocolError as exc:
            node.rejects.refuse(key, exc)
            return
        if msg.agent_id != parsed.member:
            node.rejects.refuse(key, ProtocolError(f"agent id {msg.agent_id!r} on {key}", reason="field"))
            return
        name = parsed.member
        with self._lock:
            self.received[kind] += 1
        if kind == "AgentInfo":
            old = node.set_info(name, msg, payload)
            if KEYFRAME_HISTORY_CAPABILITY in msg.capabilities and (
                    old is None or KEYFRAME_HISTORY_CAPABILITY not in old.capabilities):
                node.recovery.request(name)  # its keyframes can be fetched now
            return
        if kind == "HistoryWindow":
            self.store_window(msg, payload, source="live")
        else:
            self.store_keyframe(msg, payload)

    def store_window(self, w: messages.HistoryWindow, payload: bytes, source: str) -> bool:
        """Durably store one window (idempotent); schedules recovery on a gap in its ids."""
        node = self._node
        name = w.agent_id
        num = node.agent_num(name)
        span = (to_ns(w.t_start), to_ns(w.t_end))
        inserted = node.store.put("window", num, int(w.window_id), *span, payload)
        if not inserted and node.store.span("window", num, w.window_id) != span:
            # same id, other times: a restarted agent numbering from 0 again. The stored
            # window is kept (ids are the identity); the new one is counted and refused.
            with self._lock:
                self.conflicts[name] += 1
                first = self.conflicts[name] == 1
            if first:
                log.warning("hub: agent %s reuses window id %d with other times (restarted?); such windows are "
                            "not stored, only counted", name, w.window_id)
            return False
        gap = False
        with self._lock:
            prev = self._max_window.get(name)
            if prev is None:
                spans = node.store.spans("window", num)
                ids = [s[0] for s in spans if s[0] != w.window_id]
                prev = max(ids) if ids else -1
            if source == "live" and w.window_id > prev + 1:
                gap = True
            self._max_window[name] = max(prev, int(w.window_id))
            if inserted:
                self.stored_new[name] += 1
        if inserted:
            if source == "recovery":
                node.recovery.count_window(name)
            node.merges.window_stored()
        if gap:
            node.recovery.request(name)
        return inserted

    def store_keyframe(self, kf: messages.Keyframe, payload: bytes, source: str = "live") -> bool:
        """Durably store one keyframe (idempotent) and index it for descriptor queries."""
        node = self._node
        num = node.agent_num(kf.agent_id)
        inserted = node.store.put("keyframe", num, int(kf.frame_id), to_ns(kf.t), to_ns(kf.t), payload)
        if inserted and len(kf.track_ids):
            node.kfdb.add(places_keyframe(kf, num))
            node.merges.mark_dirty()
        if inserted and source == "recovery":
            node.recovery.count_keyframe(kf.agent_id)
        return inserted

    def counts(self) -> dict:
        with self._lock:
            return {"received": dict(self.received), "stored_new": dict(self.stored_new),
                    "conflicts": dict(self.conflicts)}
