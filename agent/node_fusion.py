"""Cooperative variants in the agent process: shares over Zenoh, assembled for fusion.

The other half of agent/node.py (which holds the Zenoh node, the non-cooperative
sources and the pacing); this module holds what only the cooperative variants
(zenvio.agent.fusion) need: the share assembler, the network impairment used by tests, the
non-overlapping windows a cooperative node publishes, the history a late joiner
fetches from the hub, and the cooperative run loop.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from collections import defaultdict, deque

import numpy as np
import zenoh

from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.exchange import AgentShare
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.node import AgentNode, Pacer, _Rate
from zenvio.agent.pipeline import AgentRun, imu_slices
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for

# ====================================================================== cooperative variants
#
# A cooperative agent (zenvio.agent.fusion: dc-cmsckf, dc-cmsckf-cslam, dc-full-window, ... —
# every name in zenvio.agent.fusion.inprocess.COOPERATIVE_VARIANTS, read at run time) runs a
# CooperativeAgent instead of the AgentPipeline. At ``share_hz`` (sensor time) it sends
# its share (zenvio.agent.fusion.exchange.AgentShare) as three messages on the usual keys, all
# carrying the share's seq (= the agent's frame index):
#
#   window   (HistoryWindow, window_id = seq): only the clones NEW since the previous
#            share, with their covariance block and observations — non-overlapping
#            windows, so the sliding window's clone covariance and observations are not
#            sent again and again (the summary already holds the clone covariance);
#   keyframe (Keyframe, frame_id = seq);
#   state    (StateSummary, seq), sent last.
#
# The receiver (ShareAssembler, on the node's worker thread, never in a zenoh callback)
# keeps each peer's observations per clone time from the windows, and on a summary
# rebuilds the full AgentShare exactly as zenvio.agent.fusion.exchange.make_share builds it:
# clones and their covariance block from the summary, the observations at those clones
# from the windows received. Incomplete shares:
#   * summary lost: nothing of that seq is handed over (its observations stay cached and
#     join the next summary's share; its keyframe rides with the next share that has none);
#   * window lost (or late): the share goes out with no observations at those clones
#     (fewer common-feature rows; the update stays consistent, it only sees less);
#   * keyframe lost: the share goes out without one (no association from that frame);
#   * a summary older than one already handed over (reordering) is dropped.
# Shares reach CooperativeAgent.receive on the estimator (main) thread, before a frame,
# once that frame's sensor time is at least share.t + delay (the network delay modelled
# in sensor time, whatever the pacing), and strictly after share.t (causal, as in-process).
# dc-full-history keeps the peers' history itself, from the shares it receives (receive);
# the node keeps its own published windows for history queries (add_history_window).


def _ns(t) -> np.ndarray:
    return np.rint(np.asarray(t, float) * 1e9).astype(np.int64)


def new_clones_window(window: messages.HistoryWindow, after_t: float | None, seq: int) -> messages.HistoryWindow:
    """The part of a share's sliding window with clones newer than ``after_t`` (all if
    None): those clones, their (6k, 6k) covariance block, their observations (re-indexed),
    window_id = seq; the non-overlapping window a cooperative node publishes."""
    ct = _ns(window.clone_t)
    new = np.flatnonzero(ct > _ns(after_t)) if after_t is not None else np.arange(len(ct))
    remap = np.full(len(ct), -1, np.int64)
    remap[new] = np.arange(len(new))
    keep = remap[window.obs_clone] >= 0 if len(window.obs_clone) else np.zeros(0, bool)
    cols = (6 * new[:, None] + np.arange(6)[None, :]).ravel()
    t_start = float(after_t) if after_t is not None else (float(window.clone_t[0]) - 1e-9 if len(ct) else window.t_start)
    return messages.HistoryWindow(
        window.agent_id, int(seq), t_start, float(window.clone_t[-1]) if len(ct) else window.t_end,
        window.clone_t[new], window.clone_q_ItoG[new], window.clone_p_IinG[new],
        window.clone_covariance[np.ix_(cols, cols)], window.slam_ids, window.slam_p_FinG,
        remap[window.obs_clone[keep]] if len(keep) else np.zeros(0, np.int64),
        window.obs_track_ids[keep] if len(keep) else np.zeros(0, np.int64),
        window.obs_uv[keep] if len(keep) else np.zeros((0, 2)),
        np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))


class ShareAssembler:
    """PeerSink of a cooperative node: assembles each peer's (summary, keyframe, windows)
    into AgentShares (see the section comment above) and keeps them until due.

    Thread use: the on_* methods run on the node's worker thread; take_due /
    wait_for_progress / calibration on the estimator thread. keep_s: how long (sensor
    time) a peer's per-clone observations are kept for rebuilding its windows.
    """

    def __init__(self, own_id: str, keep_s: float = 10.0):
        self.own_id, self.keep_s = str(own_id), keep_s
        self.cond = threading.Condition()
        self.counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.stats: dict[str, int] = defaultdict(int)
        self._calibrations: dict[int, object] = {}
        self._obs: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = defaultdict(dict)  # clone ns -> (ids, xy)
        self._kf: dict[int, dict[int, messages.Keyframe]] = defaultdict(dict)
        self._ready: dict[int, deque] = defaultdict(deque)
        self._last_seq: dict[int, int] = {}
        self.progress: dict[str, float] = {}  # agent id -> latest sensor time heard from it

    # -------------------------------------------------------------- worker thread
    def _heard(self, agent: str, kind: str, t: float) -> None:
        self.counts[agent][kind] += 1
        if t > self.progress.get(agent, -np.inf):
            self.progress[agent] = float(t)
        self.cond.notify_all()

    def on_info(self, msg: messages.AgentInfo) -> None:
        with self.cond:
            self.counts[msg.agent_id]["AgentInfo"] += 1
            if msg.role == "agent" and msg.calibration is not None:
                try:
                    self._calibrations[int(msg.agent_id)] = msg.calibration
                except ValueError:
                    self.stats["info_non_numeric_id"] += 1

    def on_merge(self, msg) -> None:
        with self.cond:
            self.counts[msg.hub_id]["MergeResult"] += 1

    def on_membership(self, role, member_id, joined) -> None:
        if role == "agent" and not joined:
            with self.cond:
                self.cond.notify_all()  # a waiting estimator thread stops waiting for it

    def on_window(self, w: messages.HistoryWindow) -> None:
        a = int(w.agent_id)
        with self.cond:
            self._heard(w.agent_id, "HistoryWindow", w.t_end)
            obs = self._obs[a]
            ct = _ns(w.clone_t)
            for k, t in enumerate(ct.tolist()):
                sel = w.obs_clone == k
                obs[t] = (w.obs_track_ids[sel], w.obs_uv[sel])
            if len(ct):
                old = int(ct.max() - self.keep_s * 1e9)
                for t in [t for t in obs if t < old]:
                    del obs[t]

    def on_keyframe(self, kf: messages.Keyframe) -> None:
        a = int(kf.agent_id)
        with self.cond:
            self._heard(kf.agent_id, "Keyframe", kf.t)
            if kf.frame_id > self._last_seq.get(a, -1):
                self._kf[a][int(kf.frame_id)] = kf
            else:
                self.stats["late_keyframes"] += 1  # after its summary: that share went without it

    def on_state(self, s: messages.StateSummary) -> None:
        a = int(s.agent_id)
        with self.cond:
            self._heard(s.agent_id, "StateSummary", s.t)
            if s.seq <= self._last_seq.get(a, -1):
                self.stats["stale_summaries"] += 1
                return
            self._last_seq[a] = int(s.seq)
            K = len(s.clone_t)
            obs = self._obs[a]
            oc, oi, ox = [], [], []
            missing = 0
            for k, t in enumerate(_ns(s.clone_t).tolist()):
                got = obs.get(t)
                if got is None:
                    missing += 1
                    continue
                oc.append(np.full(len(got[0]), k, np.int64)); oi.append(got[0]); ox.append(got[1])
            P = s.covariance  # built from the wire factor here, off the estimator thread
            window = messages.HistoryWindow(
                s.agent_id, int(s.seq), float(s.clone_t[0]) if K else s.t, float(s.clone_t[-1]) if K else s.t,
                s.clone_t, s.clone_q_ItoG, s.clone_p_IinG, P[15:15 + 6 * K, 15:15 + 6 * K],
                s.slam_ids, s.slam_p_FinG,
                np.concatenate(oc) if oc else np.zeros(0, np.int64),
                np.concatenate(oi).astype(np.int64) if oi else np.zeros(0, np.int64),
                np.concatenate(ox) if ox else np.zeros((0, 2)),
                np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
            kfs = self._kf[a]
            kf = kfs.pop(int(s.seq), None)
            older = sorted(q for q in kfs if q < s.seq)
            if kf is None and older:
                kf = kfs[older[-1]]  # an orphan (its summary was lost): rides with this share
                self.stats["orphan_keyframes_attached"] += 1
            for q in older:
                del kfs[q]
            self.stats["shares_assembled"] += 1
            self.stats["shares_without_keyframe"] += kf is None
            self.stats["share_clones_without_observations"] += missing
            self.stats["share_clones"] += K
            self._ready[a].append(AgentShare(a, int(s.seq), float(s.t), s, kf, window))

    # -------------------------------------------------------------- estimator thread
    def take_due(self, t_frame: float, delay_s: float) -> list:
        """Shares due before the frame at sensor time t_frame (share.t + delay <= t_frame,
        share.t < t_frame), oldest first per agent."""
        out = []
        with self.cond:
            for a, q in self._ready.items():
                while q and q[0].t + delay_s <= t_frame + 1e-6 and q[0].t < t_frame - 1e-6:
                    out.append(q.popleft())
        return out

    def calibration(self, agent: int):
        with self.cond:
            return self._calibrations.get(agent)

    def wait_for_progress(self, peers: set[str], t_min: float, timeout_s: float, stop: threading.Event,
                          alive=None) -> set[str]:
        """Block until every peer in ``peers`` has been heard at sensor time >= t_min (or it
        left: ``alive()`` no longer lists it), at most timeout_s; returns the laggards."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                alive_now = alive() if alive is not None else peers
                late = {p for p in peers if p in alive_now and self.progress.get(p, -np.inf) < t_min}
                left = deadline - time.monotonic()
                if not late or left <= 0 or stop.is_set():
                    return late
                self.cond.wait(min(left, 0.05))

    def snapshot_counts(self) -> dict:
        with self.cond:
            return {a: dict(c) for a, c in self.counts.items()}

    def stats_report(self) -> dict:
        with self.cond:
            return dict(self.stats)


