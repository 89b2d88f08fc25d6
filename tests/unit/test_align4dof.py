"""4-dof alignment (CM paper §V-B, App. A): quartic solver, RANSAC, degeneracy."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from zenvio.geometry.align4dof import (
    Align4DofOptions,
    align_4dof_lsq,
    ransac_align_4dof,
    solve_unit_norm_lsq,
    yaw_matrix,
)


def _generic_constrained_lsq(A, b):
    """Reference: SLSQP on ||Aw-b||² with the equality ||w||² = 1, best of many starts."""
    best = None
    for ang in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        res = minimize(
            lambda w: np.sum((A @ w - b) ** 2),
            x0=np.array([np.cos(ang), np.sin(ang)]),
            constraints=[{"type": "eq", "fun": lambda w: w @ w - 1.0}],
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        )
        if res.success and (best is None or res.fun < best.fun):
            best = res
    return best.x, best.fun


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quartic_matches_generic_constrained_solver(seed):
    rng = np.random.default_rng(seed)
    # generic A (a12 != 0, a11 != a22), b well off the unit circle's image
    A = rng.normal(size=(7, 2)) * np.array([1.0, 3.0])
    b = rng.normal(size=7) * 2.0
    w = solve_unit_norm_lsq(A, b)
    w_ref, cost_ref = _generic_constrained_lsq(A, b)
    assert abs(np.linalg.norm(w) - 1) < 1e-12
    cost = np.sum((A @ w - b) ** 2)
    assert cost <= cost_ref + 1e-9
    np.testing.assert_allclose(w, w_ref, atol=1e-5)


def _scene(rng, n, theta, p, noise, outlier_frac):
    x_G2 = rng.uniform([-20, -15, 0], [20, 15, 6], size=(n, 3))
    x_G1 = x_G2 @ yaw_matrix(theta).T + p + rng.normal(scale=noise, size=(n, 3))
    n_out = int(round(outlier_frac * n))
    out = rng.choice(n, n_out, replace=False)
    x_G1[out] = rng.uniform([-30, -30, -2], [30, 30, 8], size=(n_out, 3))
    truth = np.ones(n, bool)
    truth[out] = False
    return x_G1, x_G2, truth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_yaw_and_translation_with_30pct_outliers(seed):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-np.pi, np.pi)
    p = rng.uniform(-10, 10, size=3)
    x1, x2, truth = _scene(rng, 200, theta, p, noise=0.05, outlier_frac=0.3)
    res = ransac_align_4dof(x1, x2, np.random.default_rng(100 + seed))
    assert res.ok
    dtheta = np.angle(np.exp(1j * (res.theta - theta)))
    assert abs(dtheta) < np.deg2rad(0.2)
    assert np.linalg.norm(res.p_G2inG1 - p) < 0.05
    # found (nearly) all inliers and no outlier that lies far from the model
    assert (res.inliers & truth).sum() >= 0.97 * truth.sum()
    assert (res.inliers & ~truth).sum() <= 3
    assert np.isfinite(res.yaw_sigma_rad) and res.yaw_sigma_rad < np.deg2rad(0.2)


def test_lsq_exact_on_noise_free_points():
    rng = np.random.default_rng(5)
    x2 = rng.normal(size=(10, 3)) * 5
    theta, p = 2.5, np.array([1.0, -2.0, 0.3])
    x1 = x2 @ yaw_matrix(theta).T + p
    th, pp = align_4dof_lsq(x1, x2)
    assert abs(np.angle(np.exp(1j * (th - theta)))) < 1e-10
    np.testing.assert_allclose(pp, p, atol=1e-10)


def test_degenerate_geometry_is_reported_not_raised():
    rng = np.random.default_rng(3)
    # a single point
    res = ransac_align_4dof(np.zeros((1, 3)), np.zeros((1, 3)), rng)
    assert res.degenerate == "too_few_points" and not res.ok
    # points on one vertical line: yaw unobservable
    z = np.linspace(0, 3, 12)
    x2 = np.column_stack([np.full(12, 2.0), np.full(12, 1.0), z])
    res = ransac_align_4dof(x2 + [1, 0, 0], x2, rng)
    assert res.degenerate in ("no_horizontal_extent", "too_few_points")
    # a horizontal line fixes yaw but is flagged collinear
    t = np.linspace(-5, 5, 20)
    x2 = np.column_stack([t, 0.5 * t, np.ones(20)])
    x1 = x2 @ yaw_matrix(0.7).T + [3, 1, 0]
    res = ransac_align_4dof(x1, x2, rng)
    assert res.ok and "collinear" in res.warnings
    assert abs(res.theta - 0.7) < 1e-6


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match="inlier_threshold_m"):
        Align4DofOptions(inlier_threshold_m=0)
