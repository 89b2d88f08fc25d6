"""Common-feature geometry (agent/fusion/views.py), the shared info and fusion options."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.agent.fusion.ci import OtherRobot, ci_ekf_update, fixed_weights, naive_ekf_update, split_projection
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.fusion.views import View, robust_triangulate_views, triangulate_views, view_system
from zenvio.geometry.so3 import exp_so3

P_F = np.array([0.3, -0.2, 4.0])


def _view(rng, n_obs, p_F=P_F, extr_angle=0.0, noise=0.0, K=None):
    """Cameras around the origin looking along +z at p_F; IMU poses with given extrinsics."""
    R_CtoI = Rotation.from_rotvec([0.0, 0.0, extr_angle]).as_matrix()
    p_CinI = np.array([0.05, -0.02, 0.01])
    R_I, p_I, xn = [], [], []
    for m in range(n_obs):
        R_CtoG = Rotation.from_rotvec(rng.normal(scale=0.05, size=3)).as_matrix()
        p_CinG = np.array([0.3 * m - 0.5, 0.1 * rng.normal(), 0.1 * rng.normal()])
        R_ItoG = R_CtoG @ R_CtoI.T
        p_IinG = p_CinG - R_ItoG @ p_CinI
        pc = R_CtoG.T @ (p_F - p_CinG)
        xn.append(pc[:2] / pc[2] + noise * rng.normal(size=2))
        R_I.append(R_ItoG)
        p_I.append(p_IinG)
    W = np.repeat((np.eye(2) * 400.0)[None], n_obs, axis=0)  # 1 px at f = 400
    idx = np.arange(n_obs) if K is None else rng.permutation(K)[:n_obs]
    return View(np.array(R_I), np.array(p_I), np.array(xn), W, R_CtoI, p_CinI, idx)


def test_view_system_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    v = _view(rng, 4, extr_angle=0.3, K=6)
    H_x, H_f, r, depth = view_system(v, P_F)
    assert np.all(depth > 0) and np.allclose(r, 0.0, atol=1e-9)  # noise-free: zero residual

    def h(R, p, pf):
        w = View(R, p, v.xn, v.W, v.R_CtoI, v.p_CinI, v.clone_index)
        return -view_system(w, pf)[2]  # r = W (z - h): -r moves with W h

    base = h(v.R_ItoG, v.p_IinG, P_F)
    eps = 1e-6
    num = np.zeros_like(H_x)
    for c in range(H_x.shape[1] // 6):
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            R, p = v.R_ItoG.copy(), v.p_IinG.copy()
            sel = np.asarray(v.clone_index) == c
            R[sel] = exp_so3(d[:3]) @ R[sel]  # left / global perturbation (zenvio.sensors, core/sensors.py)
            p[sel] = p[sel] + d[3:]
            num[:, 6 * c + j] = (h(R, p, P_F) - base) / eps
    np.testing.assert_allclose(H_x, num, atol=2e-3 * np.abs(H_x).max())
    num_f = np.stack([(h(v.R_ItoG, v.p_IinG, P_F + eps * e) - base) / eps for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(H_f, num_f, atol=2e-3 * np.abs(H_f).max())


def test_triangulation_over_robots_with_different_extrinsics():
    rng = np.random.default_rng(1)
    a, b = _view(rng, 3, extr_angle=0.0), _view(rng, 3, extr_angle=1.2)
    pf = triangulate_views([a, b])
    np.testing.assert_allclose(pf, P_F, atol=1e-6)


def test_robust_triangulation_drops_a_gross_outlier():
    rng = np.random.default_rng(2)
    a, b = _view(rng, 4, noise=1 / 400), _view(rng, 4, noise=1 / 400)
    b.xn[2] += 0.05  # 20 px off: a wrong pixel on the right track
    pf, views, drops = robust_triangulate_views([a, b], gate=13.8)
    assert drops == 1 and len(views[1]) == 3 and len(views[0]) == 4
    assert np.linalg.norm(pf - P_F) < 0.05


def test_split_joint_rows_do_not_depend_on_the_feature():
    """After the split projection the joint rows carry no feature term: a feature shift
    leaves them unchanged to first order (eq 24)."""
    rng = np.random.default_rng(3)
    a, b = _view(rng, 4, K=5), _view(rng, 3, K=4)
    pf = P_F + np.array([0.01, 0.0, -0.02])
    Ha, Hfa, ra, _ = view_system(a, pf)
    Hb, Hfb, rb, _ = view_system(b, pf)
    split = split_projection(Ha, Hfa, ra, [(Hb, Hfb, rb)])
    assert split.joint_r.shape == (3,) and split.own_r.shape == (len(ra) - 3,)
    # Residual of both robots for a small feature change, projected the same way:
    df = np.array([0.003, -0.002, 0.004])
    dra, drb = Hfa @ df, Hfb @ df
    moved = split_projection(Ha, Hfa, ra + dra, [(Hb, Hfb, rb + drb)])
    np.testing.assert_allclose(moved.joint_r, split.joint_r, atol=1e-9)
    np.testing.assert_allclose(moved.own_r, split.own_r, atol=1e-9)


def test_naive_fusion_claims_more_than_ci():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    P_i = A @ A.T + np.eye(6)
    B = rng.normal(size=(6, 6))
    P_o = B @ B.T + np.eye(6)
    H_i, H_o = rng.normal(size=(3, 6)), rng.normal(size=(3, 6))
    others = [OtherRobot(H_o, P_o)]
    _, P_ci = ci_ekf_update(P_i, H_i, others, np.zeros(3), np.eye(3), fixed_weights(1, 0.001))
    _, P_naive = naive_ekf_update(P_i, H_i, others, np.zeros(3), np.eye(3))
    assert np.all(np.linalg.eigvalsh(P_ci - P_naive) > -1e-9)
    assert np.trace(P_ci) > np.trace(P_naive)


@pytest.mark.parametrize("field, value", [("w_other", 0.0), ("weights", "max"), ("delay_frames", -1),
                                          ("query_every", 0), ("min_other_obs", 1), ("gate_prob", 1.0)])
def test_bad_fusion_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FusionOptions(**{field: value})


def test_fusion_options_from_toml_table():
    o = FusionOptions.from_dict({"weights": "trace", "places": {"max_age_s": 2.0}})
    assert o.weights == "trace" and o.places.max_age_s == 2.0
    with pytest.raises(ValueError, match="w_othr"):
        FusionOptions.from_dict({"w_othr": 0.01})