def _fusion_for_frame_mode(fusion_options, sensors):
    """FusionOptions with ``frames`` = the sensors' frame mode (defaults if None); an
    explicit frames setting that contradicts the source raises."""

    fo = fusion_options or FusionOptions()
    if sensors.frame_mode not in ("shared", "own"):
        raise ValueError(f"agent {sensors.agent_id}: unknown frame mode {sensors.frame_mode!r}")
    if fusion_options is not None and fo.frames != "shared" and fo.frames != sensors.frame_mode:
        raise ValueError(f"fusion option frames = {fo.frames!r} but agent {sensors.agent_id}'s source "
                         f"has frames = {sensors.frame_mode!r}")
    return dataclasses.replace(fo, frames=sensors.frame_mode)


def run_cooperative_source(node: AgentNode, sensors, stop: threading.Event, progress=None,
                           fusion_options=None, estimator_options=None) -> dict:
    """Drive one agent of a cooperative variant: CooperativeAgent over its sensors, shares
    published at ``share_hz``, the peers' shares (node.sink, a ShareAssembler) handed to
    ``receive`` before each frame once due (``delay_ms`` in sensor time).

    Pacing: the source is paced as for other variants (``speed``; None = as fast as
    possible). With ``max_lead_s`` > 0 the agent also waits (wall time, at most
    ``lead_timeout_s`` per peer before it gives up on that peer until it is heard again)
    before its frame at t until every live peer has been heard at t - max_lead_s: the
    peers' lag in sensor time stays bounded even when processes run at different speeds.
    Returns as run_source.
    """

    o = node.options
    sink = node.sink
    if not isinstance(sink, ShareAssembler):
        raise ValueError(f"variant {o.variant}: the node needs a ShareAssembler sink")
    # The frame mode comes from the source (a recording stores it per agent): an own-frame
    # agent estimates the transform to each peer before fusing it (zenvio.agent.fusion.peer_frames).
    fusion_options = _fusion_for_frame_mode(fusion_options, sensors)
    me = int(sensors.agent_id)
    calibrations = {me: sensors.calibration}  # filled from the peers' AgentInfo on this thread only
    agent = CooperativeAgent(me, sensors.calibration, sensors.initial, calibrations, fusion_options,
                             estimator_options, variant=o.variant)
    hub_history = (HubHistoryClient(node, calibrations, period_s=o.hub_history_s)
                   if o.variant == "dc-full-history" and o.hub_history_s > 0 else None)
    try:
        result = _cooperative_loop(node, agent, sensors, stop, progress, calibrations, hub_history)
    finally:
        if hub_history is not None:
            hub_history.close()
    return result


