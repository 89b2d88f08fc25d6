"""The hub's ingest: agents' keyframes, windows and infos, decoded and stored durably.

Payloads arrive on the ingest thread's queue (the Zenoh callbacks only enqueue); each is
decoded (refused and counted when malformed, when its body's agent id is not the key's, or
when zenvio.protocol.plausibility finds it implausible: stale session epoch, sequence jump,
sensor time far from the fleet's, bad quaternion, std or id),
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
from zenvio.protocol.plausibility import SenderGuard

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
        self.guard = SenderGuard()  # per (agent, epoch): sender, sequence, times, values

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
        try:  # the body's agent id is the key's; its epoch, sequence, times and values plausible
            self.guard.admit(msg, parsed.member)
        except ProtocolError as exc:
            node.rejects.refuse(key, exc)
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
            self.store_window(msg, payload, source="live", sender=key)
        else:
            self.store_keyframe(msg, payload, sender=key)

    def _conflict(self, name: str, what: str, record_id: int, epoch: int) -> None:
        """A record that differs from the stored one of the same (agent, epoch, id): the store
        kept it aside and recovery asks the agent's own history which one is genuine."""
        with self._lock:
            self.conflicts[name] += 1
            first = self.conflicts[name] == 1
        if first:
            log.warning("hub: agent %s sent %s %d (epoch %d) that differs from the stored one: kept aside in "
                        "conflicts until the agent's own history decides; further ones are only counted",
                        name, what, record_id, epoch)

    def store_window(self, w: messages.HistoryWindow, payload: bytes, source: str, sender: str = "") -> bool:
        """Durably store one window under (agent, session epoch, id) (idempotent); schedules
        recovery on a gap in that session's ids. A differing record for a held identity is
        kept aside (zenvio.hub.service.store: conflicts), never stored over the held one."""
        node = self._node
        name = w.agent_id
        num = node.agent_num(name)
        epoch = int(getattr(w, "epoch", 0) or 0)
        span = (to_ns(w.t_start), to_ns(w.t_end))
        outcome = node.store.put_outcome("window", num, int(w.window_id), *span, payload, epoch=epoch,
                                         sender=sender or source)
        if outcome == "conflict":
            self._conflict(name, "window", int(w.window_id), epoch)
            return False
        inserted = outcome == "new"
        gap = False
        with self._lock:
            prev = self._max_window.get((name, epoch))
            if prev is None:
                ids = [s[0] for s in node.store.spans("window", num, epoch) if s[0] != w.window_id]
                prev = max(ids) if ids else -1
            if source == "live" and w.window_id > prev + 1:
                gap = True
            self._max_window[(name, epoch)] = max(prev, int(w.window_id))
            if inserted:
                self.stored_new[name] += 1
        if inserted:
            if source == "recovery":
                node.recovery.count_window(name)
            node.merges.window_stored()
        if gap:
            node.recovery.request(name)
        return inserted

    def store_keyframe(self, kf: messages.Keyframe, payload: bytes, source: str = "live", sender: str = "") -> bool:
        """Durably store one keyframe under (agent, session epoch, frame id) (idempotent) and
        index it for descriptor queries."""
        node = self._node
        num = node.agent_num(kf.agent_id)
        epoch = int(getattr(kf, "epoch", 0) or 0)
        outcome = node.store.put_outcome("keyframe", num, int(kf.frame_id), to_ns(kf.t), to_ns(kf.t), payload,
                                         epoch=epoch, sender=sender or source)
        if outcome == "conflict":
            self._conflict(kf.agent_id, "keyframe", int(kf.frame_id), epoch)
            return False
        inserted = outcome == "new"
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
