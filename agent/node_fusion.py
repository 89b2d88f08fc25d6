"""Cooperative variants in the agent process: the run loop and the hub's history.

The other half of agent/node.py (which holds the Zenoh node, the non-cooperative sources
and the pacing); this module holds what only the cooperative variants (zenvio.agent.fusion)
need: the loop that fuses the peers' shares and publishes this agent's (built and
reassembled in zenvio.agent.shares), and the history a late joiner fetches from the hub.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from collections import defaultdict, deque

import numpy as np
import zenoh

from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.node import AgentNode, Pacer, _Rate
from zenvio.agent.pipeline import AgentRun, imu_slices
from zenvio.agent.shares import ShareAssembler, WindowPublisher
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for

# ====================================================================== cooperative variants
#
# A cooperative agent (the dc-* variants of zenvio.agent.variants) runs a CooperativeAgent
# instead of the AgentPipeline. At ``share_hz`` (sensor time) it sends its share
# (zenvio.agent.shares.AgentShare) as three messages on the usual keys (zenvio.agent.shares):
# the window of the clones not sent before (consecutive window ids), the keyframe
# (frame_id = the share's seq) and the summary (seq) last; between shares a window also goes
# out before an unsent clone would leave the sliding window, so the windows hold every frame.
# The receiver (zenvio.agent.shares.ShareAssembler, on the node's worker thread, never in a
# zenoh callback) rebuilds the shares. Shares reach CooperativeAgent.receive on the
# estimator (main) thread, before a frame, once that frame's sensor time is at least
# share.t + delay (the network delay modelled in sensor time, whatever the pacing), and
# strictly after share.t (causal, as in-process). dc-full-history keeps the peers' history
# itself, from the shares it receives (receive); the node keeps its own published windows
# for history queries (add_history_window).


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
    agent.epoch = node.epoch  # this run's session epoch, in every share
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
    windows = WindowPublisher(node.options.agent_id)
    num_clones = agent.est.opts.num_clones
    seq_sent = 0
    stats = defaultdict(int)
    peer_runs: dict[int, dict[int, int]] = {}  # peer -> {epoch: its run number, 1 first}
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
            taken = agent.receive(share)
            stats["shares_received"] += 1
            if taken:  # per peer and per run of it (a restart gives a new session epoch)
                runs = peer_runs.setdefault(share.agent_id, {})
                run = runs.setdefault(share.epoch, len(runs) + 1)
                stats[f"shares_taken_from_{share.agent_id}"] += 1
                stats[f"shares_taken_from_{share.agent_id}_run{run}"] += 1
                stats[f"last_seq_taken_from_{share.agent_id}_run{run}"] = share.seq
            else:
                stats["shares_not_taken"] += 1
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
        st = agent.est.st
        if st is not None and (share_rate.due(frame.t) or last):
            share = agent.share()
            w = windows.take(share.window)
            if w is not None:
                node.publish(w)
                node.add_history_window(w)
            if share.keyframe is not None:
                node.publish(share.keyframe)
            node.publish(share.summary)  # last: the receiver assembles on it
            seq_sent += 1
            if node.live is not None and agent.peer_frames:  # own frames: the peers aligned so far
                node.log_peer_frames(float(frame.t), {str(j): (pf.transform.R, pf.transform.t)
                                                      for j, pf in agent.peer_frames.items() if pf.aligned})
            if hub_history is not None:
                hub_history.offer(float(frame.t), share.keyframe)
        elif st is not None and windows.due(st, num_clones):
            w = windows.take(agent.recorder.window(o.agent_id, windows.next_id, st, node.epoch))
            if w is not None:  # the oldest unsent clone leaves at the next frame
                node.publish(w)
                node.add_history_window(w)
        if progress is not None:
            progress(k + 1, len(frames))
    wall_s = time.perf_counter() - wall0
    covered = float(frame_times[done - 1] - frame_times[0]) if done > 1 else 0.0
    counters = {key: float(v) for key, v in agent.counters.items()}
    for _, a, _ in agent.used_pairs:  # the fused links (my track, peer, its track), per peer
        stats[f"fused_links_from_{a}"] += 1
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
