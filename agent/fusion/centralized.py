"""Centralized references ``ce-cmsckf`` / ``ce-cmsckf-cslam`` (CI-VIO §V, Tables II-IV).

One joint EKF over every agent of the fleet, in one process: the joint state is all the
agents' estimator states (IMU, clones, SLAM features) with ONE covariance including the
cross-covariances (zenvio.agent.estimator.state.JointCovariance). Each agent keeps its
own Estimator (indp-slam: propagation eq 9, MSCKF eqs 15-17, FEJ SLAM §IV-B), but every
covariance operation of it acts on the joint covariance, so an update on agent i's rows
also corrects the agents correlated with it (§IV intro: "for the centralized case
independent features update the full state and covariance since cross-covariances are
tracked").

Common features (association exactly as the distributed variants: each agent queries the
others' keyframes through places/ with geometric verification, CooperativeAgent, and
links its tracks to theirs; no ground truth):

- ce-cmsckf, common VIO feature (§IV-C, "in the centralized case, we would directly
  update our state with all available measurements (15) through the standard EKF"): when
  agent i's MSCKF is about to use a track linked to another agent o's track that o's
  estimator has not used yet, all observations of both (every clone still in both
  windows) are stacked, triangulated together (robust_triangulate_views_batch: all of
  the step's features in one numpy pass), projected on
  the left nullspace of the stacked feature Jacobian (eqs 16-17 over both robots) and
  applied in ONE standard EKF update over both agents' clones; o's track observations
  are then taken out of o's estimator (each measurement is used once: exact, no CI).
- ce-cmsckf-cslam, plus common SLAM features: a track of agent i linked to a SLAM
  feature that agent o holds in its state becomes measurements of that feature (eq 15
  with the feature in the joint state, no projection): rows over i's clones and o's
  feature, FEJ Jacobians.
All common features of one MSCKF step go into one joint update, before the agent's own
MSCKF update (all clones are still in the state: the estimator's ``msckf_hook``).

Public: CENTRALIZED_VARIANTS, CentralizedFleet, run_centralized (same shape as
zenvio.agent.fusion.inprocess.run_fleet_inprocess).
"""
from __future__ import annotations

import time
from collections import Counter
from typing import Callable

import numpy as np
from scipy.stats import chi2

from zenvio.agent.estimator.state import JointCovariance, State
from zenvio.agent.estimator.updaters import chi2_threshold, compress
from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.inprocess import Lockstep, check_fleet_sensors, split_options
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.fusion.views import View, chi2_of, pad_cols, robust_triangulate_views_batch, view_systems
from zenvio.agent.pipeline import AgentRun
from zenvio.agent.variants import CENTRALIZED, check_variant
from zenvio.sensors import AgentSensors

CENTRALIZED_VARIANTS = CENTRALIZED  # the names live in zenvio.agent.variants


class CentralizedAgent(CooperativeAgent):
    """One agent inside the centralized filter: the distributed agent's association
    (keyframe database, verification, track links) and pose log, with its CI update
    switched off — common features are fused by the fleet on the joint covariance.

    filter_time_s: per frame, the estimator's propagate + update time (s), which with the
    joint covariance includes the common-feature updates (Table IV's quantity).
    """

    def __init__(self, fleet: "CentralizedFleet", *args, **kwargs):
        super().__init__(*args, variant="dc-cmsckf", **kwargs)
        self.fleet = fleet
        self.filter_time_s: list[float] = []
        feed = self.est.feed_frame

        def timed_feed_frame(frame):
            if self.est.st is not None and not fleet.joint.holds(self.est.st):
                fleet.joint.attach(self.est.st, fleet.capacity(self.est.st))
            t0 = time.perf_counter()
            out = feed(frame)
            self.filter_time_s.append(time.perf_counter() - t0)
            if self.est.st is not None and not fleet.joint.holds(self.est.st):   # just initialized
                fleet.joint.attach(self.est.st, fleet.capacity(self.est.st))
            return out

        self.est.feed_frame = timed_feed_frame

    def _common_update(self, before: dict, consumed: list[int]) -> int:
        return 0   # no CI: the joint EKF (CentralizedFleet._msckf_hook) did it


