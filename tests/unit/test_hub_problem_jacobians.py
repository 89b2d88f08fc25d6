"""The hub problem's analytic Jacobians against central finite differences.

Every column of the single-map Jacobian (IMU, prior and reprojection rows, CM eq 22 / 6),
of the merged BLS (eq 33: observations re-expressed through the 4-dof transforms, eq 31)
and of the common-feature constraints (eq 14 linearized, eq 35) is the derivative of the
residual along the problem's own retraction: keyframes [dθ (left), dp, dv, dbg, dba],
inverse-depth features additive, transforms [yaw, t] additive.
"""
from __future__ import annotations

import numpy as np
import pytest

from bench.merge_synth import make_problem, truth_tau
from zenvio.hub.solver.bls import merged_state_vector_step
from zenvio.hub.solver.problem import (
    Transforms,
    linearize_constraints,
    linearize_merged,
    linearize_single,
    tau_columns,
)

EPS = 1e-6


@pytest.fixture(scope="module")
def problem():
    maps, common, truth, _ = make_problem(3, n_agents=3, n_kf=8, n_landmarks=100, init_noise=0.05)
    yaw, t, n = truth_tau(truth)
    rng = np.random.default_rng(0)
    # away from the truth, so that no residual sits at a symmetric point
    tau = Transforms(yaw + rng.normal(0, 0.05, n), t + rng.normal(0, 0.1, (n, 3)), np.arange(n) > 0)
    # common features observed by both non-root agents, so every transform has rows
    assert set(common.agent_b.tolist()) | set(common.agent_a.tolist()) == {0, 1, 2}
    return maps, common, tau


def _copies(maps, tau):
    return [m.copy() for m in maps], tau.copy()


def _numeric(n_cols: int, residual, step) -> np.ndarray:
    """Central differences of residual() along each unit step(i, ±EPS)."""
    cols = []
    for i in range(n_cols):
        rp = residual(*step(i, EPS))
        rm = residual(*step(i, -EPS))
        cols.append((rp - rm) / (2 * EPS))
    return np.stack(cols, axis=1)


def _assert_close(J: np.ndarray, N: np.ndarray) -> None:
    scale = np.maximum(1.0, np.abs(N))
    worst = np.unravel_index(np.argmax(np.abs(J - N) / scale), J.shape)
    assert np.allclose(J, N, rtol=1e-4, atol=1e-5 * np.abs(N).max()), \
        f"analytic {J[worst]:.6g} vs numeric {N[worst]:.6g} at row {worst[0]}, column {worst[1]}"


def test_single_map_jacobian_matches_finite_differences(problem):
    m = problem[0][1]
    J, _ = linearize_single(m)

    def step(i, h):
        mm = m.copy()
        d = np.zeros(m.dim)
        d[i] = h
        mm.retract_inplace(d)
        return (mm,)

    N = _numeric(m.dim, lambda mm: linearize_single(mm)[1], step)
    _assert_close(J.toarray(), N)


def test_merged_bls_jacobian_matches_finite_differences(problem):
    maps, common, tau = problem
    J, _, lay = linearize_merged(maps, common, tau)

    def step(i, h):
        mm, tt = _copies(maps, tau)
        d = np.zeros(lay.n)
        d[i] = h
        merged_state_vector_step(mm, lay, tt, d)
        return mm, tt

    N = _numeric(lay.n, lambda mm, tt: linearize_merged(mm, common, tt)[1], step)
    _assert_close(J.toarray(), N)


def test_constraint_jacobians_match_finite_differences(problem):
    maps, common, tau = problem
    col = tau_columns(tau)
    A, A_tau, _ = linearize_constraints(maps, common, tau, col)
    residual = lambda mm, tt: linearize_constraints(mm, common, tt, col)[2]
    for j, m in enumerate(maps):  # each agent's own block A_j
        def step(i, h, j=j, m=m):
            mm, tt = _copies(maps, tau)
            d = np.zeros(m.dim)
            d[i] = h
            mm[j].retract_inplace(d)
            return mm, tt

        _assert_close(A[j].toarray(), _numeric(m.dim, residual, step))

    def step_tau(i, h):
        mm, tt = _copies(maps, tau)
        agent = np.flatnonzero(tt.has)[i // 4]  # x_tau: [yaw, tx, ty, tz] per non-root agent
        if i % 4 == 0:
            tt.yaw[agent] += h
        else:
            tt.t[agent, i % 4 - 1] += h
        return mm, tt

    _assert_close(A_tau.toarray(), _numeric(A_tau.shape[1], residual, step_tau))


def test_the_check_catches_a_wrong_jacobian(problem):
    """The comparison is sharp: a Jacobian off by a sign in one block fails it."""
    m = problem[0][0]
    J, _ = linearize_single(m)
    J = J.toarray()
    J[:, 0] = -J[:, 0]

    def step(i, h):
        mm = m.copy()
        d = np.zeros(m.dim)
        d[i] = h
        mm.retract_inplace(d)
        return (mm,)

    N = _numeric(m.dim, lambda mm: linearize_single(mm)[1], step)
    with pytest.raises(AssertionError):
        _assert_close(J, N)
