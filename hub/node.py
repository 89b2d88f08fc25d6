"""The hub as a Zenoh process: durable history, history queries, recovery, consolidation.

Zenoh wiring and bookkeeping only; the merge math is hub/consolidate.py. Threads (the
zenoh callbacks only enqueue, ZENOH.md):

* ingest: agents' keyframes, windows and infos -> decoded (refused if malformed) ->
  SQLite (hub/store.py, WAL: every committed row survives SIGKILL) and the in-memory
  keyframe index (places/) for descriptor queries;
* query: answers ``zv/<fleet>/hub/history`` from its own read connection, so neither a
  busy ingest nor a running consolidation delays an answer;
* recovery: on an agent's join (liveliness), on a gap in an agent's window ids, and every
  ``recovery_interval_s``, compares the stored window ids with the agent's and fetches the
  missing ones from the agent's history queryable (``recovered N windows``); then the
  keyframes of the same outage (the time ranges of the missing windows, gaps in the
  keyframe ids, and everything after the newest stored keyframe) from
  ``zv/<fleet>/agent/<id>/history?kind=keyframe`` with a HistoryRequest payload (time
  range), answered with Keyframe payloads -- only from agents whose AgentInfo lists the
  capability ``keyframe_history`` (KEYFRAME_HISTORY_CAPABILITY); the others are reported
  as ``keyframe_recovery: unsupported`` in the status;
* consolidation: every ``consolidation_period_s`` or ``consolidation_windows`` new
  windows, reads a snapshot through its own connection, merges (4-dof initialization,
  then, at most every ``refine_period_s`` and when the memory budget has room for it,
  the CM refinement on the stored windows: hub/consolidate.py ``refine``), publishes
  MergeResult (iterations > 0 when refined);
* status: ``<data_dir>/status.json`` every ``status_interval_s`` (counts, recovery,
  merges, RSS against the memory budget), and the memory budget enforced
  (``enforce_memory_budget``): above MEMORY_HIGH_WATER of ``memory_budget_mb`` the hub
  evicts the oldest keyframes from its in-memory index (history stays on disk; the
  index's cap is lowered so it stays small), halves the share of history the next
  consolidations read (a coarser merge: fewer of the newest windows and keyframes per
  agent), and returns freed heap to the OS; every action is an event ``memory`` and a
  row in the status' ``memory.actions``. Below MEMORY_LOW_WATER the merge share grows
  back.

History queries: hub/history_queries.py (the selector grammar, both sides).
"""
from __future__ import annotations

import ctypes
import gc
import json
import logging
import math
import os
import queue
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from hub.consolidate import AgentHistory, ConsolidateOptions, RefineOptions, consolidate, merge_result, refine
from hub.gaps import keyframe_missing_ranges, missing_ranges, to_ns
from hub.history_queries import answer
from hub.service_options import HubOptions
from hub.store import HistoryStore, id_runs
from protocol import codec, keys
from protocol.codec import ProtocolError
from protocol.traffic import BandwidthMeter, encoding_for
from protocol.zenoh_config import ZenohOptions, build_config
from zenvio.lifecycle import EventLog, RejectLog

log = logging.getLogger(__name__)

NAME_BASE = 1_000_000  # store numbers of agents whose wire id is not a plain integer
SNAPSHOT_BUDGET_SHARE = 0.25  # of the memory budget, for one consolidation's snapshot
SNAPSHOT_EXPANSION = 3.0  # decoded / stored bytes (dense covariances, float64 arrays)
MEMORY_HIGH_WATER = 0.9  # of the budget: above, the hub sheds memory
MEMORY_LOW_WATER = 0.6  # below, the consolidation's share grows back
MIN_INDEX_KEYFRAMES = 50  # the keyframe index never shrinks below this
MIN_SNAPSHOT_SCALE = 1.0 / 64
INDEX_BYTES_PER_PAYLOAD_BYTE = 2.5  # measured: decoded arrays + faiss rows per stored byte
KEYFRAME_HISTORY_CAPABILITY = keys.KEYFRAME_HISTORY_CAPABILITY  # AgentInfo.capabilities: answers ?kind=keyframe
REFINE_FINAL_MAX_S = 5.0  # the stop's last consolidation refines only if the last ones took less


