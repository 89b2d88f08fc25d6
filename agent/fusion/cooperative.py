"""One agent of a cooperative fleet: its own VIO plus the CI-EKF over common VIO features.

Variant ``dc-cmsckf`` (CI-VIO §V): the agent runs ``indp-slam`` (independent MSCKF and
FEJ SLAM features, §IV-A/B) and, for every feature track of its own that the estimator
has just consumed (lost, or reaching the oldest clone), and that keyframe matching
(§IV-C.2, places/) associated with another robot's track still in that robot's shared
window, adds the common-feature information of §IV-D:

  eq 23 stacked per robot -> split projection (eq 24): each robot's rows onto the range
  and left nullspace of its own feature Jacobian. The own nullspace rows Q_i2^T are
  exactly the estimator's MSCKF rows (eqs 16-17), which it has already applied with a
  standard EKF; the others' nullspace rows are dropped; the range rows [U_i; U_o] are
  projected once more to eliminate the feature and update x_i through the CI-EKF
  (eqs 20-22), with the other robot's clone-pose covariance block and weights
  w_o = 0.001 (§V) or the optimal ones.

Variant ``dc-full-history`` (§IV-F) adds loop closures to the others' past: every agent
keeps their non-overlapping windows and 1 Hz keyframes (zenvio.agent.fusion.history), queries
the current frame against that history database too, and a consumed track linked to an
old track of another agent uses that track's stored observations; each stored window
involved is its own CI component (weight w_other), so the update stays consistent
whatever the correlations between windows, the live states and this robot.

All common features of one frame go into ONE CI update (one 1/w_i inflation per frame:
CI inflates P_ii by 1/w_i at every update, and doing it per feature would inflate the
unobservable directions geometrically).

Frames (FusionOptions.frames): with "shared" every agent estimates in the one world frame
and a peer's shares are used as received. With "own" each agent estimates in its own
gravity-aligned frame; ``raw_latest`` keeps the peers' shares as sent (their frames) and
``latest`` only those of aligned peers, mapped into this frame with the peer's current
4-dof transform and its covariance (zenvio.agent.fusion.peer_frames); stored history windows are
mapped at use time the same way (``_hwindow``). Keyframe association runs for every peer
(descriptors are frame-free); the consumed linked tracks feed each peer's PeerFrame
(``_align_peers``); nothing of a peer is fused before it is aligned. Every read of a
peer's clone poses, covariance or SLAM features goes through ``latest`` / ``_hwindow``,
so the CI update itself is the same in both modes.

The estimator's internals are read, never edited: the Track objects it consumed this
frame (same objects as in ``Estimator.tracks`` before the frame), its ``st`` (State) and
the state module's functions that own the covariance.
"""
from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np
from scipy.stats import chi2

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.whitening import whitening
from zenvio.agent.fusion.ci import (
    OtherRobot,
    ci_ekf_update,
    feature_constraint,
    fixed_weights,
    naive_ekf_update,
    optimal_weights,
    split_projection_joint_many,
)
from zenvio.agent.fusion.history import PeerHistory
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.fusion.own_frames import OwnFramesMixin
from zenvio.agent.fusion.peer_frames import PeerFrame
from zenvio.agent.fusion.views import View, chi2_of, pad_cols, robust_triangulate_views_batch, view_system, view_systems
from zenvio.agent.shares import AgentShare, WindowRecorder, keyframe, make_share
from zenvio.agent.variants import make_estimator
from zenvio.geometry.camera import undistort
from zenvio.geometry.so3 import quat_to_rot
from zenvio.places import KeyframeDatabase, PlaceKeyframe
from zenvio.protocol.messages import HistoryWindow
from zenvio.protocol.messages import Keyframe as WireKeyframe
from zenvio.sensors import Calibration, CameraFrame, ImuData, InitialState, PoseEstimates

# The per-frame stage profile (issue #27): seconds per frame of each stage, measured with
# time.perf_counter around the code that does it; every stage is exclusive (a nested one —
# history_views inside the candidates and the SLAM rows — is subtracted from its caller),
# so the stages of a frame sum to its compute time less the untimed glue (list building,
# the calls between stages: a few per cent).
PROFILE_STAGES = (
    "propagation",          # IMU into the estimator and propagation to the frame (eqs 8-11)
    "own_update",           # cloning, own MSCKF and SLAM updates, SLAM initialization and marginalization
    "association",          # live keyframe query: descriptor matching + two-view verification, links
    "history_association",  # the same over the others' past keyframes (dc-full-history)
    "peer_alignment",       # frames = "own": pairs for each peer's 4-dof transform
    "vio_candidates",       # consumed linked tracks: the others' live views of them, whitening
    "history_views",        # the others' historical observations of a linked track (stored windows)
    "common_triangulation", # robust triangulation of each common feature over every robot's views
    "common_rows",          # Jacobians, the split projection (eq 24) and the joint chi-square gate
    "slam_rows",            # SLAM features: the others' new (and historical) observations, gated
    "ci_update",            # the one CI-EKF update of the frame's common VIO + SLAM rows (eqs 20-22)
    "slam_constraints",     # dc-full-window: SLAM-feature constraint rows and their CI-EKF update
    "bookkeeping",          # undistortion, the window recorder, link cleanup, pose history, pruning
)


