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

All common features of one frame go into ONE CI update (one 1/w_i inflation per frame:
CI inflates P_ii by 1/w_i at every update, and doing it per feature would inflate the
unobservable directions geometrically).

The estimator's internals are read, never edited: the Track objects it consumed this
frame (same objects as in ``Estimator.tracks`` before the frame), its ``st`` (State) and
the state module's functions that own the covariance.
"""
from __future__ import annotations

import time
from collections import Counter

import numpy as np
from scipy.stats import chi2

from agent.estimator import state as sh
from agent.estimator.camera import undistort, whitening
from agent.estimator.so3 import quat_to_rot
from agent.fusion.ci import (OtherRobot, ci_ekf_update, fixed_weights, naive_ekf_update, optimal_weights,
                             split_projection)
from agent.fusion.common import View, robust_triangulate_views, view_system
from agent.fusion.exchange import AgentShare, make_share
from agent.fusion.options import FusionOptions
from places import Keyframe as PlacesKeyframe
from places import KeyframeDatabase
from protocol.codec import Keyframe as WireKeyframe
from protocol.sensors import Calibration, CameraFrame, ImuData, InitialState, PoseEstimates


class CooperativeAgent:
    """One device of the fleet (see module docstring).

    calibrations: agent id -> Calibration of every agent (what AgentInfo carries), for the
    others' extrinsics and pixel whitening. ``common=False`` gives indp-slam through the
    same code (the baseline measured side by side).
    """

    def __init__(self, agent_id: int, calibration: Calibration, initial: InitialState,
                 calibrations: dict[int, Calibration], options: FusionOptions | None = None,
                 estimator_options=None, common: bool = True):
        from agent.variants import make_estimator

        self.agent_id = int(agent_id)
        self.calib = calibration
        self.calibrations = calibrations
        self.opts = options or FusionOptions()
        self.common = common
        self.est = make_estimator("indp-slam", calibration, initial, estimator_options)
        self.db = KeyframeDatabase(self.opts.places)
        self.latest: dict[int, AgentShare] = {}
        self.assoc: dict[int, dict[int, int]] = {}       # my track -> {agent: their track}
        self._rev: dict[tuple[int, int], int] = {}        # (agent, their track) -> my track
        self._used: set[tuple[int, int]] = set()          # others' tracks already fused
        self._window_obs: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._last_frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.used_pairs: list[tuple[int, int, int]] = []  # (my track, agent, their track)
        self.counters: Counter = Counter()
        self.seq = -1
        self._t, self._q, self._p, self._cov, self.frame_time_s = [], [], [], [], []
        self._gate = {}
        self._obs_gate = float(chi2.ppf(0.999, 2))
        self.gate_log: list = []   # (my track, {agent: their track}, chi2, dof) of every gated feature

    # ------------------------------------------------------------------ exchange
    def receive(self, share: AgentShare) -> None:
        """Take another agent's latest shared information (keeps the newest per agent)."""
        if share.agent_id == self.agent_id:
            return
        old = self.latest.get(share.agent_id)
        if old is not None and old.seq >= share.seq:
            return
        self.latest[share.agent_id] = share
        kf = share.keyframe
        if kf is not None and len(kf.track_ids):
            self.db.add(PlacesKeyframe(int(kf.agent_id), kf.frame_id, kf.t, kf.keypoints,
                                       kf.descriptors, kf.track_ids))

    def share(self) -> AgentShare:
        """This agent's information after its latest frame."""
        kf = None
        if self._last_frame is not None and self.seq % self.opts.keyframe_every == 0:
            ids, xy, desc = self._last_frame
            _, q, p, cov = self.est.pose()
            kf = WireKeyframe(str(self.agent_id), self.seq, float(self._t[-1]), q, p, cov, ids, xy, desc)
        return make_share(self.agent_id, self.seq, self.est.st, self._window_obs, kf)

    # ------------------------------------------------------------------ frames
    def process_frame(self, imu: ImuData, frame: CameraFrame) -> dict:
        """Own VIO update for ``frame`` (IMU up to frame.t given), then the common update."""
        t0 = time.perf_counter()
        est = self.est
        self.seq += 1
        if len(imu):
            est.feed_imu_batch(imu.t, imu.gyro, imu.accel)
        before = dict(est.tracks)  # the Track objects the estimator may consume this frame
        est.feed_frame(frame)
        st = est.st
        info = {"common_features": 0}
        if st is not None and st.clones:
            ids = np.asarray(frame.track_ids, dtype=np.int64)
            xy = undistort(self.calib.camera, np.asarray(frame.uv, float)) if len(ids) else np.zeros((0, 2))
            t_new = next(reversed(st.clones))
            self._window_obs[t_new] = (ids, xy)
            for t in [t for t in self._window_obs if t not in st.clones]:
                del self._window_obs[t]
            self._last_frame = (ids, xy, np.asarray(frame.descriptors))
            if self.common:
                if self.latest and self.seq % self.opts.query_every == 0 and len(ids):
                    self._associate(frame.t, ids, xy, np.asarray(frame.descriptors))
                consumed = [tid for tid in before if tid not in est.tracks and tid not in st.slam]
                info["common_features"] = self._common_update(before, consumed)
                alive = set(est.tracks) | set(st.slam)
                for tid in [t for t in self.assoc if t not in alive]:
                    for a, b in self.assoc.pop(tid).items():
                        self._rev.pop((a, b), None)
        t, q, p, cov = est.pose()
        self._t.append(float(t))
        self._q.append(np.asarray(q, float))
        self._p.append(np.asarray(p, float))
        self._cov.append(np.asarray(cov, float))
        dt = time.perf_counter() - t0
        self.frame_time_s.append(dt)
        self.counters["common_features"] += info["common_features"]
        info["compute_s"] = dt
        return info

    # ------------------------------------------------------------------ association
    def _associate(self, t: float, ids, xy, desc) -> None:
        """§IV-C.2: query the others' keyframes; verified inlier pairs become track links."""
        matches = self.db.query(xy, desc, ids, exclude_agent=self.agent_id,
                                t_min=t - self.opts.keyframe_max_age_s, max_per_agent=1)
        self.counters["place_matches"] += len(matches)
        for m in matches:
            a = m.agent_id
            for mine, theirs in m.pairs.tolist():
                links = self.assoc.setdefault(mine, {})
                prev = links.get(a)
                if prev == theirs:
                    continue
                # A landmark re-detected by the other robot gets a new track id, so a newer
                # partner replaces the old one (latest match wins); a wrong link is caught
                # by the joint chi-square gate of the update.
                if prev is not None:
                    self._rev.pop((a, prev), None)
                    self.counters["association_relinks"] += 1
                owner = self._rev.get((a, theirs))
                if owner is not None and owner != mine:
                    self.assoc.get(owner, {}).pop(a, None)
                    self.counters["association_relinks"] += 1
                links[a] = theirs
                self._rev[(a, theirs)] = mine

    # ------------------------------------------------------------------ CI update
    def _gate_threshold(self, dof: int) -> float:
        if dof not in self._gate:
            self._gate[dof] = float(chi2.ppf(self.opts.gate_prob, dof))
        return self._gate[dof]

    def _other_view(self, a: int, their_tid: int):
        share = self.latest.get(a)
        if share is None or (a, their_tid) in self._used:
            return None
        idx, xy = share.window_track(their_tid)
        if len(idx) < self.opts.min_other_obs:
            return None
        w = share.window
        cal = self.calibrations[a]
        R = quat_to_rot(w.clone_q_ItoG[idx])
        W = whitening(cal.camera, xy, cal.pixel_sigma)
        return View(R.reshape(-1, 3, 3), w.clone_p_IinG[idx], xy, W, np.asarray(cal.R_CtoI, float),
                    np.asarray(cal.p_CinI, float), idx)

    def _common_update(self, before: dict, consumed: list[int]) -> int:
        st = self.est.st
        clones = st.clone_list()
        k_of = {c.t: k for k, c in enumerate(clones)}
        K = len(clones)
        rows_i, rows_r, rows_o = [], [], []   # rows_o: list of {agent: H_o (p, 6 K_o)}
        pairs = []
        eo = self.est.opts
        for tid in consumed:
            links = self.assoc.get(tid)
            if not links:
                continue
            tr = before[tid]
            keep = [m for m, t in enumerate(tr.times) if t in k_of]
            if len(keep) < 2:
                continue
            idx = np.array([k_of[tr.times[m]] for m in keep])
            mine = View(np.stack([clones[k].R_ItoG for k in idx]), np.stack([clones[k].p_IinG for k in idx]),
                        np.asarray([tr.xn[m] for m in keep]), np.asarray([tr.W[m] for m in keep]),
                        st.R_CtoI, st.p_CinI, idx)
            others = {}
            for a, their in sorted(links.items()):
                v = self._other_view(a, their)
                if v is not None:
                    others[a] = (their, v)
            if not others:
                continue
            pf, views, drops = robust_triangulate_views(
                [mine] + [v for _, v in others.values()], self._obs_gate, None, 3,
                iters=eo.max_triangulation_iters, min_depth=eo.triangulation_min_depth_m,
                max_depth=eo.triangulation_max_depth_m)
            self.counters["common_outlier_observations"] += drops
            if pf is None:
                self.counters["common_triangulation_failed"] += 1
                continue
            mine = views[0]
            others = {a: (their, v) for (a, (their, _)), v in zip(others.items(), views[1:])}
            H_i, Hf_i, r_i, _ = view_system(mine, pf)
            H_i = _pad_cols(H_i, 6 * K)
            sys_o = []
            for a, (_, v) in others.items():
                H_o, Hf_o, r_o, _ = view_system(v, pf)
                sys_o.append((_pad_cols(H_o, 6 * len(self.latest[a].window.clone_t)), Hf_o, r_o))
            split = split_projection(H_i, Hf_i, r_i, sys_o)
            # Gate with the plain covariances (w = 1): a wrong association leaves a residual
            # the two robots' pose uncertainty cannot explain.
            cols = st.cols([c.var for c in clones])
            P_cc = st.P[np.ix_(cols, cols)]
            S = split.joint_H_i @ P_cc @ split.joint_H_i.T + np.eye(len(split.joint_r))
            for (a, _), H_o in zip(others.items(), split.joint_H_others):
                S += H_o @ self.latest[a].window.clone_covariance @ H_o.T
            try:
                c2 = float(split.joint_r @ np.linalg.solve(S, split.joint_r))
            except np.linalg.LinAlgError:
                c2 = np.inf
            self.gate_log.append((tid, {a: their for a, (their, _) in others.items()}, c2, len(split.joint_r)))
            if not c2 <= self._gate_threshold(len(split.joint_r)):
                self.counters["common_rejected_chi2"] += 1
                continue
            rows_i.append(split.joint_H_i)
            rows_r.append(split.joint_r)
            rows_o.append({a: H for a, H in zip(others, split.joint_H_others)})
            pairs.append((tid, {a: their for a, (their, _) in others.items()}))
        if not rows_i:
            return 0
        # One CI-EKF update over all common features of this frame (eqs 20-22).
        H_c = np.concatenate(rows_i)
        r = np.concatenate(rows_r)
        m = len(r)
        agents = sorted({a for d in rows_o for a in d})
        offsets = np.cumsum([0] + [len(x) for x in rows_r])
        robots = []
        for a in agents:
            w = self.latest[a].window
            H_o = np.zeros((m, 6 * len(w.clone_t)))
            for f, d in enumerate(rows_o):
                if a in d:
                    H_o[offsets[f]:offsets[f + 1]] = d[a]
            used_cols = np.flatnonzero(np.any(H_o != 0.0, axis=0))
            robots.append(OtherRobot(H_o[:, used_cols], w.clone_covariance[np.ix_(used_cols, used_cols)]))
        cols = st.cols([c.var for c in clones])
        H_full = np.zeros((m, st.n))
        H_full[:, cols] = H_c
        R = np.eye(m)
        if self.opts.weights == "naive":
            dx, P_post = naive_ekf_update(st.P, H_full, robots, r, R)
        else:
            if self.opts.weights == "fixed":
                weights = fixed_weights(len(robots), self.opts.w_other)
            else:
                weights = optimal_weights(st.P, H_full, robots, R, self.opts.weights)
            dx, P_post = ci_ekf_update(st.P, H_full, robots, r, R, weights)
        st.P = np.ascontiguousarray(P_post)
        sh.check_psd(st.P, "CI-EKF common update")
        sh.apply_correction_inplace(st, dx)
        for tid, theirs in pairs:
            for a, their in theirs.items():
                self._used.add((a, their))
                self.used_pairs.append((tid, a, their))
        self.counters["ci_updates"] += 1
        return len(pairs)

    # ------------------------------------------------------------------ output
    def estimates(self) -> PoseEstimates:
        """All poses, one per processed frame (after the common update)."""
        if not self._t:
            return PoseEstimates(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
        return PoseEstimates(np.asarray(self._t), np.stack(self._q), np.stack(self._p), np.stack(self._cov))


def _pad_cols(H: np.ndarray, n: int) -> np.ndarray:
    if H.shape[1] == n:
        return H
    out = np.zeros((H.shape[0], n))
    out[:, :H.shape[1]] = H
    return out