def _single_threaded_libraries() -> None:
    """OpenCV, faiss and BLAS on one thread each: a consolidation must leave the other
    cores to serving (and to the agents on the same machine)."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass
    try:
        import faiss

        faiss.omp_set_num_threads(1)
    except Exception:
        pass
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except Exception:
        pass


def _rss_bytes() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


def _release_heap() -> None:
    """Collect garbage and hand freed heap pages back to the OS (glibc malloc_trim):
    without it, memory freed by evictions stays in the process' RSS."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class HubNode:
    """The hub service. Use as a context manager (the session and the store are closed)."""

    def __init__(self, options: HubOptions, zenoh_options: ZenohOptions, events: EventLog | None = None):
        self.options = options
        self.zenoh_options = zenoh_options
        self.events = events or EventLog(None)
        self.meter = BandwidthMeter()
        self.rejects = RejectLog(log, "hub")
        Path(options.data_dir).mkdir(parents=True, exist_ok=True)
        self.store = HistoryStore(options.db_path, options.store_options())
        from places import KeyframeDatabase

        self.places_options = options.places_options()
        self.kfdb = KeyframeDatabase(self.places_options)
        self._stop = threading.Event()
        self._ingest_q: queue.Queue = queue.Queue(maxsize=20000)
        self._query_q: queue.Queue = queue.Queue(maxsize=1000)
        self._recover_q: queue.Queue = queue.Queue()
        self._recover_pending: set[str] = set()
        self._lock = threading.RLock()  # counters and maps below
        self._names: dict[int, str] = {}
        self._nums: dict[str, int] = {}
        self._max_window: dict[str, int] = {}
        self._alive: set[str] = set()
        self._infos: dict[str, codec.AgentInfo] = {}
        self.recovered: dict[str, int] = defaultdict(int)
        self.recovered_keyframes: dict[str, int] = defaultdict(int)
        self._kf_unsupported_logged: set[str] = set()
        self.received: dict[str, int] = defaultdict(int)
        self.stored_new: dict[str, int] = defaultdict(int)
        self.conflicts: dict[str, int] = defaultdict(int)
        self.queries = 0
        self.query_latency_s: list[float] = []
        self.merges = 0
        self.merge_errors = 0
        self.last_merge: dict | None = None
        self._new_windows = 0
        self._dirty = False
        self._merge_cv = threading.Condition(self._lock)
        self.merge_seq = int(self.store.get_meta("merge_seq", "0"))
        self._session = None
        self._decls: list = []
        self._threads: list[threading.Thread] = []
        self._merge_pub = None
        self._t_start = time.monotonic()
        self.merge_running = threading.Event()
        self._warned_calibration: set[str] = set()
        self.snapshot_limit = (options.consolidation_max_windows, options.consolidation_max_keyframes)
        self.snapshot_scale = 1.0  # lowered by enforce_memory_budget: a coarser merge
        self._last_refine_t: float | None = None
        self._last_refine_s = float("inf")  # of the last successful refinement
        self._last_consolidation_s = 0.0
        self.status_after_close: dict | None = None  # the status once close() is done (its last merge)
        self.memory_actions: list[dict] = []
        self.memory_actions_total = 0
        self._memory_floor_logged = False
        self.peak_rss_bytes = 0
        self._load_names()

    # ------------------------------------------------------------------ ids
    def _load_names(self) -> None:
        for k, v in self.store.meta_items("agent_num/").items():
            name, num = k[len("agent_num/"):], int(v)
            self._names[num], self._nums[name] = name, num
        for k, v in self.store.meta_items("agent_info/").items():
            try:
                self._infos[k[len("agent_info/"):]] = codec.decode("AgentInfo", bytes.fromhex(v))
            except (ProtocolError, ValueError) as exc:
                self.rejects.refuse(k, exc)

    def agent_num(self, name: str) -> int:
        """The store's integer id of a wire agent id (the integer itself if it is one)."""
        with self._lock:
            if name in self._nums:
                return self._nums[name]
            if name.isdigit() and str(int(name)) == name and int(name) < NAME_BASE:
                num = int(name)
            else:
                num = NAME_BASE + sum(1 for n in self._nums.values() if n >= NAME_BASE)
                self.store.set_meta(f"agent_num/{name}", str(num))
            self._nums[name], self._names[num] = num, name
            return num

    def agent_name(self, num: int) -> str:
        with self._lock:
            return self._names.get(int(num), str(int(num)))

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def start(self) -> None:
        import zenoh

        o = self.options
        _single_threaded_libraries()
        self._load_keyframe_index()
        for num in self.store.agents():
            self.agent_name(num)
        self._dirty = bool(self.store.agents())
        self._session = zenoh.open(build_config(self.zenoh_options))
        s = self._session
        remote = zenoh.Locality.REMOTE
        for topic in ("keyframe", "window", "info"):
            self._decls.append(s.declare_subscriber(keys.all_agents_key(o.fleet, topic), self._on_sample,
                                                    allowed_origin=remote))
        self._decls.append(s.declare_queryable(keys.hub_key(o.fleet, "history"), self._on_query, complete=True))
        self._merge_pub = s.declare_publisher(keys.hub_key(o.fleet, "merge"), encoding=encoding_for("MergeResult"))
        self._decls.append(s.liveliness().declare_subscriber(keys.alive_all_key(o.fleet), self._on_alive,
                                                             history=True))
        for name, target in (("ingest", self._ingest_loop), ("query", self._query_loop),
                             ("recovery", self._recovery_loop), ("consolidation", self._consolidation_loop),
                             ("status", self._status_loop)):
            t = threading.Thread(target=target, name=f"zenvio-hub-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._token = s.liveliness().declare_token(keys.alive_key(o.fleet, "hub", o.hub_id))
        counts = self.store.counts()
        self.events.emit("ready", id=o.hub_id, stored_windows=sum(counts["window"].values()),
                         stored_keyframes=sum(counts["keyframe"].values()), merge_seq=self.merge_seq)
        log.info("hub %s ready: %s windows, %s keyframes stored in %s", o.hub_id, sum(counts["window"].values()),
                 sum(counts["keyframe"].values()), o.db_path)

    def close(self) -> None:
        self._stop.set()
        with self._merge_cv:
            self._merge_cv.notify_all()
        self._ingest_q.put(None)
        self._query_q.put(None)
        self._recover_q.put(None)
        for t in self._threads:
            t.join(timeout=10.0)
        unrefined = self.last_merge is not None and self.last_merge.get("level") != "cm" and len(
            self.last_merge.get("transforms", {})) > 1 and self._refine_due(final=True)
        if self.options.final_consolidation and (self._dirty or unrefined) and self._session is not None:
            # what arrived since the last run is merged once more before leaving (a clean
            # stop), refined when refining has been quick: the last word is the best one
            try:
                self.consolidate_once(self.store, final=True)
            except Exception as exc:
                log.warning("hub: final consolidation failed: %s", exc)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        self.write_status()
        self.status_after_close = self.status()
        self.store.close()
        self.events.emit("closed", id=self.options.hub_id)

    def _load_keyframe_index(self) -> None:
        """Refill the in-memory keyframe index from the store (newest first, up to its size)."""
        from hub.consolidate import _places_keyframe

        limit = self.places_options.max_keyframes or None
        n = 0
        for num in self.store.agents():
            spans = self.store.spans("keyframe", num)
            ids = [r for r, _, _ in sorted(spans, key=lambda s: s[1])][-limit:] if limit else [r for r, _, _ in spans]
            for rec in self.store.query("keyframe", num, record_ids=ids):
                try:
                    self.kfdb.add(_places_keyframe(codec.decode("Keyframe", rec.payload), num))
                    n += 1
                except (ProtocolError, ValueError) as exc:
                    self.rejects.refuse(f"store/keyframe/{num}/{rec.record_id}", exc)
        if n:
            log.info("hub: %d stored keyframes indexed", n)

    # ------------------------------------------------------------------ callbacks: enqueue only
    def _on_sample(self, sample) -> None:
        try:
            self._ingest_q.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            # A dropped window is refetched by the recovery (gap in its ids).
            self.rejects.refuse("ingest", ProtocolError("ingest queue full, dropped", reason="overload"))

    def _on_query(self, query) -> None:
        try:
            self._query_q.put_nowait((time.perf_counter(), query))
        except queue.Full:
            self.rejects.refuse("query", ProtocolError("query queue full, dropped", reason="overload"))

    def _on_alive(self, sample) -> None:
        import zenoh

        self._recover_q.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    # ------------------------------------------------------------------ ingest
    def _ingest_loop(self) -> None:
        while True:
            item = self._ingest_q.get()
            if item is None:
                return
            key, payload = item
            try:
                self._ingest(key, payload)
            except Exception as exc:  # the hub stays alive through bad input
                self.rejects.refuse(key, exc)

    def _ingest(self, key: str, payload: bytes) -> None:
        parsed = keys.parse_key(key)
        kind = parsed.message_type
        if kind not in ("HistoryWindow", "Keyframe", "AgentInfo"):
            return
        self.meter.received(kind, len(payload))
        try:
            msg = codec.decode(kind, payload)
        except ProtocolError as exc:
            self.rejects.refuse(key, exc)
            return
        if msg.agent_id != parsed.member:
            self.rejects.refuse(key, ProtocolError(f"agent id {msg.agent_id!r} on {key}", reason="field"))
            return
        name = parsed.member
        with self._lock:
            self.received[kind] += 1
        if kind == "AgentInfo":
            self.store.set_meta(f"agent_info/{name}", payload.hex())
            with self._lock:
                old = self._infos.get(name)
                self._infos[name] = msg
            if KEYFRAME_HISTORY_CAPABILITY in msg.capabilities and (
                    old is None or KEYFRAME_HISTORY_CAPABILITY not in old.capabilities):
                self.request_recovery(name)  # its keyframes can be fetched now
            return
        if kind == "HistoryWindow":
            self.store_window(msg, payload, source="live")
        else:
            self.store_keyframe(msg, payload)

    def store_window(self, w: codec.HistoryWindow, payload: bytes, source: str) -> bool:
        """Durably store one window (idempotent); schedules recovery on a gap in its ids."""
        name = w.agent_id
        num = self.agent_num(name)
        span = (to_ns(w.t_start), to_ns(w.t_end))
        inserted = self.store.put("window", num, int(w.window_id), *span, payload)
        if not inserted and self.store.span("window", num, w.window_id) != span:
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
                spans = self.store.spans("window", num)
                ids = [s[0] for s in spans if s[0] != w.window_id]
                prev = max(ids) if ids else -1
            if source == "live" and w.window_id > prev + 1:
                gap = True
            self._max_window[name] = max(prev, int(w.window_id))
            if inserted:
                self.stored_new[name] += 1
                self._new_windows += 1
                self._dirty = True
                if source == "recovery":
                    self.recovered[name] += 1
                if self.options.consolidation_windows and self._new_windows >= self.options.consolidation_windows:
                    self._merge_cv.notify_all()
        if gap:
            self.request_recovery(name)
        return inserted

    def store_keyframe(self, kf: codec.Keyframe, payload: bytes, source: str = "live") -> bool:
        """Durably store one keyframe (idempotent) and index it for descriptor queries."""
        from hub.consolidate import _places_keyframe

        num = self.agent_num(kf.agent_id)
        inserted = self.store.put("keyframe", num, int(kf.frame_id), to_ns(kf.t), to_ns(kf.t), payload)
        if inserted and len(kf.track_ids):
            self.kfdb.add(_places_keyframe(kf, num))
            with self._lock:
                self._dirty = True
        if inserted and source == "recovery":
            with self._lock:
                self.recovered_keyframes[kf.agent_id] += 1
        return inserted

    # ------------------------------------------------------------------ queries
    def _query_loop(self) -> None:
        reader = HistoryStore(self.options.db_path, self.options.store_options())
        try:
            while True:
                item = self._query_q.get()
                if item is None:
                    return
                t_arrived, query = item
                try:
                    answer(self, reader, query)
                except Exception as exc:
                    self.rejects.refuse(str(query.key_expr), exc)
                    try:
                        query.reply_err(str(exc))
                    except Exception:
                        pass
                finally:
                    query.drop()
                    with self._lock:
                        self.queries += 1
                        self.query_latency_s.append(time.perf_counter() - t_arrived)
                        del self.query_latency_s[:-1000]
        finally:
            reader.close()

    # ------------------------------------------------------------------ recovery
    def request_recovery(self, name: str) -> None:
        with self._lock:
            if name in self._recover_pending:
                return
            self._recover_pending.add(name)
        self._recover_q.put(("recover", name))

    def _recovery_loop(self) -> None:
        next_sweep = time.monotonic() + self.options.recovery_interval_s
        while not self._stop.is_set():
            try:
                item = self._recover_q.get(timeout=max(0.01, next_sweep - time.monotonic()))
            except queue.Empty:
                item = ("sweep",)
            if item is None:
                return
            try:
                if item[0] == "alive":
                    self._membership(item[1], item[2])
                elif item[0] == "recover":
                    with self._lock:
                        self._recover_pending.discard(item[1])
                    self.recover(item[1])
                elif item[0] == "sweep":
                    next_sweep = time.monotonic() + self.options.recovery_interval_s
                    with self._lock:
                        alive = sorted(self._alive)
                    for name in alive:
                        self.request_recovery(name)
            except Exception as exc:
                self.rejects.refuse(f"recovery/{item[1] if len(item) > 1 else ''}", exc)

    def _membership(self, key: str, joined: bool) -> None:
        parsed = keys.parse_key(key)
        if parsed.topic != "agent":
            if parsed.member != self.options.hub_id:
                self.events.emit("join" if joined else "leave", role=parsed.topic, id=parsed.member)
            return
        name = parsed.member
        with self._lock:
            (self._alive.add if joined else self._alive.discard)(name)
        self.events.emit("join" if joined else "leave", role="agent", id=name)
        if joined:
            self.request_recovery(name)

    def keyframe_history_supported(self, name: str) -> bool | None:
        """Whether agent ``name`` answers keyframe history queries (its AgentInfo
        capabilities); None while no AgentInfo has arrived."""
        with self._lock:
            info = self._infos.get(name)
        return None if info is None else KEYFRAME_HISTORY_CAPABILITY in info.capabilities

    def _recovered(self, name: str, kind: str, t_start: float, t_end: float):
        """(message, payload) of every valid ``kind`` (HistoryWindow | Keyframe) of agent
        ``name`` its history queryable returns for a HistoryRequest [t_start, t_end] s;
        malformed replies are refused and counted, others' messages skipped."""
        import zenoh

        key = keys.agent_history_key(self.options.fleet, name)
        req = codec.HistoryRequest(self.options.hub_id, int(time.time_ns() & 0x7FFFFFFF), t_start, t_end, name)
        params = "?kind=keyframe" if kind == "Keyframe" else ""
        # consolidation NONE: every reply comes on the same key, and the default
        # consolidation would keep only the last one.
        replies = self._session.get(key + params, payload=codec.encode(req), encoding=encoding_for("HistoryRequest"),
                                    consolidation=zenoh.ConsolidationMode.NONE,
                                    timeout=self.options.recovery_timeout_s)
        for r in replies:
            if r.ok is None:
                continue
            if kind == "Keyframe" and not str(r.ok.encoding).endswith("Keyframe"):
                continue  # an agent that ignored kind=keyframe (answered windows)
            data = r.ok.payload.to_bytes()
            try:
                msg = codec.decode(kind, data)
            except ProtocolError as exc:
                self.rejects.refuse(key, exc)
                continue
            if msg.agent_id == name:
                self.meter.received(f"{kind}(recovery)", len(data))
                yield msg, data

    def recover(self, name: str) -> int:
        """Fetch the windows of agent ``name`` the store misses from its history queryable,
        then the keyframes of the same gaps (``recover_keyframes``); returns how many
        windows were stored."""
        num = self.agent_num(name)
        o = self.store.options
        spans = self.store.spans("window", num)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        window_gaps = missing_ranges(spans, at_limit, o.max_age_s)
        stored = 0
        for t_start, t_end in window_gaps:
            for w, data in self._recovered(name, "HistoryWindow", t_start, t_end):
                stored += self.store_window(w, data, source="recovery")
        n_kf = self.recover_keyframes(name, window_gaps if spans else [])
        if stored or n_kf:
            with self._lock:
                total, total_kf = self.recovered[name], self.recovered_keyframes[name]
            log.warning("hub: recovered %d windows and %d keyframes from agent %s (%d and %d in total)", stored,
                        n_kf, name, total, total_kf)
            self.events.emit("recovered", agent=name, windows=stored, keyframes=n_kf, total=total,
                             total_keyframes=total_kf)
        return stored

    def recover_keyframes(self, name: str, window_gaps: list[tuple[float, float]] = ()) -> int:
        """Fetch the keyframes of agent ``name`` the store may miss (keyframe_missing_ranges)
        from ``.../agent/<id>/history?kind=keyframe``; returns how many were stored. Agents
        without the ``keyframe_history`` capability are not asked (logged once)."""
        supported = self.keyframe_history_supported(name)
        if not supported:
            if supported is False and name not in self._kf_unsupported_logged:
                self._kf_unsupported_logged.add(name)
                log.warning("hub: agent %s does not serve keyframe history (no '%s' capability): keyframes it "
                            "published while the hub was down cannot be recovered", name,
                            KEYFRAME_HISTORY_CAPABILITY)
            return 0
        num = self.agent_num(name)
        o = self.store.options
        spans = self.store.spans("keyframe", num)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        stored = 0
        for t_start, t_end in keyframe_missing_ranges(spans, window_gaps, at_limit):
            for kf, data in self._recovered(name, "Keyframe", t_start, t_end):
                stored += self.store_keyframe(kf, data, source="recovery")
        return stored

    # ------------------------------------------------------------------ consolidation
    def _consolidation_loop(self) -> None:
        o = self.options
        reader = HistoryStore(o.db_path, o.store_options())
        try:
            while not self._stop.is_set():
                deadline = time.monotonic() + o.consolidation_period_s
                with self._merge_cv:
                    while not self._stop.is_set():
                        left = deadline - time.monotonic()
                        by_count = o.consolidation_windows and self._new_windows >= o.consolidation_windows
                        if by_count or left <= 0:
                            break
                        self._merge_cv.wait(left)
                    if self._stop.is_set():
                        return
                    if not self._dirty:
                        continue
                    self._dirty = False
                    self._new_windows = 0
                try:
                    self.consolidate_once(reader)
                except Exception as exc:
                    with self._lock:
                        self.merge_errors += 1
                    log.exception("hub: consolidation failed: %s", exc)
                    self.events.emit("merge_error", error=str(exc))
        finally:
            reader.close()

    def snapshot_limits(self, reader: HistoryStore, n_agents: int, rss_bytes: int | None = None) -> tuple[int, int]:
        """(windows, keyframes) per agent a consolidation may hold: the configured caps,
        lowered so that the decoded snapshot (about SNAPSHOT_EXPANSION x the stored
        bytes) stays within SNAPSHOT_BUDGET_SHARE of the memory budget and within half
        of what the budget has left above the current RSS, times ``snapshot_scale``."""
        o = self.options
        total = o.memory_budget_mb * 1e6
        rss = _rss_bytes() if rss_bytes is None else rss_bytes
        share = min(total * SNAPSHOT_BUDGET_SHARE, 0.5 * max(0.0, total - rss))
        budget = share * self.snapshot_scale / max(1, n_agents)
        limits = []
        for kind, cap in (("window", o.consolidation_max_windows), ("keyframe", o.consolidation_max_keyframes)):
            size = reader.mean_payload_bytes(kind) * SNAPSHOT_EXPANSION
            # half of each agent's share for windows, half for keyframes
            limits.append(int(max(1, min(cap, 0.5 * budget // size))) if size > 0 else cap)
        return limits[0], limits[1]

    def snapshot(self, reader: HistoryStore) -> list[AgentHistory]:
        """The newest stored windows and keyframes of every agent (bounded per agent)."""
        out = []
        nums = reader.agents()
        max_w, max_k = self.snapshot_limits(reader, len(nums))
        self.snapshot_limit = (max_w, max_k)
        for num in nums:
            name = self.agent_name(num)
            newest = lambda kind, n: [r for r, _, _ in sorted(reader.spans(kind, num), key=lambda s: s[1])][-n:]
            windows = [codec.decode("HistoryWindow", r.payload)
                       for r in reader.query("window", num, record_ids=newest("window", max_w))]
            kfs = [codec.decode("Keyframe", r.payload)
                   for r in reader.query("keyframe", num, record_ids=newest("keyframe", max_k))]
            with self._lock:
                info = self._infos.get(name)
            h = AgentHistory(name, num, windows, kfs)
            if info is not None and info.calibration is not None:
                h.R_CtoI = np.asarray(info.calibration.R_CtoI, float)
                h.p_CinI = np.asarray(info.calibration.p_CinI, float)
                h.calibration = info.calibration
            elif name not in self._warned_calibration:
                # without its camera-IMU extrinsics the agent's features triangulate wrongly
                # (and are gated out): it will not merge until its AgentInfo arrives.
                self._warned_calibration.add(name)
                log.warning("hub: no AgentInfo (calibration) from agent %s yet: identity extrinsics assumed", name)
            out.append(h)
        return out

    def _refine_due(self, final: bool) -> bool:
        o = self.options
        if o.refine_period_s <= 0:
            return False
        if final:  # the stop waits on it: only when the last consolidation and refinement were quick
            return (self._last_refine_t is not None
                    and self._last_refine_s + self._last_consolidation_s < REFINE_FINAL_MAX_S)
        return self._last_refine_t is None or time.monotonic() - self._last_refine_t >= o.refine_period_s

    def _refine_inplace(self, agents: list, result) -> dict:
        """CM refinement of ``result`` (its transforms replaced, the 4-dof ones kept in
        ``result.initialization``) when the memory budget has room; returns the stats
        (``reason`` when it did not run)."""
        budget = self.options.memory_budget_mb * 1e6
        limit = 0.5 * max(0.0, budget - _rss_bytes())
        t0 = time.perf_counter()
        out, st = refine(agents, result, RefineOptions(), memory_limit_bytes=limit)
        self._last_refine_t = time.monotonic()
        if out is not None:
            self._last_refine_s = time.perf_counter() - t0
            result.initialization = result.transforms
            result.transforms = out
            result.stats.update(level_refined=1.0, refine_iterations=st["iterations"],
                                refine_constraints=st["constraints"], refine_s=st["refine_s"],
                                refine_max_shift_m=st["max_shift_m"])
        elif st.get("reason") != "one_agent":
            log.info("hub: no CM refinement: %s", st.get("reason"))
        return st

    def consolidate_once(self, reader: HistoryStore | None = None, final: bool = False) -> codec.MergeResult:
        """One consolidation run: snapshot, merge (and refine when due), publish MergeResult."""
        o = self.options
        self.merge_running.set()
        with self._lock:
            self._dirty = False  # this run covers everything stored before its snapshot
            self._new_windows = 0
        try:
            t0 = time.perf_counter()
            agents = self.snapshot(reader or self.store)
            self.events.emit("merge_started", seq=self.merge_seq + 1, agents=[a.agent_id for a in agents],
                             windows=sum(len(a.windows) for a in agents))
            if o.consolidation_stall_s > 0:  # artificial stall (tests): serving must not notice
                self._stop.wait(o.consolidation_stall_s)
            rng = np.random.default_rng([o.seed, self.merge_seq + 1])
            result = consolidate(agents, rng, ConsolidateOptions(min_common_features=o.min_common_features),
                                 self.places_options)
            self._last_consolidation_s = time.perf_counter() - t0
            refine_stats = self._refine_inplace(agents, result) if (
                len(result.transforms) > 1 and self._refine_due(final)) else {"reason": "not_due"}
            self.merge_seq += 1
            msg = merge_result(result, o.hub_id, self.merge_seq, time.time())
            msg.stats["wall_s"] = time.perf_counter() - t0
            msg.stats["snapshot_windows_per_agent"] = float(self.snapshot_limit[0])
            msg.stats["snapshot_keyframes_per_agent"] = float(self.snapshot_limit[1])
            data = codec.encode(msg)
            if self._merge_pub is not None:
                self._merge_pub.put(data)
                self.meter.sent("MergeResult", len(data))
            self.store.set_meta("merge_seq", str(self.merge_seq))
            summary = {"seq": self.merge_seq, "root": result.root, "components": result.components,
                       "common_features": result.common_features, "pairs": result.pairs,
                       "transforms": {a: {"q_AtoRoot": q.tolist(), "p_AinRoot": p.tolist(),
                                          "covariance_diag": np.diag(c).tolist()}
                                      for a, (q, p, c) in result.transforms.items()},
                       "stats": msg.stats, "level": "cm" if result.initialization is not None else "initialization",
                       "refine": {k: (v if isinstance(v, str) else float(v)) for k, v in refine_stats.items()}}
            if result.initialization is not None:
                summary["initialization"] = {a: {"q_AtoRoot": q.tolist(), "p_AinRoot": p.tolist()}
                                             for a, (q, p, c) in result.initialization.items()}
            tmp = Path(o.data_dir) / "merge_latest.json.tmp"
            tmp.write_text(json.dumps(summary, indent=1, default=float), encoding="utf-8")
            os.replace(tmp, Path(o.data_dir) / "merge_latest.json")
            with self._lock:
                self.merges += 1
                self.last_merge = summary
            self.events.emit("merge", seq=self.merge_seq, root=result.root, merged=sorted(result.transforms),
                             components=result.components, common_features=result.common_features,
                             run_s=msg.stats.get("run_s"), wall_s=msg.stats["wall_s"], level=summary["level"],
                             refine_iterations=msg.iterations)
            return msg
        finally:
            self.merge_running.clear()

    # ------------------------------------------------------------------ memory budget
    def enforce_memory_budget(self, rss_bytes: int | None = None) -> dict | None:
        """Keep the RSS within ``memory_budget_mb``: above MEMORY_HIGH_WATER of it, evict
        the oldest keyframes of the in-memory index (enough to bring the RSS to the middle
        of the water marks at the measured bytes per keyframe, at least a quarter, never below MIN_INDEX_KEYFRAMES; the cap
        stays lowered), halve ``snapshot_scale`` (coarser consolidations) and release the
        freed heap. Below MEMORY_LOW_WATER the scale and the cap double back towards
        1 and the configured cap. Returns the
        action taken (also in ``memory_actions`` and an event ``memory``), or None.
        rss_bytes: the measured RSS (None: measure now)."""
        o = self.options
        budget = o.memory_budget_mb * 1e6
        rss = _rss_bytes() if rss_bytes is None else int(rss_bytes)
        self.peak_rss_bytes = max(self.peak_rss_bytes, rss)
        if not o.memory_enforce:
            return None
        if rss <= MEMORY_HIGH_WATER * budget:
            full_cap = self.places_options.max_keyframes
            cap = self.kfdb.options.max_keyframes
            if rss < MEMORY_LOW_WATER * budget and (self.snapshot_scale < 1.0 or cap < full_cap):
                self.snapshot_scale = min(1.0, 2.0 * self.snapshot_scale)
                cap = min(full_cap, 2 * cap)
                self.kfdb.options = self.kfdb.options.replace(max_keyframes=cap)
                return self._memory_action({"action": "relax", "rss_bytes": rss, "index_cap": cap,
                                            "snapshot_scale": self.snapshot_scale})
            return None
        n = len(self.kfdb)
        if n <= MIN_INDEX_KEYFRAMES and self.snapshot_scale <= MIN_SNAPSHOT_SCALE:
            if not self._memory_floor_logged:  # nothing left to shed: say so once, not every second
                self._memory_floor_logged = True
                log.warning("hub: RSS %.0f MB above %.0f%% of the memory budget %.0f MB with nothing left to shed "
                            "(index at %d keyframes, merge share at its minimum): raise --memory-budget-mb",
                            rss / 1e6, 100 * MEMORY_HIGH_WATER, budget / 1e6, n)
            return None
        per_kf = max(1.0, self.store.mean_payload_bytes("keyframe") * INDEX_BYTES_PER_PAYLOAD_BYTE)
        excess = rss - 0.5 * (MEMORY_LOW_WATER + MEMORY_HIGH_WATER) * budget
        keep = max(MIN_INDEX_KEYFRAMES, min(int(0.75 * n), n - math.ceil(excess / per_kf)))
        evicted = 0
        if keep < n:
            for kf in self.kfdb.keyframes()[: n - keep]:  # oldest first
                evicted += self.kfdb.remove(kf.agent_id, kf.frame_id)
        cap = max(MIN_INDEX_KEYFRAMES, min(keep, self.kfdb.options.max_keyframes or keep))
        self.kfdb.options = self.kfdb.options.replace(max_keyframes=cap)
        self.snapshot_scale = max(MIN_SNAPSHOT_SCALE, 0.5 * self.snapshot_scale)
        with self._lock:
            del self.query_latency_s[:-100]
        _release_heap()
        after = _rss_bytes() if rss_bytes is None else None
        act = {"action": "shed", "rss_bytes": rss, "rss_after_bytes": after, "budget_bytes": int(budget),
               "index_evicted": evicted, "index_cap": cap, "snapshot_scale": self.snapshot_scale}
        log.warning("hub: RSS %.0f MB above %.0f%% of the memory budget %.0f MB: evicted %d keyframes from the "
                    "index (cap %d), merge share x%.3g%s", rss / 1e6, 100 * MEMORY_HIGH_WATER, budget / 1e6,
                    evicted, cap, self.snapshot_scale, f", RSS now {after / 1e6:.0f} MB" if after else "")
        return self._memory_action(act)

    def _memory_action(self, act: dict) -> dict:
        act["t_s"] = time.monotonic() - self._t_start
        with self._lock:
            self.memory_actions.append(act)
            del self.memory_actions[:-50]
            self.memory_actions_total += 1
        self.events.emit("memory", **act)
        return act

    def memory_status(self, rss: int | None = None) -> dict:
        rss = _rss_bytes() if rss is None else rss
        with self._lock:
            return {"budget_bytes": int(self.options.memory_budget_mb * 1e6), "rss_bytes": rss,
                    "peak_rss_bytes": max(self.peak_rss_bytes, rss), "enforced": self.options.memory_enforce,
                    "index_keyframes": len(self.kfdb), "index_cap": self.kfdb.options.max_keyframes,
                    "snapshot_scale": self.snapshot_scale, "snapshot_limit": list(self.snapshot_limit),
                    "actions_total": self.memory_actions_total, "actions": list(self.memory_actions[-10:])}

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        import psutil

        counts = self.store.counts()
        with self._lock:
            lat = sorted(self.query_latency_s)
            st = {
                "hub_id": self.options.hub_id, "fleet": self.options.fleet,
                "uptime_s": time.monotonic() - self._t_start,
                "stored": {k: {self.agent_name(a): n for a, n in v.items()} for k, v in counts.items()},
                "window_id_runs": {},
                "received": dict(self.received), "stored_new": dict(self.stored_new),
                "recovered": dict(self.recovered), "recovered_total": sum(self.recovered.values()),
                "recovered_keyframes": dict(self.recovered_keyframes),
                "recovered_keyframes_total": sum(self.recovered_keyframes.values()),
                "keyframe_recovery": {n: ("supported" if KEYFRAME_HISTORY_CAPABILITY in i.capabilities
                                          else "unsupported") for n, i in self._infos.items()},
                "conflicts": dict(self.conflicts),
                "alive_agents": sorted(self._alive),
                "queries": self.queries,
                "query_latency_s": {"median": lat[len(lat) // 2] if lat else None, "max": lat[-1] if lat else None},
                "merges": self.merges, "merge_seq": self.merge_seq, "merge_errors": self.merge_errors,
                "merge_running": self.merge_running.is_set(),
                "rejected_total": self.rejects.total,
                "keyframes_indexed": len(self.kfdb),
                "rss_bytes": psutil.Process().memory_info().rss,
                "memory_budget_bytes": int(self.options.memory_budget_mb * 1e6),
            }
        st["memory"] = self.memory_status(st["rss_bytes"])
        st["keyframe_id_runs"] = {}
        for num in counts["window"]:
            st["window_id_runs"][self.agent_name(num)] = id_runs(self.store.ids("window", num))
        for num in counts["keyframe"]:
            st["keyframe_id_runs"][self.agent_name(num)] = id_runs(self.store.ids("keyframe", num))
        return st

    def write_status(self) -> None:
        try:
            path = Path(self.options.data_dir) / "status.json"
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(self.status(), indent=1), encoding="utf-8")
            os.replace(tmp, path)
        except Exception as exc:  # status is informative only
            log.warning("hub: status not written: %s", exc)

    def _status_loop(self) -> None:
        warned = False
        while not self._stop.wait(self.options.status_interval_s):
            try:
                self.enforce_memory_budget()
            except Exception as exc:  # shedding is best effort; serving goes on
                log.warning("hub: memory budget enforcement failed: %s", exc)
            self.write_status()
            rss, budget = _rss_bytes(), self.options.memory_budget_mb * 1e6
            if rss > budget and not warned:
                warned = True
                log.warning("hub: RSS %.0f MB above the memory budget %.0f MB%s", rss / 1e6, budget / 1e6,
                            "" if self.options.memory_enforce else " (memory_enforce off)")