def _cooperative_loop(node, agent, sensors, stop, progress, calibrations, hub_history) -> dict:
    o, sink = node.options, node.sink
    me = int(sensors.agent_id)
    frames = sensors.frames
    frame_times = np.array([f.t for f in frames])
    pacer = Pacer(o.speed, stop)
    share_rate = _Rate(o.share_hz)
    delay_s = o.delay_ms / 1e3
    # A peer is heard once per share: a lead shorter than the share period would make
    # every agent wait for the next share of the others, which waits for it (a stall
    # broken only by lead_timeout_s). So the lead is at least 1.5 share periods.
    lead_s = max(o.max_lead_s, 1.5 / o.share_hz) if o.max_lead_s > 0 and o.share_hz > 0 else o.max_lead_s
    stalled: set[str] = set()
    last_heard: dict[str, float] = {}
    last_sent_t = None
    seq_sent = 0
    stats = defaultdict(int)
    wall0 = time.perf_counter()
    done = 0
    for k, (imu, frame) in enumerate(zip(imu_slices(sensors.imu, frame_times), frames)):
        if not pacer.wait_until(frame.t):
            break
        # No wait within the first max_lead_s: every agent shares after its first frame,
        # so waiting there for the others' first share would wait for each other.
        if lead_s > 0 and frame.t - frame_times[0] >= lead_s:
            peers = node.agents_alive()
            for p in [p for p in stalled if sink.progress.get(p, -np.inf) > last_heard.get(p, -np.inf)]:
                stalled.discard(p)  # heard again: wait for it again
            wait_on = peers - stalled
            if wait_on:
                t_w = time.perf_counter()
                late = sink.wait_for_progress(wait_on, float(frame.t) - lead_s, o.lead_timeout_s, stop,
                                              alive=node.agents_alive)
                stats["lockstep_wait_s"] += time.perf_counter() - t_w
                for p in late:
                    stalled.add(p)
                    last_heard[p] = sink.progress.get(p, -np.inf)
                    stats["lockstep_gave_up"] += 1
        for share in sink.take_due(float(frame.t), delay_s):
            cal = sink.calibration(share.agent_id)
            if cal is None:
                stats["shares_without_calibration"] += 1  # no AgentInfo from it yet
                continue
            calibrations[share.agent_id] = cal
            agent.receive(share)
            stats["shares_received"] += 1
            lag = float(frame.t) - share.t  # sensor time from the share to its first use
            stats["handover_lag_sum_s"] += lag
            stats["handover_lag_min_s"] = min(stats.get("handover_lag_min_s", np.inf), lag)
            stats["handover_lag_max_s"] = max(stats.get("handover_lag_max_s", -np.inf), lag)
        if hub_history is not None:
            hub_history.drain(agent)
        agent.process_frame(imu, frame)
        done = k + 1
        if agent.est.st is not None:
            t, q, p, _ = agent.est.pose()
            node.last_pose = (float(t), np.asarray(q, float), np.asarray(p, float))
        last = k == len(frames) - 1
        if agent.est.st is not None and (share_rate.due(frame.t) or last):
            share = agent.share()
            w = new_clones_window(share.window, last_sent_t, share.seq)
            if len(w.clone_t):
                last_sent_t = float(w.clone_t[-1])
            node.publish(w)
            node.add_history_window(w)
            if share.keyframe is not None:
                node.publish(share.keyframe)
            node.publish(share.summary)  # last: the receiver assembles on it
            seq_sent += 1
            if hub_history is not None:
                hub_history.offer(float(frame.t), share.keyframe)
        if progress is not None:
            progress(k + 1, len(frames))
    wall_s = time.perf_counter() - wall0
    covered = float(frame_times[done - 1] - frame_times[0]) if done > 1 else 0.0
    counters = {key: float(v) for key, v in agent.counters.items()}
    if stats["shares_received"]:
        stats["handover_lag_mean_s"] = stats.pop("handover_lag_sum_s") / stats["shares_received"]
    counters.update({f"node_{key}": float(v) for key, v in stats.items()}, node_shares_sent=float(seq_sent))
    if hub_history is not None:
        counters.update({f"hub_history_{key}": v for key, v in hub_history.report().items()
                         if not isinstance(v, str)})
    ft = np.asarray(agent.frame_time_s)
    run = AgentRun(me, o.variant, agent.estimates(), ft, wall_s, covered, counters)
    return {"run": run, "seconds": covered, "frames_done": done, "frames_total": len(frames)}


