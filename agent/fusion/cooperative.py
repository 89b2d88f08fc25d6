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
from collections import Counter, deque

import numpy as np
from scipy.stats import chi2

from agent.estimator import state as sh
from agent.estimator.camera import undistort, whitening
from geometry.so3 import quat_to_rot
from agent.fusion.ci import (OtherRobot, ci_ekf_update, feature_constraint, fixed_weights, naive_ekf_update,
                             optimal_weights, split_projection)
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
    others' extrinsics and pixel whitening. variant: "dc-cmsckf" (common VIO features),
    "dc-cmsckf-cslam" (+ this robot's SLAM features updated with the others'
    measurements), "dc-full-window" (+ the SLAM-feature constraint when both hold it as
    a SLAM feature), or "indp-slam" (no common update: the baseline through the same code).
    """

    def __init__(self, agent_id: int, calibration: Calibration, initial: InitialState,
                 calibrations: dict[int, Calibration], options: FusionOptions | None = None,
                 estimator_options=None, variant: str = "dc-cmsckf"):
        from agent.variants import make_estimator

        self.agent_id = int(agent_id)
        self.calib = calibration
        self.calibrations = calibrations
        self.opts = options or FusionOptions()
        if variant not in ("indp-slam", "dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window"):
            raise ValueError(f"unknown cooperative variant {variant!r}")
        self.variant = variant
        self.common = variant != "indp-slam"
        self.slam_common = variant in ("dc-cmsckf-cslam", "dc-full-window")
        self.slam_constraint = variant == "dc-full-window"
        self._used_obs: set[tuple[int, int, float]] = set()   # (agent, track, clone t) fused
        self._used_slam: set[tuple[int, int, int]] = set()    # (agent, track, share seq) constrained
        self.est = make_estimator("indp-slam", calibration, initial, estimator_options)
        self.db = KeyframeDatabase(self.opts.places)
        self.latest: dict[int, AgentShare] = {}
        self.assoc: dict[int, dict[int, int]] = {}       # my track -> {agent: their track}
        self._rev: dict[tuple[int, int], int] = {}        # (agent, their track) -> my track
        self._used: set[tuple[int, int]] = set()          # others' tracks already fused
        self._window_obs: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._last_frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # Diagnostics (bounded): fused links (my track, agent, their track) and gated features.
        self.used_pairs: deque = deque(maxlen=1_000_000)
        self.counters: Counter = Counter()
        self.seq = -1
        self._t, self._q, self._p, self._cov, self.frame_time_s = [], [], [], [], []
        self._gate = {}
        self._obs_gate = float(chi2.ppf(0.999, 2))
        self.gate_log: deque = deque(maxlen=1_000_000)   # (my track, {agent: their}, chi2, dof)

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
        if st is not None:  # (a statically initializing estimator has no pose yet)
            t, q, p, cov = est.pose()
            self._t.append(float(t))
            self._q.append(np.asarray(q, float))
            self._p.append(np.asarray(p, float))
            self._cov.append(np.asarray(cov, float))
        if self.seq % 100 == 99:
            self._prune_used()
        dt = time.perf_counter() - t0
        self.frame_time_s.append(dt)
        self.counters["common_features"] += info["common_features"]
        info["compute_s"] = dt
        return info

    def _prune_used(self) -> None:
        """Forget fused-observation records the others' windows no longer hold (a track
        that left a window never returns: tracks are continuous)."""
        for a, share in self.latest.items():
            alive = set(share.window.obs_track_ids.tolist())
            t0 = float(share.window.clone_t[0]) if len(share.window.clone_t) else np.inf
            self._used = {(b, t) for b, t in self._used if b != a or t in alive}
            self._used_obs = {(b, t, tt) for b, t, tt in self._used_obs if b != a or tt >= t0}
            self._used_slam = {(b, t, q) for b, t, q in self._used_slam if b != a or q >= share.seq}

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

    def _other_view(self, a: int, their_tid: int, new_only: bool = False):
        """The other robot's observations of one of its tracks in its shared window
        (new_only: those not fused before, at least one; else at least min_other_obs)."""
        share = self.latest.get(a)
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
        R = quat_to_rot(w.clone_q_ItoG[idx])
        W = whitening(cal.camera, xy, cal.pixel_sigma)
        return View(R.reshape(-1, 3, 3), w.clone_p_IinG[idx], xy, W, np.asarray(cal.R_CtoI, float),
                    np.asarray(cal.p_CinI, float), idx)

    def _common_update(self, before: dict, consumed: list[int]) -> int:
        """All common-feature updates of this frame; returns the number of features fused."""
        blocks, pairs = self._vio_blocks(before, consumed)
        slam_blocks, slam_pairs = self._slam_blocks(constraints=False) if self.slam_common else ([], [])
        used = 0
        if blocks or slam_blocks:
            self._ci_update_inplace(blocks + slam_blocks, self.opts.w_other)
            used += len(pairs) + len(slam_pairs)
            for tid, theirs in pairs:
                for a, their in theirs.items():
                    self._used.add((a, their))
                    self.used_pairs.append((tid, a, their))
            self.counters["common_slam_measurement_updates"] += len(slam_pairs)
            self.used_pairs.extend(slam_pairs)
        # Linearized after the update above (the constraint residual uses the new estimates).
        constraint_blocks, constraint_pairs = self._slam_blocks(constraints=True) if self.slam_constraint else ([], [])
        if constraint_blocks:
            # Eqs 27-29 with their own CI weight and synthetic noise (paper §V: 0.005, 2 cm).
            self._ci_update_inplace(constraint_blocks, self.opts.w_other_constraint)
            used += len(constraint_pairs)
            self.counters["common_slam_constraints"] += len(constraint_pairs)
            self.used_pairs.extend(constraint_pairs)
        return used

    def _vio_blocks(self, before: dict, consumed: list[int]):
        """§IV-D rows of the common VIO features consumed this frame (joint rows of eq 24)."""
        st = self.est.st
        clones = st.clone_list()
        k_of = {c.t: k for k, c in enumerate(clones)}
        K = len(clones)
        clone_cols = st.cols([c.var for c in clones])
        P_cc = st.P[np.ix_(clone_cols, clone_cols)]
        blocks, pairs = [], []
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
                if (a, their) in self._used:
                    continue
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
            S = split.joint_H_i @ P_cc @ split.joint_H_i.T + np.eye(len(split.joint_r))
            for (a, _), H_o in zip(others.items(), split.joint_H_others):
                S += H_o @ self.latest[a].window.clone_covariance @ H_o.T
            c2 = _chi2(split.joint_r, S)
            self.gate_log.append((tid, {a: their for a, (their, _) in others.items()}, c2, len(split.joint_r)))
            if not c2 <= self._gate_threshold(len(split.joint_r)):
                self.counters["common_rejected_chi2"] += 1
                continue
            H_full = np.zeros((len(split.joint_r), st.n))
            H_full[:, clone_cols] = split.joint_H_i
            H_others = {}
            for a, H_o in zip(others, split.joint_H_others):
                D = self.latest[a].summary.dim
                H_d = np.zeros((len(split.joint_r), D))
                H_d[:, 15:15 + H_o.shape[1]] = H_o  # summary order: IMU (15), clones, SLAM
                H_others[a] = H_d
            blocks.append((H_full, split.joint_r, H_others))
            pairs.append((tid, {a: their for a, (their, _) in others.items()}))
        return blocks, pairs

    def _slam_blocks(self, constraints: bool):
        """§IV-E for this robot's SLAM features linked to another robot's track.

        dc-cmsckf-cslam: the other's new observations of it (eq 18 with H_x_i on the
        feature: no nullspace projection, the feature is in x_i). dc-full-window: when the
        other robot holds it as a SLAM feature too, the constraint p_fa - p_fb = 0 instead
        (eqs 27-29), whitened by the synthetic noise. constraints: build only the constraint
        rows (else only the measurement rows). Returns (blocks, pairs).
        """
        st = self.est.st
        meas, meas_pairs, cons, cons_pairs = [], [], [], []
        for tid, f in st.slam.items():
            links = self.assoc.get(tid)
            if not links:
                continue
            j = st.cols([f.var])
            P_ff = st.P[np.ix_(j, j)]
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
                    c2 = _chi2(r, S)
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
                c2 = _chi2(r, S)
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

    def _ci_update_inplace(self, blocks, w_other: float) -> None:
        """One CI-EKF update (eqs 20-22) over stacked rows; blocks: (H_i (p, n), r (p,),
        {agent: H_o (p, D_agent) over that agent's shared summary state})."""
        st = self.est.st
        H_i = np.concatenate([b[0] for b in blocks])
        r = np.concatenate([b[1] for b in blocks])
        m = len(r)
        offsets = np.cumsum([0] + [len(b[1]) for b in blocks])
        robots = []
        for a in sorted({a for b in blocks for a in b[2]}):
            summ = self.latest[a].summary
            H_o = np.zeros((m, summ.dim))
            for f, b in enumerate(blocks):
                if a in b[2]:
                    H_o[offsets[f]:offsets[f + 1]] = b[2][a]
            used_cols = np.flatnonzero(np.any(H_o != 0.0, axis=0))
            robots.append(OtherRobot(H_o[:, used_cols], summ.covariance[np.ix_(used_cols, used_cols)]))
        R = np.eye(m)
        if self.opts.weights == "naive":
            dx, P_post = naive_ekf_update(st.P, H_i, robots, r, R)
        else:
            if self.opts.weights == "fixed":
                weights = fixed_weights(len(robots), w_other)
            else:
                weights = optimal_weights(st.P, H_i, robots, R, self.opts.weights)
            dx, P_post = ci_ekf_update(st.P, H_i, robots, r, R, weights)
        st.P = np.ascontiguousarray(P_post)
        sh.check_psd(st.P, "CI-EKF common update")
        sh.apply_correction_inplace(st, dx)
        self.counters["ci_updates"] += 1

    # ------------------------------------------------------------------ output
    def estimates(self) -> PoseEstimates:
        """All poses, one per processed frame (after the common update)."""
        if not self._t:
            return PoseEstimates(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
        return PoseEstimates(np.asarray(self._t), np.stack(self._q), np.stack(self._p), np.stack(self._cov))


def _chi2(r: np.ndarray, S: np.ndarray) -> float:
    try:
        return float(r @ np.linalg.solve(S, r))
    except np.linalg.LinAlgError:
        return np.inf


def _pad_cols(H: np.ndarray, n: int) -> np.ndarray:
    if H.shape[1] == n:
        return H
    out = np.zeros((H.shape[0], n))
    out[:, :H.shape[1]] = H
    return out
