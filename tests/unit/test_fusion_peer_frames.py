"""Own-frame fusion: the 4-dof peer transform (agent/fusion/peer_frames.py) and its use."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.inprocess import check_fleet_sensors, fusion_for_sensors
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.fusion.peer_frames import (
    FrameTransform,
    PeerFrame,
    PeerFrameOptions,
    grouped_common_bound,
    layout_jacobians,
    transform_covariance,
    transform_share,
)
from zenvio.agent.node_fusion import _fusion_for_frame_mode
from zenvio.agent.shares import AgentShare
from zenvio.geometry.align4dof import align_4dof_wls, jacobian_4dof, residuals_4dof, yaw_matrix
from zenvio.protocol.messages import HistoryWindow, StateSummary
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


def _pairs(rng, M=60, sigma=0.02, outliers=0.2, psi=1.1, t=(2.0, -1.0, 0.3), common=None):
    """M points in G_j (a 4 m room), their images in G_i, noise sigma on both sides, a
    fraction of wrong matches; common: (3, 3) covariance of one offset shared by all own points."""
    x_j = rng.uniform([-2, -2, 0], [2, 2, 2.5], size=(M, 3))
    x_i = x_j @ yaw_matrix(psi).T + np.asarray(t)
    x_i_obs = x_i + sigma * rng.standard_normal((M, 3))
    x_j_obs = x_j + sigma * rng.standard_normal((M, 3))
    if common is not None:
        x_i_obs += rng.multivariate_normal(np.zeros(3), common)
    bad = rng.random(M) < outliers
    x_i_obs[bad] = rng.uniform([-2, -2, 0], [2, 2, 2.5], size=(int(bad.sum()), 3))
    return x_i_obs, x_j_obs, bad


def _peer_frame(x_i, x_j, sigma, common=None, seed=0):
    pf = PeerFrame(1, PeerFrameOptions(min_inliers=10, inlier_threshold_m=6 * sigma, max_yaw_sigma_deg=5.0,
                                       max_pos_sigma_m=1.0, max_point_sigma_m=1.0), seed=seed)
    C = sigma ** 2 * np.eye(3)
    P_own = np.zeros((3, 3)) if common is None else common
    for a, b in zip(x_i, x_j):
        assert pf.add_pair(0.0, a, C, P_own, b, C, np.zeros((3, 3)))
    assert pf.update(1.0, force=True)
    return pf


def _err(T: FrameTransform, psi, t):
    return np.concatenate([[np.angle(np.exp(1j * (T.psi - psi)))], T.t - np.asarray(t)])


def test_peer_frame_recovers_yaw_and_translation_despite_outliers():
    rng = np.random.default_rng(0)
    x_i, x_j, bad = _pairs(rng, outliers=0.3)
    pf = _peer_frame(x_i, x_j, 0.02)
    assert pf.aligned and pf.aligned_at == 1.0
    e = _err(pf.transform, 1.1, (2.0, -1.0, 0.3))
    assert abs(np.degrees(e[0])) < 0.5 and np.linalg.norm(e[1:]) < 0.02
    assert pf.last["inliers"] <= len(x_i) - bad.sum() + 2  # the wrong matches were rejected


def test_peer_frame_covariance_is_consistent_monte_carlo():
    """NEES of the 4-dof error over seeded trials averages 4 (independent point noise)."""
    nees = []
    for seed in range(150):
        rng = np.random.default_rng(100 + seed)
        x_i, x_j, _ = _pairs(rng, M=40, outliers=0.1)
        T = _peer_frame(x_i, x_j, 0.02, seed=seed).transform
        e = _err(T, 1.1, (2.0, -1.0, 0.3))
        nees.append(e @ np.linalg.solve(T.cov, e))
    m = float(np.mean(nees))
    assert 3.2 < m < 4.8, m


def test_common_pose_error_is_bounded_not_averaged_away():
    """An offset shared by every own point (drift) is not reduced by the number of points:
    with the common parts in the covariance the translation error stays consistent, and
    without them (treated as independent noise) it would be grossly overconfident."""
    common = np.diag([0.05, 0.05, 0.02]) ** 2
    with_c, as_indep = [], []
    for seed in range(60):
        rng = np.random.default_rng(500 + seed)
        x_i, x_j, _ = _pairs(rng, M=40, outliers=0.0, common=common)
        T = _peer_frame(x_i, x_j, 0.02, common=common, seed=seed).transform
        e = _err(T, 1.1, (2.0, -1.0, 0.3))
        with_c.append(e @ np.linalg.solve(T.cov, e))
        C = (0.02 ** 2) * np.eye(3) + common
        wls = align_4dof_wls(x_i, x_j, np.repeat(C[None], 40, 0), np.repeat((0.02 ** 2 * np.eye(3))[None], 40, 0),
                             T.psi, T.t)
        as_indep.append(e @ np.linalg.solve(wls.covariance, e))
    assert np.mean(with_c) < 6.0
    assert np.mean(as_indep) > 4 * np.mean(with_c)


def test_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    th, p = 0.7, np.array([0.3, -0.2, 0.1])
    J = jacobian_4dof(th, x2)
    eps = 1e-6
    for k in range(4):
        d = np.zeros(4)
        d[k] = eps
        num = (residuals_4dof(th + d[0], p + d[1:], x1, x2) - residuals_4dof(th - d[0], p - d[1:], x1, x2)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, k], num, atol=1e-8)


def _apply(T_psi, T_t, R_imu, p, v, bias, R_cl, p_cl):
    """The state transform itself (what transform_summary does to the means)."""
    Rz = yaw_matrix(T_psi)
    return Rz @ R_imu, Rz @ p + T_t, Rz @ v, bias, Rz @ R_cl, Rz @ p_cl + T_t


def _error(a, b):
    """Error of state a relative to b in the left/global convention: [dθ, dp, dv, db, dθc, dpc]."""
    rot = lambda Ra, Rb: Rotation.from_matrix(Ra @ Rb.T).as_rotvec()
    return np.concatenate([rot(a[0], b[0]), a[1] - b[1], a[2] - b[2], a[3] - b[3], rot(a[4], b[4]), a[5] - b[5]])


def test_state_transform_jacobians_match_finite_differences():
    rng = np.random.default_rng(4)
    R_imu, R_cl = Rotation.random(2, random_state=5).as_matrix()
    p, v, bias, p_cl = rng.normal(size=(4, 3))
    psi, t = 0.9, np.array([1.0, 2.0, -0.5])
    kinds = ["rot", "pos", "vel", "body", "rot", "pos"]
    M, J_T = layout_jacobians(kinds, np.array([np.zeros(3), p, v, np.zeros(3), np.zeros(3), p_cl]), psi)
    J_x = np.zeros((18, 18))
    for b in range(6):
        J_x[3 * b:3 * b + 3, 3 * b:3 * b + 3] = M[b]
    base = _apply(psi, t, R_imu, p, v, bias, R_cl, p_cl)
    eps = 1e-6
    for k in range(18):   # state error dx (frame j) -> error in frame i
        dx = np.zeros(18)
        dx[k] = eps
        Rp = Rotation.from_rotvec(dx[0:3]).as_matrix() @ R_imu
        Rc = Rotation.from_rotvec(dx[12:15]).as_matrix() @ R_cl
        moved = _apply(psi, t, Rp, p + dx[3:6], v + dx[6:9], bias + dx[9:12], Rc, p_cl + dx[15:18])
        np.testing.assert_allclose(_error(moved, base) / eps, J_x[:, k], atol=1e-6)
    for k in range(4):    # transform error [dpsi, dt]
        d = np.zeros(4)
        d[k] = eps
        moved = _apply(psi + d[0], t + d[1:], R_imu, p, v, bias, R_cl, p_cl)
        np.testing.assert_allclose(_error(moved, base) / eps, J_T[:, k], atol=1e-6)
    # and transform_covariance is J_x P J_x^T + J_T Σ_T J_T^T
    A = rng.normal(size=(18, 18))
    P = A @ A.T
    S = np.diag([0.01, 0.02, 0.03, 0.04])
    got = transform_covariance(P, kinds, np.array([np.zeros(3), p, v, np.zeros(3), np.zeros(3), p_cl]),
                               FrameTransform(psi, t, S))
    np.testing.assert_allclose(got, J_x @ P @ J_x.T + J_T @ S @ J_T.T, atol=1e-12)


def _share():
    rng = np.random.default_rng(6)
    K, S = 3, 2
    D = 15 + 6 * K + 3 * S
    A = rng.normal(size=(D, D))
    P = A @ A.T
    q = Rotation.random(K + 1, random_state=7).as_quat()
    imu = np.concatenate([q[0], rng.normal(size=12)])
    summ = StateSummary("1", 4, 1.0, imu, np.arange(K) * 0.1, q[1:], rng.normal(size=(K, 3)),
                        np.array([5, 6]), rng.normal(size=(S, 3)), P)
    win = HistoryWindow("1", 4, 0.0, 0.2, summ.clone_t, q[1:], summ.clone_p_IinG, P[15:15 + 6 * K, 15:15 + 6 * K],
                        summ.slam_ids, summ.slam_p_FinG, np.zeros(0, np.int64), np.zeros(0, np.int64),
                        np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    return AgentShare(1, 4, 1.0, summ, None, win)


def test_identity_transform_leaves_the_share_unchanged_and_shared_mode_does_not_map():
    share = _share()
    out = transform_share(share, FrameTransform.identity())
    for name in ("imu_state", "clone_p_IinG", "slam_p_FinG", "covariance"):
        np.testing.assert_allclose(getattr(out.summary, name), getattr(share.summary, name), atol=1e-12)
    # quaternions up to sign
    np.testing.assert_allclose(np.abs(np.sum(out.summary.clone_q_ItoG * share.summary.clone_q_ItoG, 1)), 1, atol=1e-12)
    np.testing.assert_allclose(out.window.clone_covariance, share.window.clone_covariance, atol=1e-12)
    # A yaw and shift move the block consistently: the window's clones match the summary's.
    T = FrameTransform(0.4, np.array([1.0, 0.0, 2.0]), np.diag([1e-4, 1e-3, 1e-3, 1e-3]))
    out = transform_share(share, T)
    np.testing.assert_allclose(out.window.clone_covariance, out.summary.covariance[15:33, 15:33], atol=1e-12)
    np.testing.assert_allclose(out.summary.slam_p_FinG, share.summary.slam_p_FinG @ T.R.T + T.t)
    # frames = "shared": the peer's share is used as received (the very object: bit-identical path).

    s = simulate(load_scenario("ar_table", duration_s=0.5), 0).sensors[0]
    agent = CooperativeAgent(0, s.calibration, s.initial, {0: s.calibration, 1: s.calibration}, FusionOptions())
    agent.receive(share)
    assert agent.latest[1] is share and agent.raw_latest is agent.latest
    own = CooperativeAgent(0, s.calibration, s.initial, {0: s.calibration, 1: s.calibration},
                           FusionOptions(frames="own"))
    own.receive(share)
    assert 1 not in own.latest and own.raw_latest[1] is share   # not aligned yet: nothing of it fused


def test_frame_mode_options_and_fleet_checks():
    with pytest.raises(ValueError, match="frames"):
        FusionOptions(frames="world")
    with pytest.raises(ValueError, match="align_min_inliers"):
        FusionOptions(align_min_inliers=1)

    sensors = simulate(load_scenario("ar_table", duration_s=0.5), 0).sensors[:2]
    own = [replace(s, frame_mode="own") for s in sensors]
    check_fleet_sensors("dc-full-history", own, "own")
    with pytest.raises(ValueError, match="frames = 'own'"):
        check_fleet_sensors("dc-full-history", own)
    with pytest.raises(ValueError, match="'own'.*shared"):
        check_fleet_sensors("dc-full-history", sensors, "own")


def test_frame_mode_is_taken_from_the_source():
    """zenvio run (fusion_for_sensors) and the Zenoh agent node (from the recording's sensors)
    fuse in the source's frame mode; an explicit contradicting setting is refused."""

    s = simulate(load_scenario("ar_table", duration_s=0.5, frames="own"), 0).sensors
    assert fusion_for_sensors(None, s).frames == "own"
    assert fusion_for_sensors(FusionOptions(), s).frames == "shared"   # explicit: kept (then refused)
    assert fusion_for_sensors(None, [replace(x, frame_mode="shared") for x in s]) is None
    fo = _fusion_for_frame_mode(FusionOptions(share_every=3), s[0])
    assert fo.frames == "own" and fo.share_every == 3
    assert _fusion_for_frame_mode(None, replace(s[0], frame_mode="shared")).frames == "shared"
    with pytest.raises(ValueError, match="frames = 'own'"):
        _fusion_for_frame_mode(FusionOptions(frames="own"), replace(s[0], frame_mode="shared"))


def test_grouped_pose_bound_is_exact_for_one_window_and_bounds_many():
    """Pairs seen from one window: their pose errors are x = B dx with dx ~ N(0, P): the bound
    is then the exact covariance of the estimate's error; with several windows (independent
    here, unknown to the bound) it stays above the truth."""

    rng = np.random.default_rng(9)
    x_i, x_j, _ = _pairs(rng, M=30, outliers=0.0)
    C = np.repeat((1e-4 * np.eye(3))[None], 30, 0)
    wls = align_4dof_wls(x_i, x_j, C, C, 1.1, np.array([2.0, -1.0, 0.3]))
    A = rng.normal(size=(12, 12))
    P_o, P_p = A @ A.T * 1e-5, np.eye(12) * 1e-5
    B_o, B_p = rng.normal(size=(30, 3, 12)), rng.normal(size=(30, 3, 12))
    R = yaw_matrix(wls.theta)
    one = [("w", B_o[k], P_o, B_p[k], P_p) for k in range(30)]
    Bo, Bp = B_o.reshape(90, 12), (R @ B_p).reshape(90, 12)
    Gs = np.concatenate(list(wls.gain), axis=1)
    exact = Gs @ (Bo @ P_o @ Bo.T + Bp @ P_p @ Bp.T) @ Gs.T
    np.testing.assert_allclose(grouped_common_bound(wls.gain, one, R), exact, rtol=1e-10, atol=1e-16)
    many = [(k // 10, B_o[k], P_o, B_p[k], P_p) for k in range(30)]
    truth = sum(Gs[:, 30 * g:30 * g + 30] @ (Bo[30 * g:30 * g + 30] @ P_o @ Bo[30 * g:30 * g + 30].T
                                              + Bp[30 * g:30 * g + 30] @ P_p @ Bp[30 * g:30 * g + 30].T)
                @ Gs[:, 30 * g:30 * g + 30].T for g in range(3))
    bound = grouped_common_bound(wls.gain, many, R)
    assert np.linalg.eigvalsh(bound - truth).min() > -1e-15
