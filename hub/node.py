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
  missing ones from the agent's history queryable (``recovered N windows``);
* consolidation: every ``consolidation_period_s`` or ``consolidation_windows`` new
  windows, reads a snapshot through its own connection, merges, publishes MergeResult;
* status: ``<data_dir>/status.json`` every ``status_interval_s`` (counts, recovery,
  merges, RSS against the memory budget).

History queries (selector parameters, all optional; times in s):
    zv/<fleet>/hub/history?kind=window|keyframe;agent=ID;t0=S;t1=S;ids=1,2;limit=N
        -> the stored messages (HistoryWindow / Keyframe payloads, as received),
           oldest first per agent; attachment JSON {"agent_id", "record_id"}
    payload HistoryRequest -> windows of req.agent_id (empty = all) overlapping the range
    payload Keyframe (encoding ...Keyframe) [;exclude=ID;top_k=N] -> by descriptor: the
        stored keyframes that match it (verified), best first; attachment JSON with
        n_inliers, inlier_ratio, score, pairs [[query track, stored track], ...]
    ?kind=status -> JSON: counts, window ids per agent, recovery and merge counters
"""
from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from hub.consolidate import AgentHistory, ConsolidateOptions, consolidate, merge_result
from hub.service_options import HubOptions
from hub.store import HistoryStore
from protocol import codec, keys
from protocol.codec import ProtocolError
from protocol.traffic import BandwidthMeter, encoding_for
from protocol.zenoh_config import ZenohOptions, build_config
from zenvio.lifecycle import EventLog, RejectLog

log = logging.getLogger(__name__)

T_MIN_S, T_MAX_S = -1e6, 1e9  # "all time" for history requests (int64 ns on the wire)
EPS_S = 1e-6  # windows are (t_start, t_end]: excluding a stored neighbour's end point
NAME_BASE = 1_000_000  # store numbers of agents whose wire id is not a plain integer
SNAPSHOT_BUDGET_SHARE = 0.25  # of the memory budget, for one consolidation's snapshot
SNAPSHOT_EXPANSION = 3.0  # decoded / stored bytes (dense covariances, float64 arrays)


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


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def missing_ranges(spans: list[tuple[int, int, int]], at_count_limit: bool = False,
                   max_age_s: float | None = None) -> list[tuple[float, float]]:
    """Time ranges (s) that hold the windows missing from ``spans`` [(id, t0_ns, t1_ns)]
    sorted by id: before the first stored id (unless retention dropped those: at the
    count limit, or older than max_age_s), in every gap of ids, and after the last."""
    if not spans:
        return [(T_MIN_S, T_MAX_S)]
    out = []
    first_id, first_t0, _ = spans[0]
    last_t1 = spans[-1][2] * 1e-9
    if first_id > 0 and not at_count_limit:
        start = T_MIN_S if max_age_s is None else last_t1 - max_age_s
        if start < first_t0 * 1e-9 - EPS_S:
            out.append((start, first_t0 * 1e-9 - EPS_S))
    for (a, _, a1), (b, b0, _) in zip(spans[:-1], spans[1:]):
        if b > a + 1:
            out.append((a1 * 1e-9 + EPS_S, b0 * 1e-9 - EPS_S))
    out.append((last_t1 + EPS_S, T_MAX_S))
    return out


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
        if self.options.final_consolidation and self._dirty and self._session is not None:
            # what arrived since the last run is merged once more before leaving (a clean stop)
            try:
                self.consolidate_once(self.store)
            except Exception as exc:
                log.warning("hub: final consolidation failed: %s", exc)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        self.write_status()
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
                self._infos[name] = msg
            return
        if kind == "HistoryWindow":
            self.store_window(msg, payload, source="live")
        else:
            self.store_keyframe(msg, payload)

    def store_window(self, w: codec.HistoryWindow, payload: bytes, source: str) -> bool:
        """Durably store one window (idempotent); schedules recovery on a gap in its ids."""
        name = w.agent_id
        num = self.agent_num(name)
        span = (_ns(w.t_start), _ns(w.t_end))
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

    def store_keyframe(self, kf: codec.Keyframe, payload: bytes) -> bool:
        from hub.consolidate import _places_keyframe

        num = self.agent_num(kf.agent_id)
        inserted = self.store.put("keyframe", num, int(kf.frame_id), _ns(kf.t), _ns(kf.t), payload)
        if inserted and len(kf.track_ids):
            self.kfdb.add(_places_keyframe(kf, num))
            with self._lock:
                self._dirty = True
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
                    self._answer(reader, query)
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

    def _answer(self, reader: HistoryStore, query) -> None:
        params = query.parameters
        get = lambda k: params.get(k)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        schema = str(query.encoding) if payload else ""
        kind = get("kind") or "window"
        if schema.endswith("Keyframe"):
            return self._answer_descriptor(reader, query, codec.decode("Keyframe", payload), get)
        agent = get("agent")
        t0 = float(get("t0")) if get("t0") else None
        t1 = float(get("t1")) if get("t1") else None
        ids = [int(x) for x in get("ids").split(",") if x.strip()] if get("ids") else None
        limit = int(get("limit")) if get("limit") else 10000
        if schema.endswith("HistoryRequest"):
            req = codec.decode("HistoryRequest", payload)
            kind, t0, t1 = "window", req.t_start, req.t_end
            agent = req.agent_id or None
        if kind == "status":
            data = json.dumps(self.status()).encode()
            query.reply(query.key_expr, data, encoding="application/json")
            return
        if kind not in ("window", "keyframe"):
            raise ValueError(f"hub history: kind={kind!r} (expected window, keyframe or status)")
        num = self.agent_num(agent) if agent is not None else None
        t_range = None if t0 is None and t1 is None else (
            _ns(T_MIN_S if t0 is None else t0), _ns(T_MAX_S if t1 is None else t1))
        msg_kind = "HistoryWindow" if kind == "window" else "Keyframe"
        enc = encoding_for(msg_kind)
        for rec in reader.query(kind, num, t_range, ids, limit):
            att = json.dumps({"agent_id": self.agent_name(rec.agent_id), "record_id": rec.record_id}).encode()
            query.reply(query.key_expr, rec.payload, encoding=enc, attachment=att)
            self.meter.sent(f"{msg_kind}(query)", len(rec.payload))

    def _answer_descriptor(self, reader: HistoryStore, query, kf: codec.Keyframe, get) -> None:
        exclude = get("exclude")
        top_k = int(get("top_k")) if get("top_k") else None
        matches = self.kfdb.query(kf.keypoints, kf.descriptors, kf.track_ids,
                                  exclude_agent=self.agent_num(exclude) if exclude else None, top_k=top_k)
        enc = encoding_for("Keyframe")
        own = (self.agent_num(kf.agent_id), int(kf.frame_id))
        for m in matches:
            if (m.agent_id, m.frame_id) == own:
                continue
            recs = reader.query("keyframe", m.agent_id, record_ids=[m.frame_id])
            if not recs:
                continue  # evicted from the store since it was indexed
            att = json.dumps({"agent_id": self.agent_name(m.agent_id), "record_id": m.frame_id,
                              "n_inliers": int(m.n_inliers), "inlier_ratio": float(m.inlier_ratio),
                              "score": float(m.score), "pairs": m.pairs.tolist()}).encode()
            query.reply(query.key_expr, recs[0].payload, encoding=enc, attachment=att)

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

    def recover(self, name: str) -> int:
        """Fetch the windows of agent ``name`` the store misses from its history queryable;
        returns how many were stored."""
        import zenoh

        num = self.agent_num(name)
        o = self.store.options
        spans = self.store.spans("window", num)
        at_limit = o.max_records_per_agent is not None and len(spans) >= o.max_records_per_agent
        key = keys.agent_history_key(self.options.fleet, name)
        got = stored = 0
        for t_start, t_end in missing_ranges(spans, at_limit, o.max_age_s):
            req = codec.HistoryRequest(self.options.hub_id, int(time.time_ns() & 0x7FFFFFFF), t_start, t_end, name)
            # consolidation NONE: every reply comes on the same key, and the default
            # consolidation would keep only the last one.
            replies = self._session.get(key, payload=codec.encode(req), encoding=encoding_for("HistoryRequest"),
                                        consolidation=zenoh.ConsolidationMode.NONE,
                                        timeout=self.options.recovery_timeout_s)
            for r in replies:
                if r.ok is None:
                    continue
                data = r.ok.payload.to_bytes()
                try:
                    w = codec.decode("HistoryWindow", data)
                except ProtocolError as exc:
                    self.rejects.refuse(key, exc)
                    continue
                if w.agent_id != name:
                    continue
                got += 1
                self.meter.received("HistoryWindow(recovery)", len(data))
                stored += self.store_window(w, data, source="recovery")
        if stored:
            with self._lock:
                total = self.recovered[name]
            log.warning("hub: recovered %d windows from agent %s (%d in total)", stored, name, total)
            self.events.emit("recovered", agent=name, windows=stored, total=total)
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

    def snapshot_limits(self, reader: HistoryStore, n_agents: int) -> tuple[int, int]:
        """(windows, keyframes) per agent a consolidation may hold: the configured caps,
        lowered so that the decoded snapshot (about SNAPSHOT_EXPANSION x the stored
        bytes) stays within SNAPSHOT_BUDGET_SHARE of the memory budget."""
        o = self.options
        budget = o.memory_budget_mb * 1e6 * SNAPSHOT_BUDGET_SHARE / max(1, n_agents)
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
            elif name not in self._warned_calibration:
                # without its camera-IMU extrinsics the agent's features triangulate wrongly
                # (and are gated out): it will not merge until its AgentInfo arrives.
                self._warned_calibration.add(name)
                log.warning("hub: no AgentInfo (calibration) from agent %s yet: identity extrinsics assumed", name)
            out.append(h)
        return out

    def consolidate_once(self, reader: HistoryStore | None = None) -> codec.MergeResult:
        """One consolidation run: snapshot, merge, publish MergeResult."""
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
                       "stats": msg.stats, "level": "initialization"}
            tmp = Path(o.data_dir) / "merge_latest.json.tmp"
            tmp.write_text(json.dumps(summary, indent=1, default=float), encoding="utf-8")
            os.replace(tmp, Path(o.data_dir) / "merge_latest.json")
            with self._lock:
                self.merges += 1
                self.last_merge = summary
            self.events.emit("merge", seq=self.merge_seq, root=result.root, merged=sorted(result.transforms),
                             components=result.components, common_features=result.common_features,
                             run_s=msg.stats.get("run_s"), wall_s=msg.stats["wall_s"])
            return msg
        finally:
            self.merge_running.clear()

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
                "window_ids": {},
                "received": dict(self.received), "stored_new": dict(self.stored_new),
                "recovered": dict(self.recovered), "recovered_total": sum(self.recovered.values()),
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
        for num in counts["window"]:
            st["window_ids"][self.agent_name(num)] = sorted(self.store.ids("window", num))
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
        while not self._stop.wait(self.options.status_interval_s):
            self.write_status()
            st = self.status()
            if st["rss_bytes"] > st["memory_budget_bytes"]:
                log.warning("hub: RSS %.0f MB above the memory budget %.0f MB", st["rss_bytes"] / 1e6,
                            st["memory_budget_bytes"] / 1e6)


# ====================================================================== client side


def query_hub(session, fleet: str, *, kind: str = "window", agent: str | None = None,
              t_range: tuple[float, float] | None = None, ids: list[int] | None = None, limit: int | None = None,
              keyframe: codec.Keyframe | None = None, exclude: str | None = None, top_k: int | None = None,
              timeout_s: float = 5.0) -> list[tuple[dict, object]]:
    """Ask the hub's history queryable; returns [(attachment dict, decoded message)].

    kind "window" | "keyframe" with filters agent / t_range (s) / ids / limit; or
    ``keyframe`` given: by descriptor (matches best first, attachment with pairs);
    kind "status": [(status dict, None)].
    """
    import zenoh

    params = [] if keyframe is not None else [f"kind={kind}"]
    if agent is not None:
        params.append(f"agent={agent}")
    if t_range is not None:
        params += [f"t0={float(t_range[0])!r}", f"t1={float(t_range[1])!r}"]
    if ids is not None:
        params.append("ids=" + ",".join(str(int(i)) for i in ids))
    if limit is not None:
        params.append(f"limit={int(limit)}")
    if exclude is not None:
        params.append(f"exclude={exclude}")
    if top_k is not None:
        params.append(f"top_k={int(top_k)}")
    selector = keys.hub_key(fleet, "history") + ("?" + ";".join(params) if params else "")
    kw = {}
    if keyframe is not None:
        kw = {"payload": codec.encode(keyframe), "encoding": encoding_for("Keyframe")}
    out = []
    for r in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s, **kw):
        if r.ok is None:
            raise ValueError(f"hub history query failed: {r.err.payload.to_bytes().decode(errors='replace')}")
        data = r.ok.payload.to_bytes()
        if kind == "status" and keyframe is None:
            out.append((json.loads(data), None))
            continue
        att = json.loads(r.ok.attachment.to_bytes()) if r.ok.attachment is not None else {}
        msg_kind = "Keyframe" if (keyframe is not None or kind == "keyframe") else "HistoryWindow"
        out.append((att, codec.decode(msg_kind, data)))
    return out