class CooperativeAgent(OwnFramesMixin):
    """One device of the fleet (see module docstring).

    calibrations: agent id -> Calibration of every agent (what AgentInfo carries), for the
    others' extrinsics and pixel whitening. variant: "dc-cmsckf" (common VIO features),
    "dc-cmsckf-cslam" (+ this robot's SLAM features updated with the others'
    measurements), "dc-full-window" (+ the SLAM-feature constraint when both hold it as
    a SLAM feature), "dc-full-history" (dc-full-window + loop closures to the others'
    stored windows, §IV-F), or "indp-slam" (no common update: the baseline through the
    same code).
    """

    def __init__(self, agent_id: int, calibration: Calibration, initial: InitialState,
                 calibrations: dict[int, Calibration], options: FusionOptions | None = None,
                 estimator_options=None, variant: str = "dc-cmsckf"):

        self.agent_id = int(agent_id)
        self.calib = calibration
        self.calibrations = calibrations
        self.opts = options or FusionOptions()
        if variant not in ("indp-slam", "dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window", "dc-full-history"):
            raise ValueError(f"unknown cooperative variant {variant!r}")
        self.variant = variant
        self.common = variant != "indp-slam"
        self.slam_common = variant in ("dc-cmsckf-cslam", "dc-full-window", "dc-full-history")
        self.slam_constraint = variant in ("dc-full-window", "dc-full-history")
        o = self.opts
        self.history = (PeerHistory(o.places.replace(max_keyframes=o.history_max_keyframes, max_age_s=0.0),
                                     o.history_max_windows, o.history_keyframe_period_s)
                        if variant == "dc-full-history" else None)
        self.hassoc: dict[int, dict[int, int]] = {}      # my track -> {agent: their historical track}
        self._hused: set[tuple[int, int]] = set()         # others' tracks fused (live or history), kept
        self.used_history_pairs: deque = deque(maxlen=1_000_000)   # (my track, agent, their track)
        self.gate_log_history: deque = deque(maxlen=1_000_000)     # (my, live links, hist links, chi2, dof)
        self._frame_hist_comps: set = set()
        self._slam_history_pairs: list = []
        self._used_obs: set[tuple[int, int, float]] = set()   # (agent, track, clone t) fused
        self._used_slam: set[tuple[int, int, int]] = set()    # (agent, track, share seq) constrained
        self.est = make_estimator("indp-slam", calibration, initial, estimator_options)
        self.db = KeyframeDatabase(self.opts.places)
        # Peers' shares as used (in this agent's frame) and as received (in theirs): the
        # same dict with frames = "shared"; with "own", latest holds only aligned peers,
        # mapped with the peer's current transform (zenvio.agent.fusion.peer_frames).
        self.latest: dict[int, AgentShare] = {}
        self.own_frames = self.opts.frames == "own"
        self.raw_latest: dict[int, AgentShare] = {} if self.own_frames else self.latest
        self.peer_frames: dict[int, PeerFrame] = {}
        self._align_links: set[tuple[int, int]] = set()   # (agent, their track) given a pair
        self._hw_cache: dict = {}
        self._clone_R: dict = {}   # (agent, raw) -> (share, its window's clone R_ItoG (K, 3, 3))
        self.assoc: dict[int, dict[int, int]] = {}       # my track -> {agent: their track}
        self._rev: dict[tuple[int, int], int] = {}        # (agent, their track) -> my track
        self._used: set[tuple[int, int]] = set()          # others' tracks already fused
        self.recorder = WindowRecorder()  # what this agent's windows carry beside the state
        self._last_frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # Diagnostics (bounded): fused links (my track, agent, their track) and gated features.
        self.used_pairs: deque = deque(maxlen=1_000_000)
        self.counters: Counter = Counter()
        self.seq = -1
        self.epoch = 0  # this agent's session epoch in its shares (the Zenoh node's; 0 in process)
        self._t, self._q, self._p, self._cov, self.frame_time_s = [], [], [], [], []
        self._gate = {}
        self._obs_gate = float(chi2.ppf(0.999, 2))
        self.gate_log: deque = deque(maxlen=1_000_000)   # (my track, {agent: their}, chi2, dof)
        # Per-frame stage profile (PROFILE_STAGES): seconds, one entry per processed frame;
        # outside_frame_s: what the runner calls between frames (receive, share), total s.
        self.frame_profile_s: dict[str, list[float]] = {k: [] for k in PROFILE_STAGES}
        self.outside_frame_s: Counter = Counter()
        self._prof = dict.fromkeys(PROFILE_STAGES, 0.0)
        self._nested = 0.0   # seconds of nested stages (history_views) since the frame began
        # False: dc-full-history's common VIO features one at a time, as before issue #27
        # (the same results, slower; bench.fusion_profile times both in one run)
        self.batch_history_features = True
        # FusionOptions.budget_ms: the deferred keyframe queries, oldest first:
        # (frame seq, kind "live" | "history", t, ids, xy, desc); running mean cost per kind (s)
        self._deferred: deque = deque()
        self._task_cost = {"live": 0.0, "history": 0.0}
        self._credit = 0.0   # s of budget not yet spent (see _run_deferred)

    # ------------------------------------------------------------------ exchange
    def receive(self, share: AgentShare) -> bool:
        """Take another agent's latest shared information (keeps the newest per agent, per
        session epoch: a share of a newer epoch — the peer restarted, its seq and track ids
        from 0 again — starts that peer afresh; one of an older epoch is dropped). True if
        it was taken."""
        if share.agent_id == self.agent_id:
            return False
        t0 = time.perf_counter()
        try:
            return self._receive(share)
        finally:
            self.outside_frame_s["receive"] += time.perf_counter() - t0

    def _receive(self, share: AgentShare) -> bool:
        old = self.raw_latest.get(share.agent_id)
        if old is not None and share.epoch < old.epoch:
            self.counters["peer_shares_stale_epoch"] += 1
            return False
        if old is not None and share.epoch == old.epoch and old.seq >= share.seq:
            return False
        if old is not None and share.epoch > old.epoch:
            self._forget_peer_run(share.agent_id)
        self.raw_latest[share.agent_id] = share
        if self.own_frames:
            self._map_peer(share.agent_id)
        kf = share.keyframe
        if kf is not None and len(kf.track_ids):
            self.db.add(PlaceKeyframe(int(kf.agent_id), kf.frame_id, kf.t, kf.keypoints,
                                       kf.descriptors, kf.track_ids))
        if self.history is not None:
            self.history.add_window(share.window, in_order=True)
            if kf is not None:
                self.history.add_keyframe(kf)
        return True

    def _forget_peer_run(self, a: int) -> None:
        """Peer ``a`` restarted (a newer session epoch): what was known of its previous run —
        its keyframes, the links to its tracks (whose ids it now reuses), the fused-track
        records and, in own frames, its frame — no longer applies."""
        self.counters["peer_new_epochs"] += 1
        self.raw_latest.pop(a, None)
        self.latest.pop(a, None)
        self.peer_frames.pop(a, None)
        self.db.remove_agent(a)
        for tid in list(self.assoc):
            self.assoc[tid].pop(a, None)
            if not self.assoc[tid]:
                del self.assoc[tid]
        for tid in list(self.hassoc):
            self.hassoc[tid].pop(a, None)
            if not self.hassoc[tid]:
                del self.hassoc[tid]
        self._rev = {k: v for k, v in self._rev.items() if k[0] != a}
        self._used = {k for k in self._used if k[0] != a}
        self._hused = {k for k in self._hused if k[0] != a}
        self._used_obs = {k for k in self._used_obs if k[0] != a}
        self._used_slam = {k for k in self._used_slam if k[0] != a}
        self._align_links = {k for k in self._align_links if k[0] != a}
        self._clone_R = {k: v for k, v in self._clone_R.items() if k[0] != a}
        self._hw_cache = {k: v for k, v in self._hw_cache.items() if k[0] != a}

    def add_history_window(self, window: HistoryWindow) -> int:
        """Store another agent's past window (from a hub or a peer's history query).

        window.clone_covariance must be the (6K, 6K) joint covariance of the window's
        clones [dtheta, dp per clone, clone order] as the owner estimated them (the clone
        block of its StateSummary at that time: 15 + 6K + 3S ordering, rows 15:15+6K);
        obs_clone / obs_track_ids / obs_uv its observations at those clones (normalized
        undistorted xy). Only clones no stored window of that agent holds are kept (a
        trimmed window is an exact marginal). Returns the number of clones stored; 0 for
        the variants without history. Call it on the estimator thread, like receive().
        """
        if self.history is None or int(window.agent_id) == self.agent_id:
            return 0
        return self.history.add_window(window, in_order=False)

    def add_history_keyframe(self, kf: WireKeyframe) -> bool:
        """Put another agent's past keyframe into the history database (same path as the
        keyframes received in shares, without the 1 Hz rate limit). True if stored."""
        if self.history is None or int(kf.agent_id) == self.agent_id:
            return False
        return self.history.add_keyframe(kf, force=True)

    def share(self) -> AgentShare:
        """This agent's information after its latest frame."""
        t0 = time.perf_counter()
        kf = None
        if self._last_frame is not None and self.seq % self.opts.keyframe_every == 0:
            ids, xy, desc = self._last_frame
            _, q, p, cov = self.est.pose()
            kf = keyframe(self.agent_id, self.seq, (self._t[-1], q, p, cov), ids, xy, desc, self.epoch)
        out = make_share(self.agent_id, self.seq, self.est.st, self.recorder, kf, self.epoch)
        self.outside_frame_s["share"] += time.perf_counter() - t0
        return out

    # ------------------------------------------------------------------ frames
    def process_frame(self, imu: ImuData, frame: CameraFrame) -> dict:
        """Own VIO update for ``frame`` (IMU up to frame.t given), then the common update."""
        clock = time.perf_counter
        t0 = clock()
        prof = self._prof
        for k in prof:
            prof[k] = 0.0
        self._nested = 0.0
        est = self.est
        self.seq += 1
        if len(imu):
            est.feed_imu_batch(imu.t, imu.gyro, imu.accel)
        prof["propagation"] = clock() - t0
        before = dict(est.tracks)  # the Track objects the estimator may consume this frame
        t1 = clock()
        res = est.feed_frame(frame)
        t2 = clock()
        prop_s = min(float(getattr(res, "propagate_s", 0.0)), t2 - t1)
        prof["propagation"] += prop_s
        prof["own_update"] = t2 - t1 - prop_s
        st = est.st
        info = {"common_features": 0}
        if st is not None and st.clones:
            ids = np.asarray(frame.track_ids, dtype=np.int64)
            xy = undistort(self.calib.camera, np.asarray(frame.uv, float)) if len(ids) else np.zeros((0, 2))
            self.recorder.record(st, ids, xy, imu)
            self._last_frame = (ids, xy, np.asarray(frame.descriptors))
            prof["bookkeeping"] += clock() - t2
            if self.common:
                # (history alone is enough: a late joiner fed by the hub has no live peer)
                heard = self.raw_latest or (self.history is not None and len(self.history.db))
                if self.opts.budget_ms > 0.0:
                    if heard and self.seq % self.opts.query_every == 0 and len(ids):
                        self._defer_queries(frame.t, ids, xy, np.asarray(frame.descriptors))
                    self._run_deferred()
                elif heard and self.seq % self.opts.query_every == 0 and len(ids):
                    self._associate(frame.t, ids, xy, np.asarray(frame.descriptors))
                consumed = [tid for tid in before if tid not in est.tracks and tid not in st.slam]
                info["common_features"] = self._common_update(before, consumed)
                t3 = clock()
                alive = set(est.tracks) | set(st.slam)
                for tid in [t for t in self.assoc if t not in alive]:
                    for a, b in self.assoc.pop(tid).items():
                        self._rev.pop((a, b), None)
                for tid in [t for t in self.hassoc if t not in alive]:
                    del self.hassoc[tid]
                prof["bookkeeping"] += clock() - t3
        t4 = clock()
        if st is not None:  # (a statically initializing estimator has no pose yet)
            t, q, p, cov = est.pose()
            self._t.append(float(t))
            self._q.append(np.asarray(q, float))
            self._p.append(np.asarray(p, float))
            self._cov.append(np.asarray(cov, float))
        if self.seq % 100 == 99:
            self._prune_used()
        t5 = clock()
        prof["bookkeeping"] += t5 - t4
        dt = t5 - t0
        self.frame_time_s.append(dt)
        for k, v in prof.items():
            self.frame_profile_s[k].append(v)
        self.counters["common_features"] += info["common_features"]
        info["compute_s"] = dt
        return info

    def _prune_used(self) -> None:
        """Forget fused-observation records the others' windows no longer hold (a track
        that left a window never returns: tracks are continuous)."""
        for a, share in self.raw_latest.items():
            alive = set(share.window.obs_track_ids.tolist())
            t0 = float(share.window.clone_t[0]) if len(share.window.clone_t) else np.inf
            if self.history is not None:
                # Their observations are still in the history: never fuse them twice.
                self._hused |= {(b, t) for b, t in self._used if b == a and t not in alive}
            self._used = {(b, t) for b, t in self._used if b != a or t in alive}
            self._used_obs = {(b, t, tt) for b, t, tt in self._used_obs if b != a or tt >= t0}
            self._used_slam = {(b, t, q) for b, t, q in self._used_slam if b != a or q >= share.seq}

    # ------------------------------------------------------------------ association
    def _associate(self, t: float, ids, xy, desc) -> None:
        """§IV-C.2: query the others' keyframes; verified inlier pairs become track links."""
        self._associate_live(t, ids, xy, desc)
        if self.history is not None and len(self.history.db):
            self._associate_history(t, ids, xy, desc)

    def _associate_live(self, t: float, ids, xy, desc) -> None:
        t0 = time.perf_counter()
        matches = self.db.query(xy, desc, ids, exclude_agent=self.agent_id,
                                t_min=t - self.opts.keyframe_max_age_s, max_per_agent=1,
                                relative_pose=False)   # (the links need the inlier pairs only)
        self.counters["place_matches"] += len(matches)
        self._link(matches, self.assoc, self._rev)
        self._prof["association"] += time.perf_counter() - t0

    def _associate_history(self, t: float, ids, xy, desc) -> None:
        """§IV-F: the same lookup over the others' past keyframes (older than the live ones)."""
        t1 = time.perf_counter()
        hm = self.history.db.query(xy, desc, ids, exclude_agent=self.agent_id,
                                   t_max=t - self.opts.history_min_age_s, max_per_agent=1,
                                   relative_pose=False)
        self.counters["history_place_matches"] += len(hm)
        self._link(hm, self.hassoc, None)
        self._prof["history_association"] += time.perf_counter() - t1

    def _defer_queries(self, t: float, ids, xy, desc) -> None:
        """Queue this frame's keyframe queries (FusionOptions.budget_ms), the live one first;
        a full queue drops its oldest."""
        kinds = ["live"] + (["history"] if self.history is not None and len(self.history.db) else [])
        for kind in kinds:
            if len(self._deferred) >= self.opts.budget_queue:
                self._deferred.popleft()
                self.counters["budget_dropped"] += 1
            self._deferred.append((self.seq, kind, t, ids, xy, desc))
            self.counters["budget_queued"] += 1

    def _run_deferred(self) -> None:
        """The queued keyframe queries, oldest first, while their expected cost (each kind's
        running mean) fits in the budget's credit: each frame adds budget_ms to it, each query
        done takes its time off, and it is capped at one frame's budget or the next query's
        expected cost, whichever is larger (so a query costing more than one frame's budget
        runs every few frames instead of never, and idle frames save no burst)."""
        budget = 1e-3 * self.opts.budget_ms
        if not self._deferred:
            self._credit = min(self._credit + budget, budget)
            return
        head = self._task_cost[self._deferred[0][1]]
        self._credit = min(self._credit + budget, max(budget, head))
        while self._deferred:
            seq, kind, t, ids, xy, desc = self._deferred[0]
            if self._task_cost[kind] > self._credit:
                self.counters["budget_deferred_frames"] += len(self._deferred)   # waits one more frame
                break
            self._deferred.popleft()
            t0 = time.perf_counter()
            if kind == "live":
                self._associate_live(t, ids, xy, desc)
            else:
                self._associate_history(t, ids, xy, desc)
            dt = time.perf_counter() - t0
            self._credit -= dt
            c = self._task_cost[kind]
            self._task_cost[kind] = dt if c == 0.0 else 0.8 * c + 0.2 * dt
            self.counters["budget_run"] += 1
            if seq != self.seq:
                self.counters["budget_run_late"] += 1
                self.counters["budget_wait_frames"] += self.seq - seq

    def _link(self, matches, assoc: dict, rev: dict | None) -> None:
        for m in matches:
            a = m.agent_id
            for mine, theirs in m.pairs.tolist():
                if rev is None:
                    # Historical links: latest match wins; the joint gate catches wrong ones.
                    links = assoc.setdefault(mine, {})
                    if links.get(a) not in (None, theirs):
                        self.counters["history_relinks"] += 1
                    links[a] = theirs
                    continue
                links = assoc.setdefault(mine, {})
                prev = links.get(a)
                if prev == theirs:
                    continue
                # A landmark re-detected by the other robot gets a new track id, so a newer
                # partner replaces the old one (latest match wins); a wrong link is caught
                # by the joint chi-square gate of the update.
                if prev is not None:
                    rev.pop((a, prev), None)
                    self.counters["association_relinks"] += 1
                owner = rev.get((a, theirs))
                if owner is not None and owner != mine:
                    assoc.get(owner, {}).pop(a, None)
                    self.counters["association_relinks"] += 1
                links[a] = theirs
                rev[(a, theirs)] = mine

    # ------------------------------------------------------------------ CI update
    def _gate_threshold(self, dof: int) -> float:
        if dof not in self._gate:
            self._gate[dof] = float(chi2.ppf(self.opts.gate_prob, dof))
        return self._gate[dof]

    def _other_view(self, a: int, their_tid: int, new_only: bool = False, raw: bool = False,
                    whiten: bool = True):
        """The other robot's observations of one of its tracks in its shared window
        (new_only: those not fused before, at least one; else at least min_other_obs);
        raw: with its clone poses as it sent them (its frame), else as used (this frame);
        whiten False: W left None, for _whiten_views to fill (one call for many views)."""
        share = (self.raw_latest if raw else self.latest).get(a)
        if share is None:
            return None
        idx, xy = share.window_track(their_tid)
        if new_only:
            t = share.window.clone_t[idx]
            fresh = np.array([(a, their_tid, tt) not in self._used_obs for tt in t.tolist()], bool)
            idx, xy = idx[fresh], xy[fresh]
            if len(idx) < 1:
                return None
        elif len(idx) < self.opts.min_other_obs:
            return None
        w = share.window
        cal = self.calibrations[a]
        # The share's clone rotations, converted once per received share (not per track).
        got = self._clone_R.get((a, raw))
        if got is None or got[0] is not share:
            got = self._clone_R[(a, raw)] = (share, quat_to_rot(w.clone_q_ItoG).reshape(-1, 3, 3))
        W = whitening(cal.camera, xy, cal.pixel_sigma) if whiten else None
        return View(got[1][idx], w.clone_p_IinG[idx], xy, W, np.asarray(cal.R_CtoI, float),
                    np.asarray(cal.p_CinI, float), idx)

    def _whiten_views(self, views: list) -> None:
        """Fill W of the other robots' views built with whiten=False: one whitening call
        per (camera, pixel sigma) over all their observations. whitening is row-wise, so
        each view gets the values its own call would give."""
        groups: dict = {}
        for a, v in views:
            if v.W is None:
                cal = self.calibrations[a]
                cam = cal.camera   # (whitening reads fx, fy and the distortion only)
                key = (float(cam.fx), float(cam.fy), tuple(float(k) for k in cam.distortion), float(cal.pixel_sigma))
                groups.setdefault(key, (cal, []))[1].append(v)
        for cal, vs in groups.values():
            W = whitening(cal.camera, np.concatenate([v.xn for v in vs]), cal.pixel_sigma)
            off = 0
            for v in vs:
                v.W = W[off:off + len(v)]
                off += len(v)

    def _common_update(self, before: dict, consumed: list[int]) -> int:
        """All common-feature updates of this frame; returns the number of features fused."""
        clock, prof = time.perf_counter, self._prof
        if self.own_frames:
            t0 = clock()
            self._align_peers(before, consumed)
            prof["peer_alignment"] += clock() - t0
        blocks, pairs, hpairs = self._vio_blocks(before, consumed)
        t0, n0 = clock(), self._nested
        slam_blocks, slam_pairs = self._slam_blocks(constraints=False) if self.slam_common else ([], [])
        t1 = clock()
        prof["slam_rows"] += t1 - t0 - (self._nested - n0)
        used = 0
        if blocks or slam_blocks:
            self._ci_update_inplace(blocks + slam_blocks, self.opts.w_other)
            prof["ci_update"] += clock() - t1
            used += len(pairs) + len(slam_pairs)
            for tid, theirs in pairs:
                for a, their in theirs.items():
                    self._used.add((a, their))
                    self.used_pairs.append((tid, a, their))
            for tid, theirs in hpairs:
                for a, their in theirs.items():
                    self._hused.add((a, their))
                    self.used_pairs.append((tid, a, their))
                    self.used_history_pairs.append((tid, a, their))
            if self.history is not None:
                self.counters["history_features"] += len(hpairs)
            self.counters["common_slam_measurement_updates"] += len(slam_pairs)
            self.used_pairs.extend(slam_pairs)
            if self.history is not None:
                self.used_history_pairs.extend(self._slam_history_pairs)
                self.counters["history_slam_updates"] += len(self._slam_history_pairs)
        # Linearized after the update above (the constraint residual uses the new estimates).
        t2 = clock()
        constraint_blocks, constraint_pairs = self._slam_blocks(constraints=True) if self.slam_constraint else ([], [])
        if constraint_blocks:
            # Eqs 27-29 with their own CI weight and synthetic noise (paper §V: 0.005, 2 cm).
            self._ci_update_inplace(constraint_blocks, self.opts.w_other_constraint)
            used += len(constraint_pairs)
            self.counters["common_slam_constraints"] += len(constraint_pairs)
            self.used_pairs.extend(constraint_pairs)
        prof["slam_constraints"] += clock() - t2
        return used

    def _history_view(self, a: int, their: int):
        """Agent a's observations of its track ``their`` in the stored windows, older than
        a's live window: (View over the windows' concatenated clones, parts) or None.
        parts: [(component key ("h", a, serial), first local clone, clones of that window)]."""
        t0 = time.perf_counter()
        try:
            return self._history_view_untimed(a, their)
        finally:
            dt = time.perf_counter() - t0
            self._prof["history_views"] += dt
            self._nested += dt

    def _history_view_untimed(self, a: int, their: int):
        if a not in self.calibrations:
            return None
        if self.own_frames and not (a in self.peer_frames and self.peer_frames[a].aligned):
            return None
        live = self.raw_latest.get(a)
        t_before = float(live.window.clone_t[0]) if live is not None and len(live.window.clone_t) else np.inf
        obs = self.history.track_observations(a, their, t_before, self.opts.history_windows_per_track)
        if sum(len(o[1]) for o in obs) < self.opts.min_other_obs:
            return None
        R, p, xy, idx, parts = [], [], [], [], []
        base = 0
        for serial, ci, xyo in obs:
            w = self._hwindow(a, serial)
            R.append(quat_to_rot(np.asarray(w.clone_q_ItoG)[ci]).reshape(-1, 3, 3))
            p.append(np.asarray(w.clone_p_IinG)[ci])
            xy.append(xyo)
            idx.append(ci + base)
            parts.append((("h", a, serial), base, len(w.clone_t)))
            base += len(w.clone_t)
        cal = self.calibrations[a]
        xy = np.concatenate(xy)
        W = whitening(cal.camera, xy, cal.pixel_sigma)
        return View(np.concatenate(R), np.concatenate(p), xy, W, np.asarray(cal.R_CtoI, float),
                    np.asarray(cal.p_CinI, float), np.concatenate(idx)), parts

    def _component(self, key):
        """(covariance (D, D), column of the first clone) of one CI component: an agent id
        (its live StateSummary: IMU 15, clones, SLAM) or ("h", agent, serial) (a stored window)."""
        if isinstance(key, tuple):
            return self._hwindow(key[1], key[2]).clone_covariance, 0
        return self.latest[key].summary.covariance, 15

    def _vio_blocks(self, before: dict, consumed: list[int]):
        """§IV-D/F rows of the common VIO features consumed this frame (joint rows of eq 24).

        Sources of one of my tracks: per linked agent its live track (observations in its
        shared window; component = its summary) and, with history, its linked historical
        track (observations in stored windows older than its live window; one component per
        window). Returns (blocks, pairs, history pairs).

        Without history every feature of the frame is independent of the others' gate
        results, so all are triangulated (robust_triangulate_views_batch) and linearized
        (view_systems) in one numpy pass each; with history the component cap depends on
        the previous features' gates, so features go one at a time through the same code."""
        clock, prof = time.perf_counter, self._prof
        t_rows = clock()
        st = self.est.st
        clones = st.clone_list()
        ctx = {"clones": clones, "k_of": {c.t: k for k, c in enumerate(clones)}, "K": len(clones),
               "clone_cols": st.cols([c.var for c in clones])}
        ctx["P_cc"] = sh.marginal(st, ctx["clone_cols"])
        # This frame's clone poses stacked once (each candidate's own View indexes them).
        ctx["R"] = np.stack([c.R_ItoG for c in clones]) if clones else np.zeros((0, 3, 3))
        ctx["p"] = np.stack([c.p_IinG for c in clones]) if clones else np.zeros((0, 3))
        out = ([], [], [])
        hist_comps = self._frame_hist_comps = set()   # history windows in this frame's CI update
        t0 = clock()
        prof["common_rows"] += t0 - t_rows
        if self.history is None:
            cands = [c for c in (self._vio_candidate(tid, before[tid], ctx, hist_comps, whiten=False)
                                 for tid in consumed if self.assoc.get(tid)) if c is not None]
            self._whiten_views([(src[1], src[3]) for _, _, sources in cands for src in sources])
            prof["vio_candidates"] += clock() - t0
            for entry in self._vio_prepare(cands, ctx):
                self._vio_gate(entry, ctx, hist_comps, out)
            return out
        # With history the component cap (history_max_components) makes a feature's sources
        # depend on the windows the features before it in this frame brought in (accepted
        # by the gate). Every candidate is built, triangulated and linearized in one batch
        # against the frame's first component set (none); at its turn the cap is applied
        # again with the components accepted so far, and a candidate whose sources it
        # changes is redone alone — the same rows, gates and counts as one feature at a time.
        n0 = self._nested
        specs = []
        for tid in consumed:
            if self.assoc.get(tid) or self.hassoc.get(tid):
                parts = self._vio_candidate_parts(tid, before[tid], ctx, whiten=False)
                if parts is not None:
                    specs.append(parts)
        self._whiten_views([(src[1], src[3]) for parts in specs for src in parts[2]])
        first = [self._select_sources(parts, hist_comps, count=False) if self.batch_history_features else None
                 for parts in specs]
        cands = [c for c in first if c is not None]
        prof["vio_candidates"] += clock() - t0 - (self._nested - n0)
        entries = iter(self._vio_prepare(cands, ctx))
        for parts, spec in zip(specs, first):
            entry = next(entries) if spec is not None else None
            t1 = clock()
            cand = self._select_sources(parts, hist_comps, count=True)
            prof["vio_candidates"] += clock() - t1
            if cand is None:
                continue
            if spec is None or [s[:3] for s in cand[2]] != [s[:3] for s in spec[2]]:
                if spec is not None:
                    self.counters["history_cap_redone"] += 1
                (entry,) = self._vio_prepare([cand], ctx)
            self._vio_gate(entry, ctx, hist_comps, out)
        return out

    def _vio_candidate(self, tid: int, tr, ctx: dict, hist_comps: set, whiten: bool = True):
        """(tid, my View, sources) of one consumed linked track, or None (no usable source).
        sources: (kind, agent, their track, View, parts [(component, first clone, clones)]);
        whiten False: the live sources' W left for _whiten_views."""
        parts = self._vio_candidate_parts(tid, tr, ctx, whiten)
        return None if parts is None else self._select_sources(parts, hist_comps, count=True)

    def _vio_candidate_parts(self, tid: int, tr, ctx: dict, whiten: bool = True):
        """(tid, my View, live sources, historical options) of one consumed linked track, or
        None (fewer than two of my observations in the window); the historical options are
        every linked historical track's sources with their component keys, before the cap."""
        links = self.assoc.get(tid) or {}
        hlinks = self.hassoc.get(tid) or {} if self.history is not None else {}
        k_of, st = ctx["k_of"], self.est.st
        keep = [m for m, t in enumerate(tr.times) if t in k_of]
        if len(keep) < 2:
            return None
        idx = np.array([k_of[tr.times[m]] for m in keep])
        live = []
        for a, their in sorted(links.items()):
            if (a, their) in self._used:
                continue
            v = self._other_view(a, their, whiten=whiten)
            if v is not None:
                live.append(("live", a, their, v, [(a, 0, len(self.latest[a].window.clone_t))]))
        options = []
        for a, their in sorted(hlinks.items()):
            if (a, their) in self._used or (a, their) in self._hused:
                continue
            got = self._history_view(a, their)
            if got is None:
                continue
            options.append((("hist", a, their, got[0], got[1]), {part[0] for part in got[1]}))
        if not live and not options:
            return None
        mine = View(ctx["R"][idx], ctx["p"][idx], np.stack([tr.xn[m] for m in keep]),
                    np.stack([tr.W[m] for m in keep]), st.R_CtoI, st.p_CinI, idx)
        return tid, mine, live, options

    def _select_sources(self, parts, hist_comps: set, count: bool):
        """(tid, my View, sources) of _vio_candidate_parts' output: the live sources and the
        historical ones the component cap admits, given the frame's components ``hist_comps``
        (count: cap refusals into the counters); None without any source."""
        tid, mine, live, options = parts
        sources = list(live)
        comps_here: set = set()
        for src, keys in options:
            if len(hist_comps | comps_here | keys) > self.opts.history_max_components:
                if count:
                    self.counters["history_component_cap"] += 1
                continue
            comps_here |= keys
            sources.append(src)
        return (tid, mine, sources) if sources else None

    def _triangulate_candidates(self, cands: list) -> list:
        """robust_triangulate_views_batch over each candidate's views (mine first)."""
        eo = self.est.opts
        return robust_triangulate_views_batch(
            [[mine] + [src[3] for src in sources] for _, mine, sources in cands], self._obs_gate, 3,
            iters=eo.max_triangulation_iters, min_depth=eo.triangulation_min_depth_m,
            max_depth=eo.triangulation_max_depth_m)

    def _vio_prepare(self, cands: list, ctx: dict) -> list:
        """Triangulate, linearize and project (eq 24) the candidates in one batch each; per
        candidate (cand, drops, None) when its triangulation failed, else (cand, drops,
        (joint_H_i, joint_H_others, joint_r)). Counts nothing: _vio_gate does."""
        if not cands:
            return []
        clock = time.perf_counter
        t0 = clock()
        tri = self._triangulate_candidates(cands)
        t1 = clock()
        self._prof["common_triangulation"] += t1 - t0
        K = ctx["K"]
        entries = [(cand, drops, None) for cand, (_, _, drops) in zip(cands, tri)]
        good = [(j, pf, views) for j, (pf, views, _) in enumerate(tri) if pf is not None]
        if good:
            systems = iter(view_systems([v for _, _, views in good for v in views],
                                        np.concatenate([np.repeat(pf[None], len(views), 0)
                                                        for _, pf, views in good])))
            feats = []
            for j, pf, views in good:
                H_i, Hf_i, r_i, _ = next(systems)
                sys_o = []
                for src in cands[j][2]:
                    H_o, Hf_o, r_o, _ = next(systems)
                    n_local = sum(part[2] for part in src[4])
                    sys_o.append((pad_cols(H_o, 6 * n_local), Hf_o, r_o))
                feats.append((pad_cols(H_i, 6 * K), Hf_i, r_i, sys_o))
            for (j, _, _), joint in zip(good, split_projection_joint_many(feats)):
                entries[j] = (cands[j], entries[j][1], joint)
        self._prof["common_rows"] += clock() - t1
        return entries

    def _vio_gate(self, entry, ctx: dict, hist_comps: set, out: tuple) -> None:
        """Gate one prepared candidate (joint chi-square with the plain covariances); its
        accepted rows into out, its history windows into hist_comps."""
        t0 = time.perf_counter()
        try:
            self._vio_gate_untimed(entry, ctx, hist_comps, out)
        finally:
            self._prof["common_rows"] += time.perf_counter() - t0

    def _vio_gate_untimed(self, entry, ctx: dict, hist_comps: set, out: tuple) -> None:
        (tid, _, sources), drops, joint = entry
        self.counters["common_outlier_observations"] += drops
        if joint is None:
            self.counters["common_triangulation_failed"] += 1
            return
        joint_H_i, joint_H_others, joint_r = joint
        st = self.est.st
        blocks, pairs, hpairs = out
        P_cc, clone_cols = ctx["P_cc"], ctx["clone_cols"]
        rows = len(joint_r)
        # Per component: the rows over its state (summary or window), summed over sources.
        H_others: dict = {}
        span: dict = {}   # per component, the columns its rows touch (its clones)
        for src, H_o in zip(sources, joint_H_others):
            for key, base, n_cl in src[4]:
                P_c, off = self._component(key)
                H_d = H_others.get(key)
                if H_d is None:
                    H_d = H_others[key] = np.zeros((rows, P_c.shape[0]))
                H_d[:, off:off + 6 * n_cl] += H_o[:, 6 * base:6 * (base + n_cl)]
                lo, hi = span.get(key, (off, off + 6 * n_cl))
                span[key] = (min(lo, off), max(hi, off + 6 * n_cl))
        # Gate with the plain covariances (w = 1): a wrong association leaves a residual
        # the robots' pose uncertainty cannot explain.
        S = joint_H_i @ P_cc @ joint_H_i.T + np.eye(rows)
        for key, H_d in H_others.items():
            lo, hi = span[key]   # (the other columns of H_d are zero)
            S += H_d[:, lo:hi] @ self._component(key)[0][lo:hi, lo:hi] @ H_d[:, lo:hi].T
        c2 = chi2_of(joint_r, S)
        live_links = {src[1]: src[2] for src in sources if src[0] == "live"}
        hist_links = {src[1]: src[2] for src in sources if src[0] == "hist"}
        if hist_links:
            self.gate_log_history.append((tid, live_links, hist_links, c2, rows))
        else:
            self.gate_log.append((tid, live_links, c2, rows))
        if not c2 <= self._gate_threshold(rows):
            self.counters["common_rejected_chi2"] += 1
            if hist_links:
                self.counters["history_rejected_chi2"] += 1
            return
        hist_comps |= {key for key in H_others if isinstance(key, tuple)}
        H_full = np.zeros((rows, st.n))
        H_full[:, clone_cols] = joint_H_i
        blocks.append((H_full, joint_r, H_others))
        pairs.append((tid, live_links))
        if hist_links:
            hpairs.append((tid, hist_links))

    def _slam_blocks(self, constraints: bool):
        """§IV-E for this robot's SLAM features linked to another robot's track.

        dc-cmsckf-cslam: the other's new observations of it (eq 18 with H_x_i on the
        feature: no nullspace projection, the feature is in x_i). dc-full-window: when the
        other robot holds it as a SLAM feature too, the constraint p_fa - p_fb = 0 instead
        (eqs 27-29), whitened by the synthetic noise. constraints: build only the constraint
        rows (else only the measurement rows). dc-full-history: also the stored historical
        observations of a linked old track of another agent (eq 18 over the windows holding
        them, one CI component per window; each old track used once). Returns (blocks, pairs).
        """
        st = self.est.st
        meas, meas_pairs, cons, cons_pairs = [], [], [], []
        self._slam_history_pairs = []
        for tid, f in st.slam.items():
            links = self.assoc.get(tid)
            if self.history is not None and not constraints and self.hassoc.get(tid):
                j = st.cols([f.var])
                self._slam_history_block(tid, f, j, sh.marginal(st, j), meas, meas_pairs)
            if not links:
                continue
            j = st.cols([f.var])
            P_ff = sh.marginal(st, j)
            for a, their in sorted(links.items()):
                share = self.latest.get(a)
                if share is None:
                    continue
                summ = share.summary
                D = summ.dim
                K = len(summ.clone_t)
                slam_pos = np.flatnonzero(summ.slam_ids == their)
                if self.slam_constraint and len(slam_pos):
                    if not constraints or (a, their, share.seq) in self._used_slam:
                        continue
                    self._used_slam.add((a, their, share.seq))
                    s0 = 15 + 6 * K + 3 * int(slam_pos[0])
                    r, H_fa, H_fb = feature_constraint(f.p_FinG, summ.slam_p_FinG[slam_pos[0]])
                    sig = self.opts.constraint_sigma_m
                    P_fb = summ.covariance[s0:s0 + 3, s0:s0 + 3]
                    S = H_fa @ P_ff @ H_fa.T + H_fb @ P_fb @ H_fb.T + sig ** 2 * np.eye(3)
                    c2 = chi2_of(r, S)
                    if not c2 <= self._gate_threshold(3):
                        self.counters["common_rejected_chi2"] += 1
                        continue
                    H_full = np.zeros((3, st.n))
                    H_full[:, j] = H_fa / sig
                    H_d = np.zeros((3, D))
                    H_d[:, s0:s0 + 3] = H_fb / sig
                    cons.append((H_full, r / sig, {a: H_d}))
                    cons_pairs.append((tid, a, their))
                    continue
                if constraints:
                    continue
                v = self._other_view(a, their, new_only=True)
                if v is None:
                    continue
                H_o, H_f, r, depth = view_system(v, f.p_FinG)
                if np.any(depth <= 0):
                    continue
                H_d = np.zeros((len(r), D))
                H_d[:, 15:15 + H_o.shape[1]] = H_o
                S = H_f @ P_ff @ H_f.T + H_d @ summ.covariance @ H_d.T + np.eye(len(r))
                c2 = chi2_of(r, S)
                for t in share.window.clone_t[np.asarray(v.clone_index)].tolist():
                    self._used_obs.add((a, their, t))
                if not c2 <= self._gate_threshold(len(r)):
                    self.counters["common_rejected_chi2"] += 1
                    continue
                H_full = np.zeros((len(r), st.n))
                H_full[:, j] = H_f
                meas.append((H_full, r, {a: H_d}))
                meas_pairs.append((tid, a, their))
        return (cons, cons_pairs) if constraints else (meas, meas_pairs)

    def _slam_history_block(self, tid: int, f, j, P_ff, meas: list, meas_pairs: list) -> None:
        """Rows of my SLAM feature ``tid`` from its linked historical tracks (see _slam_blocks)."""
        st = self.est.st
        for a, their in sorted(self.hassoc[tid].items()):
            if (a, their) in self._used or (a, their) in self._hused:
                continue
            got = self._history_view(a, their)
            if got is None:
                continue
            v, parts = got
            keys = {part[0] for part in parts}
            if len(self._frame_hist_comps | keys) > self.opts.history_max_components:
                self.counters["history_component_cap"] += 1
                continue
            H_o, H_f, r, depth = view_system(v, f.p_FinG)
            if np.any(depth <= 0):
                continue
            self._hused.add((a, their))   # tried once, whatever the gate says
            H_o = pad_cols(H_o, 6 * sum(part[2] for part in parts))
            H_d = {}
            S = H_f @ P_ff @ H_f.T + np.eye(len(r))
            for key, base, n_cl in parts:
                P_c, _ = self._component(key)
                H_d[key] = H_o[:, 6 * base:6 * (base + n_cl)]
                S += H_d[key] @ P_c @ H_d[key].T
            c2 = chi2_of(r, S)
            self.gate_log_history.append((tid, {}, {a: their}, c2, len(r)))
            if not c2 <= self._gate_threshold(len(r)):
                self.counters["common_rejected_chi2"] += 1
                self.counters["history_rejected_chi2"] += 1
                continue
            self._frame_hist_comps |= keys
            H_full = np.zeros((len(r), st.n))
            H_full[:, j] = H_f
            meas.append((H_full, r, H_d))
            meas_pairs.append((tid, a, their))
            self._slam_history_pairs.append((tid, a, their))

    def _ci_update_inplace(self, blocks, w_other: float) -> None:
        """One CI-EKF update (eqs 20-22) over stacked rows; blocks: (H_i (p, n), r (p,),
        {component: H_o (p, D) over that component's state}): an agent id (its shared
        summary state) or ("h", agent, serial) (a stored history window, its clones)."""
        st = self.est.st
        H_i = np.concatenate([b[0] for b in blocks])
        r = np.concatenate([b[1] for b in blocks])
        m = len(r)
        offsets = np.cumsum([0] + [len(b[1]) for b in blocks])
        robots = []
        # One CI component per other agent's live state and per stored window (§IV-F).
        for key in sorted({k for b in blocks for k in b[2]}, key=_component_order):
            P_c, _ = self._component(key)
            H_o = np.zeros((m, P_c.shape[0]))
            for f, b in enumerate(blocks):
                if key in b[2]:
                    H_o[offsets[f]:offsets[f + 1]] = b[2][key]
            used_cols = np.flatnonzero(np.any(H_o != 0.0, axis=0))
            robots.append(OtherRobot(H_o[:, used_cols], P_c[np.ix_(used_cols, used_cols)]))
        R = np.eye(m)
        P = sh.covariance(st)
        if self.opts.weights == "naive":
            dx, P_post = naive_ekf_update(P, H_i, robots, r, R)
        else:
            weights = fixed_weights(len(robots), w_other)
            if self.opts.weights != "fixed":  # optimized, never worse than the fixed ones
                weights = optimal_weights(P, H_i, robots, R, self.opts.weights, start=weights)
            # Only this robot's columns the rows touch (its window clones, SLAM features).
            cols_i = np.flatnonzero(np.any(H_i != 0.0, axis=0))
            dx, P_post = ci_ekf_update(P, H_i[:, cols_i], robots, r, R, weights, cols=cols_i)
        sh.apply_update_inplace(st, dx, P_post, "CI-EKF common update")
        self.counters["ci_updates"] += 1

    # ------------------------------------------------------------------ output
    def estimates(self) -> PoseEstimates:
        """All poses, one per processed frame (after the common update)."""
        if not self._t:
            return PoseEstimates(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
        return PoseEstimates(np.asarray(self._t), np.stack(self._q), np.stack(self._p), np.stack(self._cov))


def _component_order(key):
    """Live agents first (by id), then history windows (by agent, serial): a fixed order."""
    return (1, key[1], key[2]) if isinstance(key, tuple) else (0, key, 0)



