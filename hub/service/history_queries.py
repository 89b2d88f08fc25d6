"""The hub's history queries: the selector grammar, the hub's answers, the client.

History queries (selector parameters, all optional; times in s):
    zv/<fleet>/hub/history?kind=window|keyframe;agent=ID;t0=S;t1=S;ids=1,2;limit=N
        -> the stored messages (HistoryWindow / Keyframe payloads, as received),
           oldest first per agent; attachment JSON {"agent_id", "record_id"}
    payload HistoryRequest -> windows of req.agent_id (empty = all) overlapping the range
    payload Keyframe (encoding ...Keyframe) [;exclude=ID;top_k=N] -> by descriptor: the
        stored keyframes that match it (verified), best first; attachment JSON with
        n_inliers, inlier_ratio, score, pairs [[query track, stored track], ...]
    ?kind=info[;agent=ID] -> the agents' AgentInfo as last received (kept in the store)
    ?kind=status -> JSON: counts, stored window / keyframe ids per agent as arithmetic runs
        [[first, last, step], ...] (zenvio.hub.service.store.id_runs), recovery and merge counters
    ?kind=map[;agent=ID;t0=S;t1=S;region=X0,Y0,Z0,X1,Y1,Z1;landmarks=1] -> JSON, one reply per
        agent of the latest merged map (the CM refinement's, in its root frame): {"seq",
        "root", "agent", "grid", "t" (K,), "p_IinRoot" (K, 3), "q_ItoRoot" (K, 4), "transform"
        {yaw_rad, t_AinRoot_m, covariance_yaw_t}} of the keyframes in the time range and the
        region (an axis-aligned box in the root frame, m), and with landmarks=1 "landmarks"
        (L, 3) in the region; no reply before the first refinement

Queries are read-only: an agent never stored gets an empty answer (and no store row);
``limit`` is an integer >= 0, at most MAX_QUERY_LIMIT (larger ones are capped), ``top_k``
1..MAX_QUERY_LIMIT. A refused query gets an error reply ``<code>: <short reason>`` (codes:
bad_parameter, bad_kind, bad_payload, store_full, store_corrupt, internal_error); the
exception itself is logged, never sent.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np
import zenoh

from zenvio.hub.service.gaps import T_MAX_S, T_MIN_S, to_ns
from zenvio.hub.service.store import HistoryStore, StoreError
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.codec import ProtocolError
from zenvio.protocol.traffic import encoding_for

QUERY_QUEUE = 1000  # queries waiting; beyond, dropped (the asker times out and may ask again)
MAX_QUERY_LIMIT = 10000  # records one query may return (and its default limit)

log = logging.getLogger(__name__)


class QueryError(ValueError):
    """A query refused for what it asked: ``reason`` is the code of the error reply."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def error_reply(exc: Exception) -> str:
    """The short error reply for a failed query: ``<code>: <reason>`` (no exception text
    unless it is one of ours, written to be read)."""
    if isinstance(exc, QueryError):
        return f"{exc.reason}: {exc}"
    if isinstance(exc, ProtocolError):
        return f"bad_payload: {getattr(exc, 'reason', 'malformed')}"
    if isinstance(exc, StoreError):
        return f"{exc.reason}: the hub's history store is unavailable"
    return "internal_error: see the hub's log"


def _int_param(get, name: str, default: int | None, lo: int, hi: int | None = None) -> int | None:
    raw = get(name)
    if raw is None or raw == "":
        return default
    try:
        v = int(raw)
    except ValueError:
        raise QueryError("bad_parameter", f"{name} must be an integer") from None
    if v < lo:
        raise QueryError("bad_parameter", f"{name} must be >= {lo}")
    return v if hi is None else min(v, hi)


def _float_param(get, name: str) -> float | None:
    raw = get(name)
    if raw is None or raw == "":
        return None
    try:
        v = float(raw)
    except ValueError:
        raise QueryError("bad_parameter", f"{name} must be a number (s)") from None
    if v != v:
        raise QueryError("bad_parameter", f"{name} must be a number (s)")
    return min(max(v, T_MIN_S), T_MAX_S)

# ====================================================================== hub side


