"""Seeded simulator runs (ar_table, 30 s, 2 seeds): accuracy, NEES, robustness.

Thresholds come from the 60 s / 3-seed spread (bench/results/estimator_tables.md has the
20-seed figures): position/orientation NEES of a consistent filter average 3; we allow
[0.5, 6] for 6 agent-runs, and SLAM features must not make accuracy worse.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.variants import make_estimator
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

SEEDS = (0, 1)


def _run(sensors, truth, variant, options=None):
    est = make_estimator(variant, sensors.calibration, sensors.initial, options)
    imu = sensors.imu
    j = 0
    e_p, e_o, n_p, n_o, out = [], [], [], [], []
    for fr in sensors.frames:
        k = int(np.searchsorted(imu.t, fr.t, side="right"))
        est.feed_imu_batch(imu.t[j:k], imu.gyro[j:k], imu.accel[j:k])
        j = k
        out.append(est.feed_frame(fr))
        t, q, p, cov = est.pose()
        i = int(np.argmin(np.abs(truth.t - t)))
        eth = (Rotation.from_quat(truth.q_ItoG[i]) * Rotation.from_quat(q).inv()).as_rotvec()
        ep = truth.p_IinG[i] - p
        e_p.append(ep @ ep)
        e_o.append(eth @ eth)
        n_p.append(ep @ np.linalg.solve(cov[3:, 3:], ep))
        n_o.append(eth @ np.linalg.solve(cov[:3, :3], eth))
    return dict(ate_p=np.sqrt(np.mean(e_p)), ate_o=np.degrees(np.sqrt(np.mean(e_o))),
                nees_p=np.mean(n_p), nees_o=np.mean(n_o), out=out)


@pytest.fixture(scope="module")
def ar_runs():
    res = {"indp": [], "indp-slam": []}
    opts = EstimatorOptions(max_slam=3)
    for seed in SEEDS:
        sim = simulate(load_scenario("ar_table", duration_s=30.0), seed)
        for s, tr in zip(sim.sensors, sim.truth):
            res["indp"].append(_run(s, tr, "indp", opts))
            res["indp-slam"].append(_run(s, tr, "indp-slam", opts))
    return res


@pytest.mark.parametrize("variant", ["indp", "indp-slam"])
def test_nees_is_consistent(ar_runs, variant):
    nees_p = np.mean([r["nees_p"] for r in ar_runs[variant]])
    nees_o = np.mean([r["nees_o"] for r in ar_runs[variant]])
    assert 0.5 < nees_p < 6.0, nees_p
    assert 0.5 < nees_o < 6.0, nees_o


def test_accuracy_and_slam_helps(ar_runs):
    ate = {v: np.mean([r["ate_p"] for r in runs]) for v, runs in ar_runs.items()}
    ate_o = {v: np.mean([r["ate_o"] for r in runs]) for v, runs in ar_runs.items()}
    # ~19 m paths: far better than dead reckoning (metres), SLAM no worse than MSCKF only.
    assert ate["indp"] < 0.25
    assert ate["indp-slam"] < 0.12
    assert ate["indp-slam"] <= ate["indp"]
    assert ate_o["indp-slam"] < 1.5


def test_imu_only_drifts_far_more(ar_runs):
    sim = simulate(load_scenario("ar_table", duration_s=30.0, agents__count=1), SEEDS[0])
    r = _run(sim.sensors[0], sim.truth[0], "imu-only")
    assert r["ate_p"] > 5 * ar_runs["indp"][0]["ate_p"]


def test_five_percent_outliers_gated_without_divergence():
    sim = simulate(load_scenario("ar_table", duration_s=30.0, agents__count=1,
                                 descriptors__outlier_rate=0.05), 0)
    r = _run(sim.sensors[0], sim.truth[0], "indp-slam", EstimatorOptions(max_slam=3))
    caught = sum(o.outlier_observations + o.rejected_chi2 for o in r["out"])
    assert caught > 0
    assert r["ate_p"] < 0.15
    assert r["nees_p"] < 8.0


def test_own_frame_mode_and_determinism():
    """Given-state init works in frames='own' (gravity-aligned, yaw/position zeroed) and a
    seed fixes the run: two runs give bit-identical trajectories."""
    sim = simulate(load_scenario("ar_table", duration_s=15.0, agents__count=1, frames="own"), 2)
    s, tr = sim.sensors[0], sim.truth[0]
    assert np.allclose(s.initial.p_IinG, 0.0, atol=1e-9)
    a = _run(s, tr, "indp-slam", EstimatorOptions(max_slam=3))
    b = _run(s, tr, "indp-slam", EstimatorOptions(max_slam=3))
    assert a["ate_p"] < 0.1 and a["nees_p"] < 8.0
    assert a["ate_p"] == b["ate_p"] and a["nees_o"] == b["nees_o"]
