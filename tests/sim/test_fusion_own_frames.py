"""frames = "own": dc-full-history estimates the 4-dof transform to every peer, then fuses.

ar_table, 3 agents, seed 0, 20 s, 150 tracked features; every agent starts in its own
gravity-aligned frame (first pose, yaw and position zeroed) and is judged against the
ground truth mapped into that frame (no fitting). The truth transforms between the
frames (AgentTruth.T_ownToWorld) are read only here, to score the estimated ones.
"""
from __future__ import annotations

import numpy as np
import pytest

from zenvio.agent.fusion.inprocess import CooperativeFleet, fusion_for_sensors
from zenvio.agent.pipeline import run_agent
from zenvio.eval.metrics import ate, nees
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

SEED, DURATION_S, FEATURES = 0, 20.0, 150


@pytest.fixture(scope="module")
def runs():
    res = simulate(load_scenario("ar_table", duration_s=DURATION_S, camera__max_features=FEATURES, frames="own"), SEED)
    fusion = fusion_for_sensors(None, res.sensors)   # what zenvio run picks for an own-frame source
    assert fusion.frames == "own"
    fleet = CooperativeFleet("dc-full-history", res.sensors, fusion)
    coop = fleet.run()
    indp = [run_agent("indp-slam", s) for s in res.sensors]
    return res, fleet, coop, indp


def test_every_peer_is_aligned_early_and_within_its_covariance(runs):
    res, fleet, coop, _ = runs
    for agent, run in zip(fleet.agents, coop):
        T_i = res.truth[agent.agent_id].T_ownToWorld
        peers = {s.agent_id for s in res.sensors} - {agent.agent_id}
        assert set(agent.peer_frames) == peers
        for a, pf in agent.peer_frames.items():
            assert pf.aligned, (agent.agent_id, a, pf.last)
            print(f"agent {agent.agent_id} aligned to {a} at {pf.aligned_at:.1f} s")
            assert pf.aligned_at < 0.5 * DURATION_S
            assert run.counters[f"aligned_peer{a}_at_s"] == pf.aligned_at
            T = np.linalg.inv(T_i) @ res.truth[a].T_ownToWorld
            e = np.concatenate([[np.angle(np.exp(1j * (pf.transform.psi - np.arctan2(T[1, 0], T[0, 0]))))],
                                pf.transform.t - T[:3, 3]])
            assert e @ np.linalg.solve(pf.transform.cov, e) < 18.5   # chi2(4) 0.999
        assert run.counters["common_features"] > 100


def test_own_frame_fusion_beats_indp_slam_and_stays_consistent(runs):
    res, _, coop, indp = runs
    a_coop = np.mean([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(coop)])
    a_indp = np.mean([ate(r.estimates, res.truth[k])["ate_pos_m"] for k, r in enumerate(indp)])
    print(f"own frames ATE pos: dc-full-history {a_coop:.4f} m, indp-slam {a_indp:.4f} m")
    assert a_coop < a_indp
    ne = [nees(r.estimates, res.truth[k]) for k, r in enumerate(coop)]
    pos, ori = np.mean([n["nees_pos"] for n in ne]), np.mean([n["nees_ori"] for n in ne])
    print(f"NEES pos {pos:.2f} ori {ori:.2f}")
    assert pos <= 3.0 and ori <= 3.0