class QueryServer:
    """The query thread: answers from its own read connection (so neither a busy ingest nor
    a running consolidation delays an answer), and the count and latencies of its answers."""

    def __init__(self, node):
        self._node = node
        self.queue: queue.Queue = queue.Queue(maxsize=QUERY_QUEUE)
        self._lock = threading.Lock()
        self.answered = 0
        self.latency_s: list[float] = []

    def enqueue(self, query) -> None:
        """From a Zenoh callback: never blocks."""
        try:
            self.queue.put_nowait((time.perf_counter(), query))
        except queue.Full:
            self._node.rejects.refuse("query", ProtocolError("query queue full, dropped", reason="overload"))

    def loop(self) -> None:
        node = self._node
        reader = HistoryStore(node.options.db_path, node.options.store_options())
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    return
                t_arrived, query = item
                try:
                    answer(node, reader, query)
                except Exception as exc:
                    node.rejects.refuse(str(query.key_expr), exc)
                    if not isinstance(exc, (QueryError, ProtocolError, StoreError)):
                        log.exception("hub: history query on %s failed", query.key_expr)
                    try:
                        query.reply_err(error_reply(exc))
                    except Exception:
                        pass
                finally:
                    query.drop()
                    with self._lock:
                        self.answered += 1
                        self.latency_s.append(time.perf_counter() - t_arrived)
                        del self.latency_s[:-1000]
        finally:
            reader.close()

    def forget_old_latencies(self, keep: int = 100) -> None:
        with self._lock:
            del self.latency_s[:-keep]

    def counts(self) -> dict:
        with self._lock:
            lat = sorted(self.latency_s)
            return {"queries": self.answered,
                    "query_latency_s": {"median": lat[len(lat) // 2] if lat else None,
                                        "max": lat[-1] if lat else None}}


def answer(node, reader: HistoryStore, query) -> None:
    """Reply to one query on ``zv/<fleet>/hub/history`` (grammar above) from ``reader``,
    the query thread's own store connection; node: the HubNode (status, agent ids,
    keyframe index, bandwidth meter)."""
    params = query.parameters
    get = lambda k: params.get(k)
    payload = query.payload.to_bytes() if query.payload is not None else b""
    schema = str(query.encoding) if payload else ""
    kind = get("kind") or "window"
    if schema.endswith("Keyframe"):
        return _answer_descriptor(node, reader, query, codec.decode("Keyframe", payload), get)
    agent = get("agent")
    t0, t1 = _float_param(get, "t0"), _float_param(get, "t1")
    try:
        ids = [int(x) for x in get("ids").split(",") if x.strip()] if get("ids") else None
    except ValueError:
        raise QueryError("bad_parameter", "ids must be integers separated by commas") from None
    if ids is not None and len(ids) > MAX_QUERY_LIMIT:
        raise QueryError("bad_parameter", f"at most {MAX_QUERY_LIMIT} ids")
    limit = _int_param(get, "limit", MAX_QUERY_LIMIT, 0, MAX_QUERY_LIMIT)
    if schema.endswith("HistoryRequest"):
        req = codec.decode("HistoryRequest", payload)
        kind, t0, t1 = "window", req.t_start, req.t_end
        agent = req.agent_id or None
    if kind == "status":
        data = json.dumps(node.status()).encode()
        query.reply(query.key_expr, data, encoding="application/json")
        return
    if kind == "info":
        # the agents' AgentInfo as last received (durable: a late joiner needs the
        # calibration of peers that have left to use their history)
        enc = encoding_for("AgentInfo")
        for key, hexed in sorted(reader.meta_items("agent_info/").items()):
            name = key[len("agent_info/"):]
            if agent is None or name == agent:
                query.reply(query.key_expr, bytes.fromhex(hexed), encoding=enc)
        return
    if kind == "map":
        return _answer_map(node, query, agent, t0, t1, get)
    if kind not in ("window", "keyframe"):
        raise QueryError("bad_kind", "kind must be window, keyframe, info, status or map")
    num = node.known_num(agent) if agent is not None else None
    if agent is not None and num is None:
        return  # never stored: an empty answer, and no row for it (queries are read-only)
    t_range = None if t0 is None and t1 is None else (
        to_ns(T_MIN_S if t0 is None else t0), to_ns(T_MAX_S if t1 is None else t1))
    msg_kind = "HistoryWindow" if kind == "window" else "Keyframe"
    enc = encoding_for(msg_kind)
    if limit == 0:
        return
    for rec in reader.query(kind, num, t_range, ids, limit):
        att = json.dumps({"agent_id": node.agent_name(rec.agent_id), "record_id": rec.record_id,
                          "epoch": rec.epoch}).encode()
        query.reply(query.key_expr, rec.payload, encoding=enc, attachment=att)
        node.meter.sent(f"{msg_kind}(query)", len(rec.payload))


def _parse_region(text: str | None):
    if text is None:
        return None
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise QueryError("bad_parameter", "region must be six numbers X0,Y0,Z0,X1,Y1,Z1 (m)") from None
    if len(v) != 6 or not np.all(np.isfinite(v)) or np.any(v[:3] > v[3:]):
        raise QueryError("bad_parameter", "region must be six finite numbers X0,Y0,Z0,X1,Y1,Z1 with X0<=X1, ...")
    return v[:3], v[3:]


def _answer_map(node, query, agent, t0, t1, get) -> None:
    """The latest merged map (the consolidation thread swaps it whole; read once here)."""
    trig = node.merges
    mm, seq = trig.merged, trig.merged_seq
    region = _parse_region(get("region"))
    want_landmarks = (get("landmarks") or "0") not in ("0", "false", "")
    if mm is None:
        return
    for a in mm.agents:
        if agent is not None and str(a.agent_id) != agent:
            continue
        sel = np.ones(len(a.t), bool)
        if t0 is not None:
            sel &= a.t >= t0
        if t1 is not None:
            sel &= a.t <= t1
        if region is not None:
            sel &= np.all((a.p_IinRoot >= region[0]) & (a.p_IinRoot <= region[1]), axis=1)
        out = {"seq": seq, "root": str(mm.root), "agent": str(a.agent_id), "grid": mm.grid,
               "t": a.t[sel].tolist(), "p_IinRoot": a.p_IinRoot[sel].tolist(), "q_ItoRoot": a.q_ItoRoot[sel].tolist(),
               "transform": {"yaw_rad": a.yaw_rad, "t_AinRoot_m": a.t_AinRoot.tolist(),
                             "covariance_yaw_t": None if a.transform_cov is None else a.transform_cov.tolist()}}
        if want_landmarks:
            lm = a.unique_points()
            if region is not None:
                lm = lm[np.all((lm >= region[0]) & (lm <= region[1]), axis=1)]
            out["landmarks"] = lm.tolist()
        data = json.dumps(out).encode()
        query.reply(query.key_expr, data, encoding="application/json")
        node.meter.sent("MergedMap(query)", len(data))


def _answer_descriptor(node, reader: HistoryStore, query, kf: messages.Keyframe, get) -> None:
    """The stored keyframes matching ``kf`` (the hub's keyframe index), best first."""
    exclude = get("exclude")
    top_k = _int_param(get, "top_k", None, 1, MAX_QUERY_LIMIT)
    matches = node.kfdb.query(kf.keypoints, kf.descriptors, kf.track_ids,
                              exclude_agent=node.known_num(exclude) if exclude else None, top_k=top_k)
    enc = encoding_for("Keyframe")
    own = (node.known_num(kf.agent_id), int(kf.frame_id))
    for m in matches:
        if (m.agent_id, m.frame_id) == own:
            continue
        recs = reader.query("keyframe", m.agent_id, record_ids=[m.frame_id])
        if not recs:
            continue  # evicted from the store since it was indexed
        att = json.dumps({"agent_id": node.agent_name(m.agent_id), "record_id": m.frame_id,
                          "n_inliers": int(m.n_inliers), "inlier_ratio": float(m.inlier_ratio),
                          "score": float(m.score), "pairs": m.pairs.tolist()}).encode()
        query.reply(query.key_expr, recs[0].payload, encoding=enc, attachment=att)


# ====================================================================== client side


def query_hub(session, fleet: str, *, kind: str = "window", agent: str | None = None,
              t_range: tuple[float, float] | None = None, ids: list[int] | None = None, limit: int | None = None,
              keyframe: messages.Keyframe | None = None, exclude: str | None = None, top_k: int | None = None,
              region: tuple | None = None, landmarks: bool = False,
              timeout_s: float = 5.0) -> list[tuple[dict, object]]:
    """Ask the hub's history queryable; returns [(attachment dict, decoded message)].

    kind "window" | "keyframe" with filters agent / t_range (s) / ids / limit; or
    ``keyframe`` given: by descriptor (matches best first, attachment with pairs);
    kind "status": [(status dict, None)]; kind "map" (with agent / t_range, ``region`` and
    ``landmarks``): [(one agent's merged-map dict, None)] (module doc).
    """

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
    if region is not None:
        params.append("region=" + ",".join(repr(float(x)) for x in region))
    if landmarks:
        params.append("landmarks=1")
    selector = keys.hub_key(fleet, "history") + ("?" + ";".join(params) if params else "")
    kw = {}
    if keyframe is not None:
        kw = {"payload": codec.encode(keyframe), "encoding": encoding_for("Keyframe")}
    out = []
    for r in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s, **kw):
        if r.ok is None:
            raise ValueError(f"hub history query failed: {r.err.payload.to_bytes().decode(errors='replace')}")
        data = r.ok.payload.to_bytes()
        if kind in ("status", "map") and keyframe is None:
            out.append((json.loads(data), None))
            continue
        att = json.loads(r.ok.attachment.to_bytes()) if r.ok.attachment is not None else {}
        msg_kind = "Keyframe" if (keyframe is not None or kind == "keyframe") else (
            "AgentInfo" if kind == "info" else "HistoryWindow")
        out.append((att, codec.decode(msg_kind, data)))
    return out
