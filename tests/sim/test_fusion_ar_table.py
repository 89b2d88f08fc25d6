"""dc-cmsckf (CI-VIO §IV-D, §V) on the simulated AR-table session, judged with truth.

Seeds 0-1, 20 s, 3 agents, frames = "shared". The scenario tracks a frontend-like 150
features per frame (as tests/sim/test_places_ar_table.py explains, ~25 leave too few
shared landmarks for any two-view verification). Seed 1 additionally receives injected
mismatched keyframes (right descriptors and geometry, permuted track ids: verification
accepts them, so only the joint gate can reject the wrong links they create).

The truth (landmark ids of the observations) is read only here, to score the links the
agents actually fused.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.pipeline import run_agent
from zenvio.eval.metrics import ate, nees
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

SEEDS = (0, 1)
DURATION_S = 20.0
FEATURES = 150
TAMPERED_SEED = 1
PREFIX_FRAMES = 121  # 12 s: the extra variants run on a prefix (the filters are causal)


def _prefix(est, n=PREFIX_FRAMES):
    """The first n poses of a run: what a run over the first n frames gives."""
    return dataclasses.replace(est, t=est.t[:n], q_ItoG=est.q_ItoG[:n], p_IinG=est.p_IinG[:n],
                               covariance=est.covariance[:n])


def _short(sensors, n=PREFIX_FRAMES):
    return [dataclasses.replace(s, frames=s.frames[:n]) for s in sensors]


def _tamper(rng):
    """Every 10th keyframe of each sender reaches the others with permuted track ids."""

    def tamper(share, recipient):
        kf = share.keyframe
        if kf is None or share.seq % 10 != 5:
            return share
        bad = dataclasses.replace(kf, track_ids=rng.permutation(kf.track_ids))
        return dataclasses.replace(share, keyframe=bad)

    return tamper


@pytest.fixture(scope="module")
def runs():
    out = {}
    for seed in SEEDS:
        res = simulate(load_scenario("ar_table", duration_s=DURATION_S, camera__max_features=FEATURES), seed)
        tamper = _tamper(np.random.default_rng(seed)) if seed == TAMPERED_SEED else None
        fleet = CooperativeFleet("dc-cmsckf", res.sensors, FusionOptions(), tamper=tamper)
        coop = fleet.run()
        indp = [run_agent("indp", s) for s in res.sensors]
        out[seed] = (res, fleet, coop, indp)
    return out


def _ate(run_list, res):
    return np.array([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(run_list)])


def test_dc_cmsckf_is_more_accurate_than_indp(runs):
    coop = np.mean([_ate(c, res).mean() for res, _, c, _ in runs.values()])
    indp = np.mean([_ate(i, res).mean() for res, _, _, i in runs.values()])
    print(f"ATE pos: dc-cmsckf {coop:.4f} m, indp {indp:.4f} m")
    assert coop < indp


def test_dc_cmsckf_is_consistent(runs):
    """Average raw 3-dof NEES at most 3 (the distributed variants are conservative)."""
    rows = []
    for res, _, coop, _ in runs.values():
        for k, r in enumerate(coop):
            n = nees(r.estimates, res.truth[k])
            rows.append((n["nees_pos"], n["nees_ori"]))
    rows = np.array(rows)
    print("NEES (pos, ori) per agent:", np.round(rows, 2).tolist())
    assert np.all(np.isfinite(rows))
    assert rows[:, 0].mean() <= 3.0
    assert rows[:, 1].mean() <= 3.0


def test_fused_inter_agent_links_are_right(runs):
    """False-accept rate of the fused inter-agent feature links <= 1 %, and the injected
    mismatched keyframes' links are created but rejected by the joint gate."""
    fused = wrong = 0
    gated_wrong = gated_wrong_rejected = 0
    for seed, (res, fleet, _, _) in runs.items():
        lm = res.track_landmarks()
        for k, agent in enumerate(fleet.agents):
            for mine, a, theirs in agent.used_pairs:
                fused += 1
                wrong += lm[k][mine] != lm[a][theirs]
            for mine, links, c2, dof in agent.gate_log:
                if any(lm[k][mine] != lm[a][t] for a, t in links.items()):
                    gated_wrong += 1
                    gated_wrong_rejected += not c2 <= agent._gate_threshold(dof)
    print(f"fused links {fused}, wrong {wrong}; wrong candidates {gated_wrong}, "
          f"rejected {gated_wrong_rejected}")
    assert fused >= 500  # common features are found on the shared table
    assert wrong / fused <= 0.01
    assert gated_wrong >= 10  # the injected keyframes did create wrong links ...
    assert gated_wrong_rejected / gated_wrong >= 0.95  # ... which the gate threw out


