"""CI-EKF update (CI-VIO eqs 19–22) and the split nullspace projection (eqs 23–24)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from zenvio.agent.fusion.ci import (
    OtherRobot,
    _WeightCost,
    ci_ekf_update,
    combined_projection,
    feature_constraint,
    fixed_weights,
    optimal_weights,
    split_projection,
)


def _spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def test_without_other_robots_ci_is_the_kalman_update():
    rng = np.random.default_rng(0)
    P, H, R = _spd(rng, 6), rng.normal(size=(4, 6)), _spd(rng, 4, 0.1)
    r = rng.normal(size=4)
    dx, P_post = ci_ekf_update(P, H, [], r, R, [1.0])
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    np.testing.assert_allclose(dx, K @ r, rtol=1e-10)
    np.testing.assert_allclose(P_post, (np.eye(6) - K @ H) @ P, rtol=1e-9, atol=1e-12)


def test_ci_posterior_is_psd_and_no_smaller_than_joint_kalman():
    """CI never claims more than the joint EKF with the true (here: zero) correlation."""
    rng = np.random.default_rng(1)
    P_i, P_o = _spd(rng, 6), _spd(rng, 5)
    H_i, H_o = rng.normal(size=(3, 6)), rng.normal(size=(3, 5))
    R = 0.01 * np.eye(3)
    _, P_ci = ci_ekf_update(P_i, H_i, [OtherRobot(H_o, P_o)], np.zeros(3), R, fixed_weights(1, 0.2))
    S = H_i @ P_i @ H_i.T + H_o @ P_o @ H_o.T + R
    P_kf = P_i - P_i @ H_i.T @ np.linalg.solve(S, H_i @ P_i)
    assert np.linalg.eigvalsh(P_ci).min() > 0
    assert np.linalg.eigvalsh(P_ci - P_kf).min() > -1e-9


def test_weights_validated():
    P = np.eye(3)
    with pytest.raises(ValueError, match="weights"):
        ci_ekf_update(P, np.eye(3), [OtherRobot(np.eye(3), P)], np.zeros(3), np.eye(3), [0.7, 0.7])
    with pytest.raises(ValueError, match="no weight"):
        fixed_weights(4, 0.25)


def test_optimal_weights_beat_fixed_ones():
    rng = np.random.default_rng(2)
    P_i, P_o = _spd(rng, 4), _spd(rng, 4, 0.05)
    H_i, H_o = -np.eye(4), np.eye(4)
    R = 1e-4 * np.eye(4)
    others = [OtherRobot(H_o, P_o)]
    for criterion in ("trace", "det"):
        w = optimal_weights(P_i, H_i, others, R, criterion)
        assert w.shape == (2,) and abs(w.sum() - 1) < 1e-9 and np.all(w > 0)
        _, P_opt = ci_ekf_update(P_i, H_i, others, np.zeros(4), R, w)
        _, P_fix = ci_ekf_update(P_i, H_i, others, np.zeros(4), R, fixed_weights(1, 0.001))
        if criterion == "trace":
            assert np.trace(P_opt) <= np.trace(P_fix) + 1e-9
        else:
            assert np.linalg.slogdet(P_opt)[1] <= np.linalg.slogdet(P_fix)[1] + 1e-9


def test_naive_fusion_of_correlated_estimates_is_overconfident_and_ci_is_not():
    """Robot o's estimate is a copy of robot i's (rumour): naive EKF double counts it."""
    rng = np.random.default_rng(3)
    n, trials, rounds = 3, 200, 4
    nees_naive, nees_ci = [], []
    for _ in range(trials):
        x = rng.normal(size=n)
        P_i = np.eye(n)
        xi = x + rng.normal(size=n)
        xi_naive, P_naive, xi_ci, P_ci = xi.copy(), P_i.copy(), xi.copy(), P_i.copy()
        for _ in range(rounds):
            # The other robot re-broadcasts robot i's own (current) estimate, slightly noised,
            # with an honest marginal covariance — but correlated with robot i's error.
            for est, P, kind in ((xi_naive, P_naive, "naive"), (xi_ci, P_ci, "ci")):
                xo = est + rng.normal(scale=0.1, size=n)
                P_o = P + 0.01 * np.eye(n)
                r = est - xo  # = -dx_i + dx_o (errors: true - estimate)
                others = [OtherRobot(np.eye(n), P_o)]
                R = 1e-6 * np.eye(n)
                w = [1.0 - 1e-9, 1e-9] if kind == "naive" else optimal_weights(P, -np.eye(n), others, R)
                if kind == "naive":
                    S = P + P_o + R
                    K = -P @ np.linalg.inv(S)
                    est += K @ r
                    P[:] = P - K @ (-P)  # (I - K H) P with H = -I
                    P[:] = 0.5 * (P + P.T)
                else:
                    dx, P_new = ci_ekf_update(P, -np.eye(n), others, r, R, w)
                    est += dx
                    P[:] = P_new
        for est, P, out in ((xi_naive, P_naive, nees_naive), (xi_ci, P_ci, nees_ci)):
            e = x - est
            out.append(e @ np.linalg.solve(P, e))
    bound = chi2.ppf(0.975, n * trials) / trials  # 95 % two-sided upper bound on mean NEES
    assert np.mean(nees_naive) > 2 * bound, np.mean(nees_naive)
    assert np.mean(nees_ci) < bound, np.mean(nees_ci)


def _feature_rows(rng, n_x, m):
    H_x = rng.normal(size=(m, n_x))
    H_f = rng.normal(size=(m, 3))
    r = rng.normal(size=m)
    return H_x, H_f, r


def test_split_projection_keeps_the_combined_information_about_this_robot():
    """Split (eq 24) + the dropped own-nullspace rows of the others == combined projection."""
    rng = np.random.default_rng(4)
    H_x_i, H_f_i, r_i = _feature_rows(rng, 8, 10)
    others = [_feature_rows(rng, 7, 8), _feature_rows(rng, 6, 6)]
    split = split_projection(H_x_i, H_f_i, r_i, others)
    Hc_i, Hc_o, rc = combined_projection(H_x_i, H_f_i, r_i, others)

    def info(blocks):
        H = np.hstack(blocks)
        return H.T @ H

    n_o = [o[0].shape[1] for o in others]
    combined = info([Hc_i] + Hc_o)
    joint = info([split.joint_H_i] + split.joint_H_others)
    own = np.zeros_like(combined)
    own[:8, :8] = split.own_H_i.T @ split.own_H_i
    dropped = np.zeros_like(combined)
    offset = 8
    for (H_x_o, H_f_o, _), n in zip(others, n_o):
        Q, _ = np.linalg.qr(H_f_o, mode="complete")
        N_o = Q[:, 3:]
        dropped[offset : offset + n, offset : offset + n] = (N_o.T @ H_x_o).T @ (N_o.T @ H_x_o)
        offset += n
    np.testing.assert_allclose(joint + own + dropped, combined, rtol=1e-9, atol=1e-9)
    # Row counts: the split system is smaller, which is its point (Table V).
    assert split.joint_r.size + split.own_r.size < rc.size
    # The joint rows are free of the feature: they came from a left nullspace.
    assert split.joint_r.size == 3 * (1 + len(others)) - 3


def test_feature_constraint_linearization():
    p_a, p_b = np.array([1.0, 2.0, 3.0]), np.array([1.1, 1.9, 3.05])
    r, H_a, H_b = feature_constraint(p_a, p_b)
    # With the true feature p (both errors dp = p - p_hat), r = H_a dp_a + H_b dp_b exactly.
    p = np.array([1.05, 1.95, 3.02])
    np.testing.assert_allclose(H_a @ (p - p_a) + H_b @ (p - p_b), r, atol=1e-12)


def test_weight_cost_matches_the_posterior_and_its_gradient():
    """The (m, m) trace / logdet formulas equal the (n, n) posterior's; gradient by finite differences."""

    rng = np.random.default_rng(7)
    n, m = 9, 5
    P_i = _spd(rng, n)
    others = [OtherRobot(rng.normal(size=(m, k)), _spd(rng, k, 0.3)) for k in (4, 6)]
    H_i, R = rng.normal(size=(m, n)), _spd(rng, m, 0.05)
    w = np.array([0.6, 0.3, 0.1])
    _, P_post = ci_ekf_update(P_i, H_i, others, np.zeros(m), R, w)
    for criterion, direct in (("trace", np.trace(P_post)), ("det", np.linalg.slogdet(P_post)[1] - np.linalg.slogdet(P_i)[1])):
        c = _WeightCost(P_i, H_i, others, R, criterion)
        f, g = c.value_and_grad(w)
        assert f == pytest.approx(direct, rel=1e-9)
        h = 1e-6
        fd = [(c.value_and_grad(w + h * e)[0] - c.value_and_grad(w - h * e)[0]) / (2 * h) for e in np.eye(3)]
        np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_optimal_weights_with_many_components_beat_every_sampled_weight():
    rng = np.random.default_rng(8)
    n, m = 12, 8
    P_i = _spd(rng, n)
    others = [OtherRobot(rng.normal(size=(m, 6)), _spd(rng, 6, s)) for s in (0.01, 0.1, 1.0, 3.0)]
    H_i, R = rng.normal(size=(m, n)), 0.1 * np.eye(m)
    w = optimal_weights(P_i, H_i, others, R, "trace", start=fixed_weights(4, 0.001))
    assert w.shape == (5,) and abs(w.sum() - 1) < 1e-9 and np.all(w > 0)
    trace = lambda w: np.trace(ci_ekf_update(P_i, H_i, others, np.zeros(m), R, w)[1])
    best = trace(w)
    assert best <= trace(fixed_weights(4, 0.001)) + 1e-9
    assert all(best <= trace(rng.dirichlet(np.ones(5))) + 1e-9 for _ in range(200))
