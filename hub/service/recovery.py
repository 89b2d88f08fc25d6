"""The hub's recovery: refetch from the agents what the store misses.

On an agent's join (liveliness), on a gap in its window ids, and every
``recovery_interval_s``, the stored window ids are compared with the agent's and the
missing ones fetched from the agent's history queryable; then the keyframes of the same
outage (the time ranges of the missing windows, gaps in the keyframe ids, and everything
after the newest stored keyframe) from ``zv/<fleet>/agent/<id>/history?kind=keyframe``
with a HistoryRequest payload (time range), answered with Keyframe payloads -- only from
agents whose AgentInfo lists the capability ``keyframe_history``; the others are reported
as ``keyframe_recovery: unsupported`` in the status.

The agent's own history queryable is the source of truth for its own history: gaps are
looked for in the agent's current session epoch (its AgentInfo's, else the newest stored),
and a record kept aside in the store's ``conflicts`` (a differing second copy of a held
identity) makes the recovery ask the agent for that record's time range; its answer is put
authoritatively (it replaces a differing stored record, whose copy goes to ``conflicts``).
While the store is full the recovery pauses (what it fetched could not be stored); the
hub's status loop resumes it once a probe write succeeds.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict

import zenoh

from zenvio.hub.service.gaps import EPS_S, keyframe_missing_ranges, missing_ranges, to_ns
from zenvio.hub.service.ingest import KEYFRAME_HISTORY_CAPABILITY
from zenvio.hub.service.store import StoreError
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.codec import ProtocolError
from zenvio.protocol.traffic import encoding_for

log = logging.getLogger(__name__)

CONFLICT_TRIES = 3  # times one kept-aside record's range is asked from the agent before giving up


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
        self.replaced: dict[str, int] = defaultdict(int)  # stored records the agent's own answer replaced
        self.paused = 0  # recoveries skipped while the store was full
        self._conflict_tries: dict[tuple, int] = defaultdict(int)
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
            except StoreError as exc:  # full / corrupt: the store logs it (rate-limited)
                node.rejects.refuse(f"recovery/{item[1] if len(item) > 1 else ''}", exc)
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
        if node.store.state == "full":  # nothing fetched could be stored: wait for the probe
            with self._lock:
                self.paused += 1
            return 0
        num = node.agent_num(name)
        o = node.store.options
        epoch = self.current_epoch(name, num)
        spans = node.store.spans("window", num, epoch)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        window_gaps = missing_ranges(spans, at_limit, o.max_age_s)
        stored = 0
        for t_start, t_end in window_gaps:
            for w, data in self._fetch(name, "HistoryWindow", t_start, t_end):
                stored += self._store_window(name, num, w, data)
        stored += self.resolve_conflicts(name, num)
        n_kf = self.recover_keyframes(name, window_gaps if spans else [])
        if stored or n_kf:
            with self._lock:
                total, total_kf = self.windows[name], self.keyframes[name]
            log.warning("hub: recovered %d windows and %d keyframes from agent %s (%d and %d in total)", stored,
                        n_kf, name, total, total_kf)
            node.events.emit("recovered", agent=name, windows=stored, keyframes=n_kf, total=total,
                             total_keyframes=total_kf)
        return stored

    def current_epoch(self, name: str, num: int) -> int | None:
        """The session epoch the agent runs now: its AgentInfo's (when it carries one), else the
        newest stored one (None: nothing stored, every epoch)."""
        info = self._node.info(name)
        epoch = int(getattr(info, "epoch", 0) or 0) if info is not None else 0
        if epoch and epoch in self._node.store.epochs("window", num):
            return epoch
        return self._node.store.latest_epoch("window", num)

    def _store_window(self, name: str, num: int, w, data: bytes) -> int:
        """One window from the agent's own history: stored through ingest when the store
        does not hold its identity, put authoritatively when it holds a different one."""
        node = self._node
        epoch = int(getattr(w, "epoch", 0) or 0)
        held = node.store.get("window", num, int(w.window_id), epoch)
        if held is None:
            return int(node.ingest.store_window(w, data, source="recovery"))
        return self._put_authoritative(name, num, "window", int(w.window_id), to_ns(w.t_start), to_ns(w.t_end),
                                       data, epoch, int(getattr(w, "epoch", 0) or 0))

    def _put_authoritative(self, name, num, kind, record_id, t0_ns, t1_ns, data, epoch, msg_epoch) -> int:
        """The agent's own record put over the stored one -- never over a record of another
        session epoch (a stored body of another run is another record, not a forgery)."""
        node = self._node
        held = node.store.get(kind, num, record_id, epoch)
        if held is not None:
            try:
                held_epoch = int(getattr(codec.decode("HistoryWindow" if kind == "window" else "Keyframe",
                                                      held.payload), "epoch", 0) or 0)
            except ProtocolError:
                held_epoch = msg_epoch  # an undecodable stored copy: the agent's answer wins
            if held_epoch != msg_epoch:
                return 0
        outcome = node.store.put_outcome(kind, num, record_id, t0_ns, t1_ns, data, epoch=epoch,
                                         sender=f"agent-history/{name}", authoritative=True)
        if outcome != "replaced":
            return 0
        with self._lock:
            self.replaced[name] += 1
            first = self.replaced[name] == 1
        if first:
            log.warning("hub: agent %s's own history differs from the stored %s %d (epoch %d): replaced, the "
                        "displaced copy kept in conflicts", name, kind, record_id, epoch)
        if kind == "window":
            self.count_window(name)
            node.merges.window_stored()
        else:
            node.merges.mark_dirty()
        return 1

    def resolve_conflicts(self, name: str, num: int) -> int:
        """Ask the agent for the time ranges of its records kept aside in ``conflicts`` (both
        the stored copy's and the other's) and put its answers authoritatively; returns how
        many stored records were replaced. Each identity is asked at most CONFLICT_TRIES times."""
        node = self._node
        rows = node.store.conflicts(agent_id=num, unresolved_only=True)
        todo: dict[tuple, list] = defaultdict(list)
        for c in rows:
            key = (c["kind"], c["epoch"], c["record_id"])
            if self._conflict_tries[(name, *key)] < CONFLICT_TRIES:
                todo[key].append((c["t0_ns"], c["t1_ns"]))
        if not todo:
            return 0
        ranges: dict[str, list] = defaultdict(list)
        for (kind, epoch, rid), spans in todo.items():
            self._conflict_tries[(name, kind, epoch, rid)] += 1
            held = node.store.get(kind, num, rid, epoch)
            if held is not None:
                spans.append((held.t0_ns, held.t1_ns))
            ranges[kind] += [(a * 1e-9 - EPS_S, b * 1e-9 + EPS_S) for a, b in spans]
        replaced = 0
        for kind, rs in ranges.items():
            msg_kind = "HistoryWindow" if kind == "window" else "Keyframe"
            if kind == "keyframe" and not node.keyframe_history_supported(name):
                continue
            for t_start, t_end in _merge(rs):
                for m, data in self._fetch(name, msg_kind, t_start, t_end):
                    rid = int(m.window_id if kind == "window" else m.frame_id)
                    epoch = int(getattr(m, "epoch", 0) or 0)
                    if (kind, epoch, rid) not in todo:
                        continue
                    t0, t1 = (to_ns(m.t_start), to_ns(m.t_end)) if kind == "window" else (to_ns(m.t), to_ns(m.t))
                    replaced += self._put_authoritative(name, num, kind, rid, t0, t1, data, epoch,
                                                        int(getattr(m, "epoch", 0) or 0))
        return replaced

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
        spans = node.store.spans("keyframe", num, self.current_epoch(name, num))
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        stored = 0
        for t_start, t_end in keyframe_missing_ranges(spans, window_gaps, at_limit):
            for kf, data in self._fetch(name, "Keyframe", t_start, t_end):
                stored += node.ingest.store_keyframe(kf, data, source="recovery")
        return stored

    def counts(self) -> dict:
        with self._lock:
            return {"recovered": dict(self.windows), "recovered_total": sum(self.windows.values()),
                    "replaced_by_agent": dict(self.replaced), "recovery_paused": self.paused,
                    "recovered_keyframes": dict(self.keyframes),
                    "recovered_keyframes_total": sum(self.keyframes.values()), "alive_agents": sorted(self.alive)}


def _merge(ranges: list[tuple[float, float]], join_s: float = 1.0) -> list[tuple[float, float]]:
    """Sorted ranges with those less than ``join_s`` apart merged (fewer history requests)."""
    out: list[tuple[float, float]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1] + join_s:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out