def test_fleet_is_deterministic(runs):
    """Same input, same run: a second pass over seed 0's first seconds matches exactly."""
    res, fleet, coop, _ = runs[0]
    short = [dataclasses.replace(s, frames=s.frames[:50]) for s in res.sensors[:2]]
    again = CooperativeFleet("dc-cmsckf", short, FusionOptions()).run()
    again2 = CooperativeFleet("dc-cmsckf", short, FusionOptions()).run()
    for a, b in zip(again, again2):
        np.testing.assert_array_equal(a.estimates.p_IinG, b.estimates.p_IinG)
        np.testing.assert_array_equal(a.estimates.covariance, b.estimates.covariance)
    assert sum(r.counters.get("common_features", 0) for r in again) > 0


def test_naive_fusion_without_ci_becomes_overconfident(runs):
    """The same common-feature update as a plain EKF that ignores the unknown
    cross-correlations (weights = "naive") claims far more than it knows; CI does not."""
    res, _, coop, _ = runs[0]
    naive = CooperativeFleet("dc-cmsckf", _short(res.sensors), FusionOptions(weights="naive")).run()
    n_naive = np.mean([nees(r.estimates, res.truth[k])["nees_pos"] for k, r in enumerate(naive)])
    n_ci = np.mean([nees(_prefix(r.estimates), res.truth[k])["nees_pos"] for k, r in enumerate(coop)])
    print(f"position NEES over 12 s: naive {n_naive:.2f}, CI {n_ci:.2f}")
    assert n_ci <= 3.0
    assert n_naive > 5.0 and n_naive > 2.0 * n_ci


def test_dc_full_window_uses_common_slam_features_and_stays_consistent(runs):
    """dc-full-window (§IV-E): this robot's SLAM features take the others' measurements or,
    when both hold the feature in their state, the constraint p_fa = p_fb (eqs 27-29)."""
    res, _, coop, indp = runs[0]
    fleet = CooperativeFleet("dc-full-window", _short(res.sensors), FusionOptions())
    full = fleet.run()
    counters = [r.counters for r in full]
    assert sum(c.get("common_slam_constraints", 0) for c in counters) > 0
    assert sum(c.get("common_slam_measurement_updates", 0) for c in counters) > 0
    lm = res.track_landmarks()
    links = [(k, m, a, t) for k, ag in enumerate(fleet.agents) for m, a, t in ag.used_pairs]
    wrong = sum(lm[k][m] != lm[a][t] for k, m, a, t in links)
    assert wrong / len(links) <= 0.01
    e_full = np.mean([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(full)])
    e_indp = np.mean([ate(_prefix(r.estimates), res.truth[k])["ate_pos_m"] for k, r in enumerate(indp)])
    n = np.array([[nees(r.estimates, res.truth[k])[key] for key in ("nees_pos", "nees_ori")]
                  for k, r in enumerate(full)])
    print(f"dc-full-window 12 s: ATE {e_full:.4f} m (indp {e_indp:.4f}), NEES {np.round(n, 2).tolist()}")
    assert e_full < e_indp
    assert n[:, 0].mean() <= 3.0 and n[:, 1].mean() <= 3.0