class HubHistoryClient:
    """Fetches peers' history from the hub for ``dc-full-history`` (CI-VIO §IV-F, history
    "from the hub when one is present"): what a late joiner needs, since it never heard
    the peers' earlier shares.

    Every ``period_s`` of sensor time the estimator thread hands over its latest keyframe
    (``offer``); a background thread asks the hub's descriptor query for verified matches
    among the stored keyframes of the other agents, then the stored windows of each
    matched agent within ``margin_s`` of the match (a matched track's observations lie
    around it), and queues them. ``drain`` (estimator thread, before a frame) feeds them
    to CooperativeAgent.add_history_keyframe / add_history_window, which keep only clones
    they do not hold yet. The estimator never waits on the hub.
    """

    def __init__(self, node: AgentNode, calibrations: dict, period_s: float = 1.0, margin_s: float = 4.0,
                 top_k: int = 3, timeout_s: float = 2.0):
        self.node, self.period_s, self.margin_s, self.top_k, self.timeout_s = node, period_s, margin_s, top_k, timeout_s
        self.calibrations = calibrations  # the CooperativeAgent's own dict: filled on the estimator thread
        self._last_t = -np.inf
        self._requests: deque = deque(maxlen=1)  # only the newest keyframe matters
        self._results: deque = deque()
        self._cond = threading.Condition()
        self._seen_kf: set[tuple[str, int]] = set()
        self._seen_win: set[tuple[str, int]] = set()
        self._seen_info: set[str] = set()
        self.stats: dict[str, float] = defaultdict(float)
        self._thread = threading.Thread(target=self._loop, name="hub-history", daemon=True)
        self._stop = threading.Event()
        self._thread.start()

    def hub_present(self) -> bool:
        with self.node.members_lock:
            return any(role == "hub" for role, _ in self.node.members)

    def offer(self, t: float, keyframe: messages.Keyframe | None) -> None:
        """Estimator thread: queue ``keyframe`` for a hub query if one is due (never blocks)."""
        if keyframe is None or t - self._last_t < self.period_s or not self.hub_present():
            return
        self._last_t = t
        with self._cond:
            self._requests.append(keyframe)
            self._cond.notify()

    def drain(self, agent) -> None:
        """Estimator thread: hand fetched keyframes and windows to the CooperativeAgent."""
        while self._results:
            kind, msg = self._results.popleft()
            if kind == "info":
                self.calibrations.setdefault(int(msg.agent_id), msg.calibration)
            elif kind == "keyframe":
                self.stats["keyframes_added"] += bool(agent.add_history_keyframe(msg))
            else:
                self.stats["window_clones_added"] += agent.add_history_window(msg)

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(timeout=self.timeout_s + 1.0)

    def _loop(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._requests and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    return
                kf = self._requests.popleft()
            try:
                self._fetch(kf)
            except Exception as exc:  # a failed query is counted; the next offer retries
                self.stats["query_errors"] += 1
                self.stats["last_error"] = str(exc)[:200]

    def _get(self, selector: str, **kw):
        # every reply comes on the same key: the default consolidation would keep only one
        return self.node._session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                                      timeout=self.timeout_s, **kw)

    def _fetch(self, kf: messages.Keyframe) -> None:
        o = self.node.options
        key = keys.hub_key(o.fleet, "history")
        t0 = time.perf_counter()
        self.stats["queries"] += 1
        matched = []
        for r in self._get(f"{key}?exclude={o.agent_id};top_k={self.top_k}", payload=codec.encode(kf),
                           encoding=encoding_for("Keyframe")):
            if r.ok is None:
                continue
            m = codec.decode("Keyframe", r.ok.payload.to_bytes())
            self.stats["matches"] += 1
            if (m.agent_id, m.frame_id) not in self._seen_kf:
                self._seen_kf.add((m.agent_id, m.frame_id))
                self._results.append(("keyframe", m))
                matched.append(m)
        for name in sorted({m.agent_id for m in matched}):
            if name in self._seen_info:
                continue
            # A peer that has left sent its AgentInfo before this agent was up: its
            # calibration (for whitening its observations) comes from the hub too.
            for r in self._get(f"{key}?kind=info;agent={name}"):
                if r.ok is not None:
                    info = codec.decode("AgentInfo", r.ok.payload.to_bytes())
                    if info.calibration is not None:
                        self._seen_info.add(name)
                        self._results.append(("info", info))
        for m in matched:
            sel = f"{key}?kind=window;agent={m.agent_id};t0={m.t - self.margin_s:.6f};t1={m.t + self.margin_s:.6f}"
            for r in self._get(sel):
                if r.ok is None:
                    continue
                w = codec.decode("HistoryWindow", r.ok.payload.to_bytes())
                if (w.agent_id, w.window_id) in self._seen_win:
                    continue
                self._seen_win.add((w.agent_id, w.window_id))
                self._results.append(("window", w))
                self.stats["windows_fetched"] += 1
        self.stats["query_s"] += time.perf_counter() - t0

    def report(self) -> dict:
        return {k: (float(v) if not isinstance(v, str) else v) for k, v in self.stats.items()}
