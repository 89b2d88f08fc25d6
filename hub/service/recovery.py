"""The hub's recovery: refetch from the agents what the store misses.

On an agent's join (liveliness), on a gap in its window ids, and every
``recovery_interval_s``, the stored window ids are compared with the agent's and the
missing ones fetched from the agent's history queryable; then the keyframes of the same
outage (the time ranges of the missing windows, gaps in the keyframe ids, and everything
after the newest stored keyframe) from ``zv/<fleet>/agent/<id>/history?kind=keyframe``
with a HistoryRequest payload (time range), answered with Keyframe payloads -- only from
agents whose AgentInfo lists the capability ``keyframe_history``; the others are reported
as ``keyframe_recovery: unsupported`` in the status.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict

import zenoh

from zenvio.hub.service.gaps import keyframe_missing_ranges, missing_ranges
from zenvio.hub.service.ingest import KEYFRAME_HISTORY_CAPABILITY
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.codec import ProtocolError
from zenvio.protocol.traffic import encoding_for

log = logging.getLogger(__name__)


class Recovery:
    """The recovery thread's work and its counters (windows and keyframes recovered per agent)."""

    def __init__(self, node):
        self._node = node
        self.queue: queue.Queue = queue.Queue()
        self._pending: set[str] = set()
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.windows: dict[str, int] = defaultdict(int)
        self.keyframes: dict[str, int] = defaultdict(int)
        self._unsupported_logged: set[str] = set()

    def request(self, name: str) -> None:
        """Ask for one recovery of agent ``name`` (at most one waits per agent)."""
        with self._lock:
            if name in self._pending:
                return
            self._pending.add(name)
        self.queue.put(("recover", name))

    def membership(self, key: str, joined: bool) -> None:
        """From a Zenoh liveliness callback: never blocks."""
        self.queue.put(("alive", key, joined))

    def count_window(self, name: str) -> None:
        with self._lock:
            self.windows[name] += 1

    def count_keyframe(self, name: str) -> None:
        with self._lock:
            self.keyframes[name] += 1

    def loop(self) -> None:
        """The recovery thread: joins, requests and periodic sweeps, until None or the stop."""
        node = self._node
        interval = node.options.recovery_interval_s
        next_sweep = time.monotonic() + interval
        while not node.stopping.is_set():
            try:
                item = self.queue.get(timeout=max(0.01, next_sweep - time.monotonic()))
            except queue.Empty:
                item = ("sweep",)
            if item is None:
                return
            try:
                if item[0] == "alive":
                    self._membership(item[1], item[2])
                elif item[0] == "recover":
                    with self._lock:
                        self._pending.discard(item[1])
                    self.recover(item[1])
                elif item[0] == "sweep":
                    next_sweep = time.monotonic() + interval
                    with self._lock:
                        alive = sorted(self.alive)
                    for name in alive:
                        self.request(name)
            except Exception as exc:
                node.rejects.refuse(f"recovery/{item[1] if len(item) > 1 else ''}", exc)

    def _membership(self, key: str, joined: bool) -> None:
        node = self._node
        parsed = keys.parse_key(key)
        if parsed.topic != "agent":
            if parsed.member != node.options.hub_id:
                node.events.emit("join" if joined else "leave", role=parsed.topic, id=parsed.member)
            return
        name = parsed.member
        with self._lock:
            (self.alive.add if joined else self.alive.discard)(name)
        node.events.emit("join" if joined else "leave", role="agent", id=name)
        if joined:
            self.request(name)

    def _fetch(self, name: str, kind: str, t_start: float, t_end: float):
        """(message, payload) of every valid ``kind`` (HistoryWindow | Keyframe) of agent
        ``name`` its history queryable returns for a HistoryRequest [t_start, t_end] s;
        malformed replies are refused and counted, others' messages skipped."""
        node = self._node
        o = node.options
        key = keys.agent_history_key(o.fleet, name)
        req = messages.HistoryRequest(o.hub_id, int(time.time_ns() & 0x7FFFFFFF), t_start, t_end, name)
        params = "?kind=keyframe" if kind == "Keyframe" else ""
        # consolidation NONE: every reply comes on the same key, and the default
        # consolidation would keep only the last one.
        replies = node.session.get(key + params, payload=codec.encode(req), encoding=encoding_for("HistoryRequest"),
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=o.recovery_timeout_s)
        for r in replies:
            if r.ok is None:
                continue
            if kind == "Keyframe" and not str(r.ok.encoding).endswith("Keyframe"):
                continue  # an agent that ignored kind=keyframe (answered windows)
            data = r.ok.payload.to_bytes()
            try:
                msg = codec.decode(kind, data)
            except ProtocolError as exc:
                node.rejects.refuse(key, exc)
                continue
            if msg.agent_id == name:
                node.meter.received(f"{kind}(recovery)", len(data))
                yield msg, data

    def recover(self, name: str) -> int:
        """Fetch the windows of agent ``name`` the store misses from its history queryable,
        then the keyframes of the same gaps (``recover_keyframes``); returns how many
        windows were stored."""
        node = self._node
        num = node.agent_num(name)
        o = node.store.options
        spans = node.store.spans("window", num)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        window_gaps = missing_ranges(spans, at_limit, o.max_age_s)
        stored = 0
        for t_start, t_end in window_gaps:
            for w, data in self._fetch(name, "HistoryWindow", t_start, t_end):
                stored += node.ingest.store_window(w, data, source="recovery")
        n_kf = self.recover_keyframes(name, window_gaps if spans else [])
        if stored or n_kf:
            with self._lock:
                total, total_kf = self.windows[name], self.keyframes[name]
            log.warning("hub: recovered %d windows and %d keyframes from agent %s (%d and %d in total)", stored,
                        n_kf, name, total, total_kf)
            node.events.emit("recovered", agent=name, windows=stored, keyframes=n_kf, total=total,
                             total_keyframes=total_kf)
        return stored

    def recover_keyframes(self, name: str, window_gaps: list[tuple[float, float]] = ()) -> int:
        """Fetch the keyframes of agent ``name`` the store may miss (keyframe_missing_ranges)
        from ``.../agent/<id>/history?kind=keyframe``; returns how many were stored. Agents
        without the ``keyframe_history`` capability are not asked (logged once)."""
        node = self._node
        supported = node.keyframe_history_supported(name)
        if not supported:
            if supported is False and name not in self._unsupported_logged:
                self._unsupported_logged.add(name)
                log.warning("hub: agent %s does not serve keyframe history (no '%s' capability): keyframes it "
                            "published while the hub was down cannot be recovered", name,
                            KEYFRAME_HISTORY_CAPABILITY)
            return 0
        num = node.agent_num(name)
        o = node.store.options
        spans = node.store.spans("keyframe", num)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        stored = 0
        for t_start, t_end in keyframe_missing_ranges(spans, window_gaps, at_limit):
            for kf, data in self._fetch(name, "Keyframe", t_start, t_end):
                stored += node.ingest.store_keyframe(kf, data, source="recovery")
        return stored

    def counts(self) -> dict:
        with self._lock:
            return {"recovered": dict(self.windows), "recovered_total": sum(self.windows.values()),
                    "recovered_keyframes": dict(self.keyframes),
                    "recovered_keyframes_total": sum(self.keyframes.values()), "alive_agents": sorted(self.alive)}
