"""Centralized references ce-cmsckf / ce-cmsckf-cslam (CI-VIO §V): one joint EKF over all
agents with full cross-covariances.

1. A two-agent linear-Gaussian sequence (propagation, cloning, a common update over both
   agents, an own update, a feature initialization, marginalization) on the joint
   covariance owner equals the same sequence done densely in information / batch form.
2. ce-cmsckf and ce-cmsckf-cslam on a seeded 2-agent ar_table run (10 s, 150 tracked
   features so keyframe association finds common landmarks): at least as accurate as
   indp-slam, NEES near 3, joint covariance PSD with non-zero cross-agent blocks.
The truth (landmark ids) is read only here, to score the fused links.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.state import JointCovariance
from zenvio.agent.fusion.centralized import CentralizedFleet, run_centralized
from zenvio.agent.pipeline import run_agent
from zenvio.eval.metrics import ate, nees
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


# ---------------------------------------------------------------------- linear-Gaussian check
def _spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def _state(rng):
    return sh.make_state(0.0, np.eye(3), rng.normal(size=3), rng.normal(size=3), np.zeros(3), np.zeros(3),
                         _spd(rng, 15, 0.01), np.eye(3), np.zeros(3), 0.0)


class _Dense:
    """The reference: a dense joint covariance over labelled variables, by plain algebra."""

    def __init__(self, blocks):
        self.labels = [lab for lab, _ in blocks]
        self.size = dict(blocks)
        self.P = np.zeros((sum(self.size.values()),) * 2)

    def idx(self, labs):
        starts = np.cumsum([0] + [self.size[l] for l in self.labels])
        pos = {l: s for l, s in zip(self.labels, starts)}
        return np.concatenate([np.arange(pos[l], pos[l] + self.size[l]) for l in labs])

    def linear_map(self, T, new_labels, new_sizes, noise=None):
        """x <- T x (+ noise, cov ``noise`` on the new coordinates)."""
        self.P = T @ self.P @ T.T + (0 if noise is None else noise)
        self.labels = new_labels
        self.size.update(new_sizes)


def _labels(joint):
    return [(k, v.kind, v.key) for k, st in enumerate(joint.states) for v in st.variables]


def test_joint_updates_equal_the_dense_information_form_solution():
    rng = np.random.default_rng(3)
    a, b = _state(rng), _state(rng)
    joint = JointCovariance(margin=6)       # small margin: also exercises the block growth
    joint.attach(a)
    joint.attach(b)
    ref = _Dense([((0, "imu", None), 15), ((1, "imu", None), 15)])
    ref.P[:15, :15], ref.P[15:, 15:] = sh.covariance(a), sh.covariance(b)

    def sync_check(where):
        got = joint.dense()
        want_idx = ref.idx(_labels(joint))
        np.testing.assert_allclose(got, ref.P[np.ix_(want_idx, want_idx)], rtol=1e-9, atol=1e-12,
                                   err_msg=where)
        for k, st in enumerate(joint.states):   # each agent's P is its block of the joint one
            c = ref.idx([lab for lab in _labels(joint) if lab[0] == k])
            np.testing.assert_allclose(sh.covariance(st), ref.P[np.ix_(c, c)], rtol=1e-9, atol=1e-12, err_msg=where)

    def propagate_both(where):
        """Propagation of each agent (eq 9): x_k <- Phi x_k + w."""
        for k, st in enumerate((a, b)):
            Phi = np.eye(15) + 0.1 * rng.normal(size=(15, 15))
            Q = _spd(rng, 15, 1e-3)
            sh.propagate_covariance_inplace(st, Phi, Q)
            T = np.eye(ref.P.shape[0])
            i = ref.idx([(k, "imu", None)])
            T[np.ix_(i, i)] = Phi
            noise = np.zeros_like(ref.P)
            noise[np.ix_(i, i)] = Q
            ref.linear_map(T, ref.labels, {}, noise)
        sync_check(where)

    propagate_both("propagation")
    # Stochastic cloning: the clone copies the IMU pose, appended to the agent's variables;
    # propagation in between keeps P invertible (the information form needs P^-1).
    for t in (1.0, 2.0):
        for k, st in enumerate((a, b)):
            sh.augment_clone_inplace(st, t)
            n = ref.P.shape[0]
            T = np.zeros((n + 6, n))
            T[:n, :n] = np.eye(n)
            T[n:, ref.idx([(k, "imu", None)])[:6]] = np.eye(6)
            ref.linear_map(T, ref.labels + [(k, "clone", t)], {(k, "clone", t): 6})
        sync_check("cloning")
        propagate_both("propagation after cloning")

    # A common update over both agents' clones: z = H x + n, n ~ N(0, R) (information form).
    ca, cb = [a.clones[1.0].var, a.clones[2.0].var], [b.clones[2.0].var]
    H = rng.normal(size=(4, 18))
    R = _spd(rng, 4, 0.05)
    r = rng.normal(size=4) * 0.1
    p_before = [st.imu.p_IinG.copy() for st in (a, b)]
    dx = joint.update_inplace([(a, ca), (b, cb)], H, r, R)
    Hr = np.zeros((4, ref.P.shape[0]))
    Hr[:, ref.idx([(0, "clone", 1.0), (0, "clone", 2.0), (1, "clone", 2.0)])] = H
    info = np.linalg.inv(ref.P) + Hr.T @ np.linalg.solve(R, Hr)
    P_post = np.linalg.inv(info)
    dx_ref = P_post @ Hr.T @ np.linalg.solve(R, r)
    ref.P = P_post
    sync_check("common update")
    live = joint.live_cols()
    np.testing.assert_allclose(dx[live], dx_ref[ref.idx(_labels(joint))], rtol=1e-8, atol=1e-12)
    for k, st in enumerate((a, b)):   # both agents' IMU states were corrected (correlated)
        moved = st.imu.p_IinG - p_before[k]
        np.testing.assert_allclose(moved, dx_ref[ref.idx([(k, "imu", None)])[3:6]], rtol=1e-8, atol=1e-13)
        assert np.linalg.norm(moved) > 0

    # An own update of agent a's IMU through the estimator's entry point (unit noise).
    H2 = rng.normal(size=(3, 15))
    r2 = rng.normal(size=3) * 0.1
    sh.ekf_update_inplace(a, [a.imu_var], H2, r2)
    Hr = np.zeros((3, ref.P.shape[0]))
    Hr[:, ref.idx([(0, "imu", None)])] = H2
    ref.P = np.linalg.inv(np.linalg.inv(ref.P) + Hr.T @ Hr)
    sync_check("own update")
    assert np.abs(joint.block(a, b)).max() > 1e-6   # the agents are correlated now
    propagate_both("propagation of correlated agents")   # P_ab <- Phi_a P_ab Phi_b^T

    # Invertible feature initialization on b from r = H_x x~ + H_f f~ + n: f~ = -H_f^-1 (H_x x~ + n).
    Hx = rng.normal(size=(3, 6))
    Hf = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    var = sh.Var("slam", 3, key=7)
    sh.initialize_invertible_inplace(b, var, [b.clones[1.0].var], Hx, Hf, np.zeros(3))
    n = ref.P.shape[0]
    Hinv = np.linalg.inv(Hf)
    T = np.zeros((n + 3, n + 3))
    T[:n, :n] = np.eye(n)
    T[n:, ref.idx([(1, "clone", 1.0)])] = -Hinv @ Hx
    T[n:, n:] = -Hinv
    Pa = np.zeros((n + 3, n + 3))
    Pa[:n, :n], Pa[n:, n:] = ref.P, np.eye(3)
    ref.P = T @ Pa @ T.T
    ref.labels = ref.labels + [(1, "slam", 7)]
    ref.size[(1, "slam", 7)] = 3
    b.slam[7] = sh.SlamFeature(7, np.zeros(3), var)
    sync_check("feature initialization")

    # Marginalization: the exact marginal deletes rows and columns.
    sh.marginalize_inplace(a, a.clones[1.0].var)
    sh.marginalize_inplace(b, b.clones[1.0].var)
    keep = ref.idx([l for l in ref.labels if l not in ((0, "clone", 1.0), (1, "clone", 1.0))])
    ref.P = ref.P[np.ix_(keep, keep)]
    ref.labels = [l for l in ref.labels if l not in ((0, "clone", 1.0), (1, "clone", 1.0))]
    sync_check("marginalization")
    assert np.linalg.eigvalsh(joint.dense()).min() > 0


# ---------------------------------------------------------------------- seeded simulation
SEED = 0
DURATION_S = 10.0
FEATURES = 150


@pytest.fixture(scope="module")
def sim_runs():
    res = simulate(load_scenario("ar_table", duration_s=DURATION_S, camera__max_features=FEATURES,
                                 agents__count=2), SEED)
    indp = [run_agent("indp-slam", s) for s in res.sensors]
    fleet = CentralizedFleet("ce-cmsckf", res.sensors)
    ce = fleet.run()
    cslam = run_centralized("ce-cmsckf-cslam", res.sensors)
    return res, indp, fleet, ce, cslam


def _ate(runs, res):
    return np.array([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(runs)])


def test_ce_cmsckf_beats_indp_slam_and_is_consistent(sim_runs):
    res, indp, fleet, ce, cslam = sim_runs
    a_indp, a_ce, a_cs = _ate(indp, res), _ate(ce, res), _ate(cslam, res)
    n = np.array([[nees(r.estimates, res.truth[k])[key] for key in ("nees_pos", "nees_ori")]
                  for runs in (ce, cslam) for k, r in enumerate(runs)])
    print(f"ATE pos: indp-slam {a_indp.round(4)}, ce-cmsckf {a_ce.round(4)}, ce-cmsckf-cslam {a_cs.round(4)}; "
          f"NEES (pos, ori) {n.round(2).tolist()}")
    assert a_ce.mean() <= a_indp.mean()
    assert a_cs.mean() <= a_indp.mean()
    # Exact EKF on the same measurements: consistent, NEES near the 3-dof mean of 3
    # (well below the naive fusion's ~10-17 in bench/results/fusion_tables.md).
    assert np.all(np.isfinite(n))
    assert n.mean(axis=0).max() <= 4.5
    assert sum(r.counters.get("common_features", 0) for r in ce) >= 50
    assert sum(r.counters.get("common_slam_measurement_updates", 0) for r in cslam) >= 1


def test_joint_covariance_is_psd_with_cross_agent_blocks(sim_runs):
    res, _, fleet, _, _ = sim_runs
    joint = fleet.joint
    P = joint.dense()
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    ev = np.linalg.eigvalsh(P)
    assert ev.min() > -1e-9 * ev.max()
    a, b = joint.states
    # What makes it centralized: the agents' errors are correlated after common updates.
    d = np.sqrt(np.diag(P))
    corr = P / np.outer(d, d)
    na = a.n
    assert np.abs(corr[:na, na:]).max() > 0.2
    # Links fused are right (truth read only here).
    lm = res.track_landmarks()
    wrong = sum(lm[i][t] != lm[o][u] for i, t, o, u in fleet.used_pairs)
    assert len(fleet.used_pairs) >= 50
    assert wrong <= 0.01 * len(fleet.used_pairs)


def test_centralized_run_is_deterministic_and_causal(sim_runs):
    """Same input, same run: the first 30 frames again give exactly the full run's first poses."""

    res, _, _, ce, _ = sim_runs
    short = [dataclasses.replace(s, frames=s.frames[:30]) for s in res.sensors]
    again = run_centralized("ce-cmsckf", short)
    for full, part in zip(ce, again):
        np.testing.assert_array_equal(part.estimates.p_IinG, full.estimates.p_IinG[:30])
        np.testing.assert_array_equal(part.estimates.covariance, full.estimates.covariance[:30])
