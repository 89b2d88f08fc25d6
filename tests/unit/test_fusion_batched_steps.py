"""The batched per-frame steps of the distributed pipeline against their per-item references
(random inputs): drop rounds on the flat arrays, fused SO(3) series of the propagation,
the CI-EKF over the touched columns, one whitening call for many views, the grouped
nullspace QR of split_projection_joint_many."""
from __future__ import annotations

import types

import numpy as np

from tests.unit.test_fusion_views import _view
from tests.unit.test_fusion_views_batch import _feature_sets
from zenvio.agent.estimator.propagator import exp_jl_gamma2
from zenvio.agent.estimator.whitening import whitening
from zenvio.agent.fusion.ci import OtherRobot, ci_ekf_update, innovation_covariance, split_projection_joint_many
from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.views import View, _drop_observations, _flatten
from zenvio.geometry.so3 import exp_so3, gamma2_so3, jl_so3
from zenvio.sensors import Calibration, CameraModel


def test_drop_observations_equals_flattening_the_rebuilt_views():
    """_drop_observations (next drop round from the current flat arrays) gives exactly what
    _flatten gives on the views rebuilt without the dropped observations."""
    rng = np.random.default_rng(0)
    for trial in range(20):
        sets = _feature_sets(trial, int(rng.integers(2, 12)))
        flat = _flatten(sets)
        f_obs, v_obs, m_obs = flat[6], flat[7], flat[8]
        feats = sorted(rng.choice(len(sets), size=int(rng.integers(1, len(sets) + 1)), replace=False).tolist())
        dropped, rebuilt = [], []
        for f in feats:
            k = int(rng.choice(np.flatnonzero(f_obs == f)))
            dropped.append(k)
            vi, m = int(v_obs[k]), int(m_obs[k])
            v = sets[f][vi]
            keep = np.arange(len(v)) != m
            rebuilt.append(sets[f][:vi] + [View(v.R_ItoG[keep], v.p_IinG[keep], v.xn[keep], v.W[keep], v.R_CtoI,
                                                v.p_CinI, np.asarray(v.clone_index)[keep])] + sets[f][vi + 1:])
        got, ref = _drop_observations(flat, feats, dropped), _flatten(rebuilt)
        assert len(got) == len(ref)
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(a, b)


def test_exp_jl_gamma2_equals_the_so3_functions():
    rng = np.random.default_rng(1)
    phi = np.concatenate([rng.normal(scale=0.01, size=(40, 3)), rng.normal(scale=1e-9, size=(5, 3)),
                          np.zeros((1, 3)), rng.normal(size=(5, 3))])
    E, J, G = exp_jl_gamma2(phi)
    np.testing.assert_array_equal(E, exp_so3(phi))
    np.testing.assert_array_equal(J, jl_so3(phi))
    np.testing.assert_array_equal(G, gamma2_so3(phi))


def test_ci_ekf_update_over_columns_equals_the_full_rows():
    rng = np.random.default_rng(2)
    n, m = 40, 12
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + np.eye(n)
    cols = np.sort(rng.choice(n, size=15, replace=False))
    H = np.zeros((m, n))
    H[:, cols] = rng.normal(size=(m, len(cols)))
    B = rng.normal(size=(20, 20))
    others = [OtherRobot(rng.normal(size=(m, 20)), B @ B.T / 20 + np.eye(20))]
    r = rng.normal(size=m)
    w = np.array([0.999, 0.001])
    dx, P_post = ci_ekf_update(P, H, others, r, np.eye(m), w)
    dx_c, P_post_c = ci_ekf_update(P, H[:, cols], others, r, np.eye(m), w, cols=cols)
    np.testing.assert_allclose(dx_c, dx, rtol=0, atol=1e-10 * np.abs(dx).max())
    np.testing.assert_allclose(P_post_c, P_post, rtol=0, atol=1e-10 * np.abs(P_post).max())


def test_whiten_views_equals_whitening_each_view():
    """CooperativeAgent._whiten_views: one call per camera over many views, the values of
    one call per view (two agents share a camera, one has its own)."""

    rng = np.random.default_rng(3)
    cam_a = CameraModel(640, 480, 400.0, 410.0, 320.0, 240.0, (0.1, -0.05, 0.001, 0.002))
    cam_b = CameraModel(640, 480, 380.0, 380.0, 320.0, 240.0, (-0.2, 0.03, 0.0, 0.001))
    cals = {1: Calibration(cam_a, np.eye(3), np.zeros(3), pixel_sigma=1.0),
            2: Calibration(CameraModel(640, 480, 400.0, 410.0, 320.0, 240.0, (0.1, -0.05, 0.001, 0.002)),
                           np.eye(3), np.zeros(3), pixel_sigma=1.0),
            3: Calibration(cam_b, np.eye(3), np.zeros(3), pixel_sigma=1.5)}
    views = []
    for k in range(9):
        v = _view(rng, int(rng.integers(2, 8)), K=10)
        v.xn = rng.uniform(-0.6, 0.6, size=v.xn.shape)
        v.W = None
        views.append((1 + k % 3, v))
    CooperativeAgent._whiten_views(types.SimpleNamespace(calibrations=cals), views)
    for a, v in views:
        np.testing.assert_array_equal(v.W, whitening(cals[a].camera, v.xn, cals[a].pixel_sigma))


def test_split_projection_joint_many_rows_match_one_feature_at_a_time():
    """The nullspace QR batched over features with the same robot count gives the rows of
    the feature processed alone."""

    rng = np.random.default_rng(4)
    feats = []
    for f in range(10):
        def sys_(m, n):
            return rng.normal(size=(m, n)), rng.normal(size=(m, 3)), rng.normal(size=m)
        feats.append((*sys_(2 * int(rng.integers(2, 8)), 30),
                      [sys_(2 * int(rng.integers(2, 8)), 18) for _ in range(int(rng.integers(1, 4)))]))
    for feat, (jH, jHo, jr) in zip(feats, split_projection_joint_many(feats)):
        (rH, rHo, rr), = split_projection_joint_many([feat])
        np.testing.assert_allclose(jH, rH, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jr, rr, rtol=0, atol=1e-12)
        for a, b in zip(jHo, rHo):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_innovation_covariance_with_row_sparse_others_equals_the_dense_sum():
    """An other robot's H_o is zero on the rows of features it did not see: its term is
    added on the block of its rows only, the same S as the dense products."""

    rng = np.random.default_rng(5)
    n, m = 30, 16
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + np.eye(n)
    H_i = rng.normal(size=(m, n))
    others = []
    for rows in (np.arange(m), np.array([0, 1, 2, 7, 8]), np.array([], int), np.array([15])):
        H = np.zeros((m, 12))
        H[rows] = rng.normal(size=(len(rows), 12))
        B = rng.normal(size=(12, 12))
        others.append(OtherRobot(H, B @ B.T / 12 + np.eye(12)))
    w = np.array([0.9, 0.04, 0.03, 0.02, 0.01])
    R = np.eye(m)
    S = innovation_covariance(P, H_i, others, R, w)
    ref = H_i @ P @ H_i.T / w[0] + R + sum(o.H @ o.P @ o.H.T / wo for o, wo in zip(others, w[1:]))
    np.testing.assert_allclose(S, 0.5 * (ref + ref.T), rtol=0, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_array_equal(R, np.eye(m))   # R is not modified