class CentralizedFleet:
    """All agents of a fleet in one joint EKF (see module docstring).

    variant: "ce-cmsckf" or "ce-cmsckf-cslam". Frames are processed in (time, agent
    order) order, shares (keyframes for association) delivered as in the distributed
    in-process fleet (FusionOptions.delay_frames). After ``run``: ``joint`` holds the
    final joint covariance; ``used_pairs`` lists (agent index, its track, other agent
    index, their track) of every fused link; ``gate_log`` (agent, track, links, chi2, dof).
    """

    def __init__(self, variant: str, sensors: list[AgentSensors], options: FusionOptions | None = None,
                 estimator_options=None):
        check_variant(variant, CENTRALIZED, "centralized variant")
        check_fleet_sensors(variant, sensors)
        self.variant = variant
        self.cslam = variant == "ce-cmsckf-cslam"
        self.sensors = sensors
        self.options = options or FusionOptions()
        # Tight blocks: padding costs flops in every full-width joint operation; an agent
        # that needs more grows its block (rare, reallocates).
        self.joint = JointCovariance(margin=12)
        calibrations = {s.agent_id: s.calibration for s in sensors}
        self.index_of = {s.agent_id: k for k, s in enumerate(sensors)}
        self.agents = [CentralizedAgent(self, s.agent_id, s.calibration, s.initial, calibrations, self.options,
                                        estimator_options) for s in sensors]
        for k, agent in enumerate(self.agents):
            if agent.est.st is not None:
                self.joint.attach(agent.est.st, self.capacity(agent.est.st))
            agent.est.msckf_hook = self._make_hook(k)
        self.used_pairs: list[tuple[int, int, int, int]] = []
        self.gate_log: list[tuple[int, int, dict, float, int]] = []
        self.counters: list[Counter] = [Counter() for _ in sensors]
        self._obs_gate = float(chi2.ppf(0.999, 2))

    def capacity(self, st: State) -> int:
        """Rows reserved for an agent: its peak size within a frame (IMU and calibration,
        the window plus the new clone, every SLAM feature allowed)."""
        eo = self.agents[self.index_of[int(self._agent_of(st))]].est.opts
        return st.n + 6 * (eo.num_clones + 1) + 3 * eo.max_slam

    def _agent_of(self, st: State) -> int:
        for agent in self.agents:
            if agent.est.st is st:
                return agent.agent_id
        raise ValueError("state belongs to no agent of this fleet")

    # ------------------------------------------------------------------ links
    def _links(self, k: int) -> dict[int, dict[int, int]]:
        """Agent k's track -> {other agent index: its track}, from the links every agent
        found (agent k's own queries, and the others' queries that matched k's tracks)."""
        out: dict[int, dict[int, int]] = {}
        for mine, links in self.agents[k].assoc.items():
            for a_id, theirs in links.items():
                a = self.index_of.get(a_id)
                if a is not None and a != k:
                    out.setdefault(mine, {})[a] = theirs
        my_id = self.agents[k].agent_id
        for a, other in enumerate(self.agents):
            if a == k:
                continue
            for their, links in other.assoc.items():
                mine = links.get(my_id)
                if mine is not None:
                    out.setdefault(mine, {}).setdefault(a, their)
        return out

    # ------------------------------------------------------------------ the joint update
    def _make_hook(self, k: int):
        def hook(msckf: dict, stats: dict) -> dict:
            return self._msckf_hook(k, msckf, stats)
        return hook

    def _view(self, a: int, tr, fej: bool):
        """(current View, linearization View, clone vars) of agent a's track ``tr``."""
        est = self.agents[a].est
        st = est.st
        clones = st.clone_list()
        k_of = {c.t: j for j, c in enumerate(clones)}
        keep = [m for m, t in enumerate(tr.times) if t in k_of]
        idx = np.array([k_of[tr.times[m]] for m in keep], dtype=np.int64)
        xn = np.asarray([tr.xn[m] for m in keep]).reshape(-1, 2)
        W = np.asarray([tr.W[m] for m in keep]).reshape(-1, 2, 2)
        sel = [clones[j] for j in idx]
        cur = View(np.stack([c.R_ItoG for c in sel]), np.stack([c.p_IinG for c in sel]), xn, W,
                   st.R_CtoI, st.p_CinI, idx)
        lin = View(np.stack([c.R_fej for c in sel]), np.stack([c.p_fej for c in sel]), xn, W,
                   st.R_CtoI, st.p_CinI, idx) if fej else cur
        return cur, lin, [c.var for c in clones]

    def _msckf_hook(self, k: int, msckf: dict, stats: dict) -> dict:
        """Agent k's MSCKF step: fuse its tracks linked to other agents jointly; return the
        tracks left for its own MSCKF update."""
        st = self.agents[k].est.st
        if st is None or not self.joint.holds(st):
            return msckf
        eo = self.agents[k].est.opts
        fej = eo.use_fej
        links_of = self._links(k)
        feats = []          # per accepted feature: {key: H block}, r, (tid, {a: their}), pops
        claimed: set[tuple[int, int]] = set()
        keys: dict[tuple, tuple[State, list]] = {}
        cnt = self.counters[k]

        def select(links: dict):
            target = None           # (a, their, SlamFeature) for a common SLAM feature
            tracks = []             # (a, their, Track) other agents' unused tracks
            for a, their in sorted(links.items()):
                if (a, their) in claimed:
                    continue
                st_a = self.agents[a].est.st
                if st_a is None or not self.joint.holds(st_a):
                    continue
                if their in st_a.slam:
                    if self.cslam and target is None:
                        target = (a, their, st_a.slam[their])
                    continue
                tr_a = self.agents[a].est.tracks.get(their)
                if tr_a is not None and len(tr_a.times) >= self.options.min_other_obs:
                    tracks.append((a, their, tr_a))
            return target, tracks

        tri_kw = dict(iters=eo.max_triangulation_iters, min_depth=eo.triangulation_min_depth_m,
                      max_depth=eo.triangulation_max_depth_m)
        # Nothing but ``claimed`` changes during the loop below, and it rarely changes which
        # tracks a feature uses: triangulate every linked feature's first choice in one
        # batched pass; a feature whose choice the claims change is redone on its own.
        spec = {}
        for tid, tr in msckf.items():
            links = links_of.get(tid)
            if links:
                target, tracks = select(links)
                if target is None and tracks:
                    spec[tid] = (tracks, [self._view(k, tr, fej)] + [self._view(a, t, fej) for a, _, t in tracks])
        if spec:
            for tid, got in zip(list(spec), robust_triangulate_views_batch(
                    [[b[0] for b in built] for _, built in spec.values()], self._obs_gate, 3, **tri_kw)):
                spec[tid] += (got,)
        for tid, tr in msckf.items():
            links = links_of.get(tid)
            if not links:
                continue
            target, tracks = select(links)
            if target is None and not tracks:
                continue
            owners = [k] + [a for a, _, _ in tracks]
            if target is None:
                sp = spec.get(tid)
                if sp is not None and [t[:2] for t in sp[0]] == [t[:2] for t in tracks]:
                    built, (pf, views, drops) = sp[1], sp[2]
                else:
                    built = [self._view(k, tr, fej)] + [self._view(a, t, fej) for a, _, t in tracks]
                    pf, views, drops = robust_triangulate_views_batch([[b[0] for b in built]], self._obs_gate, 3,
                                                                      **tri_kw)[0]
                cnt["common_outlier_observations"] += drops
                if pf is None:
                    cnt["common_triangulation_failed"] += 1
                    continue
                if drops:   # keep the linearization views on the same observations
                    built = [(v, _subset(lin, v) if lin is not cur else v, vars_)
                             for v, (cur, lin, vars_) in zip(views, built)]
                pf_lin = pf_res = pf
            else:
                built = [self._view(k, tr, fej)] + [self._view(a, t, fej) for a, _, t in tracks]
                f = target[2]
                pf_res = f.p_FinG
                pf_lin = f.p_fej if (fej and f.p_fej is not None) else f.p_FinG
            n_b = len(built)
            same = all(lin is cur for cur, lin, _ in built) and pf_lin is pf_res
            sys_ = view_systems([b[0] for b in built] + ([] if same else [b[1] for b in built]),
                                np.stack([pf_res] * n_b + ([] if same else [pf_lin] * n_b)))
            sys_lin = sys_ if same else sys_[n_b:]
            blocks, Hf_rows, r_rows, ok = [], [], [], True
            for j, (a, (cur, lin, vars_)) in enumerate(zip(owners, built)):
                _, _, r, depth = sys_[j]
                H_x, H_f, _, _ = sys_lin[j]
                if np.any(depth <= 0):
                    ok = False
                    break
                blocks.append((("c", a), pad_cols(H_x, 6 * len(vars_)), vars_))
                Hf_rows.append(H_f)
                r_rows.append(r)
            if not ok:
                cnt["common_triangulation_failed"] += 1
                continue
            H_f = np.concatenate(Hf_rows)
            r = np.concatenate(r_rows)
            rows = np.cumsum([0] + [len(x) for x in r_rows])
            if target is None:
                # Eqs 16-17 over every robot's observations: left nullspace of the stacked H_f.
                Q, _ = np.linalg.qr(H_f, mode="complete")
                N = Q[:, 3:]
                proj = {key: N.T[:, rows[j]:rows[j + 1]] @ H for j, (key, H, _) in enumerate(blocks)}
                r = N.T @ r
            else:
                a_t, their_t, f = target
                m = len(r)
                proj = {}
                for j, (key, H, _) in enumerate(blocks):
                    full = np.zeros((m, H.shape[1]))
                    full[rows[j]:rows[j + 1]] = H
                    proj[key] = full
                proj[("f", a_t, their_t)] = H_f
                keys[("f", a_t, their_t)] = (self.agents[a_t].est.st, [f.var])
            for key, _, vars_ in blocks:
                keys[key] = (self.agents[key[1]].est.st, vars_)
            # Gate with the joint covariance of the involved variables (95 %, as the MSCKF).
            cols = np.concatenate([self.joint.cols(*keys[key]) for key in proj])
            Hs = np.concatenate([proj[key] for key in proj], axis=1)
            S = Hs @ self.joint.marginal(cols) @ Hs.T
            S.flat[::len(S) + 1] += 1.0
            c2 = chi2_of(r, S)
            link = {a: their for a, their, _ in tracks}
            if target is not None:
                link[target[0]] = target[1]
            self.gate_log.append((k, tid, link, c2, len(r)))
            if not c2 <= chi2_threshold(len(r), eo.chi2_multiplier):
                cnt["common_rejected_chi2"] += 1
                continue
            feats.append((proj, r, tid, link, [(a, their) for a, their, _ in tracks]))
            claimed.update((a, their) for a, their in link.items())
        if not feats:
            return msckf
        order = list(dict.fromkeys(key for proj, *_ in feats for key in proj))
        sizes = {key: sum(v.size for v in keys[key][1]) for key in order}
        offs = dict(zip(order, np.cumsum([0] + [sizes[key] for key in order])[:-1]))
        H = np.zeros((sum(len(f[1]) for f in feats), sum(sizes.values())))
        r_all = np.concatenate([f[1] for f in feats])
        row = 0
        for proj, r, *_ in feats:
            for key, Hk in proj.items():
                H[row:row + len(r), offs[key]:offs[key] + sizes[key]] = Hk
            row += len(r)
        H, r_all = compress(H, r_all)
        self.joint.update_inplace([keys[key] for key in order], H, r_all)
        left = dict(msckf)
        for proj, r, tid, link, pops in feats:
            left.pop(tid, None)
            for a, their in pops:
                # Those observations are used: the other agent's MSCKF must not use them
                # again (its track restarts with its next observation).
                self.agents[a].est.tracks.pop(their, None)
            for a, their in link.items():
                self.used_pairs.append((k, tid, a, their))
            cnt["common_features"] += 1
            cnt["common_slam_measurement_updates"] += int(any(key[0] == "f" for key in proj))
        cnt["joint_updates"] += 1
        return left

    # ------------------------------------------------------------------ run
    def run(self, progress: Callable[[int, int], None] | None = None) -> list[AgentRun]:
        """Process every frame of every agent; AgentRuns in the order of ``sensors``."""
        n = len(self.sensors)
        clock = Lockstep(self.sensors, self.agents, self.options.delay_frames)
        for done, (k, imu, frame, t) in enumerate(clock.frames(), start=1):
            agent = self.agents[k]
            agent.process_frame(imu, frame)
            if agent.est.st is not None and n > 1:
                clock.post(k, t, agent.share())
            if progress is not None:
                progress(done, clock.n_frames)
        runs = []
        for k, (s, agent) in enumerate(zip(self.sensors, self.agents)):
            ft = np.asarray(agent.frame_time_s)
            duration = float(s.frames[-1].t - s.frames[0].t) if len(s.frames) > 1 else 0.0
            counters = {key: float(v) for key, v in agent.counters.items()}
            counters.update({key: float(v) for key, v in self.counters[k].items()})
            counters["filter_time_s"] = float(np.sum(agent.filter_time_s))
            counters["joint_dim"] = float(self.joint.dim)
            runs.append(AgentRun(agent_id=s.agent_id, variant=self.variant, estimates=agent.estimates(),
                                 frame_time_s=ft, wall_s=float(ft.sum()), sim_duration_s=duration,
                                 counters=counters))
        return runs


def run_centralized(variant: str, sensors: list[AgentSensors], options=None, progress=None) -> list[AgentRun]:
    """Run a centralized reference over the whole fleet, deterministically (order of sensors).

    options: FusionOptions (association and delays, as the distributed fleet), or a dict
    {"fusion": FusionOptions | dict, "estimator": EstimatorOptions}, or None.
    """

    fusion, estimator = split_options(options)
    return CentralizedFleet(variant, sensors, fusion, estimator).run(progress)






def _subset(lin: View, kept: View) -> View:
    """The linearization view restricted to the observations ``kept`` still has."""
    idx = [int(np.flatnonzero((lin.xn == x).all(axis=1) & (lin.clone_index == c))[0])
           for x, c in zip(kept.xn, kept.clone_index)]
    return View(lin.R_ItoG[idx], lin.p_IinG[idx], lin.xn[idx], lin.W[idx], lin.R_CtoI, lin.p_CinI,
                lin.clone_index[idx])
