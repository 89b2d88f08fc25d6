"""Merged-frame ATE: estimates carried by the hub's transforms, truth by the simulator's."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.eval.report import merged_frame_metrics_from_truth
from zenvio.sensors import PoseEstimates
from zenvio.sim.types import AgentTruth


def _agent(agent_id, yaw_deg, offset, rng):
    n = 50
    t = np.arange(n) * 0.1
    p = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    q = Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3))).as_quat()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = offset
    z = np.zeros((n, 3))
    truth = AgentTruth(agent_id, t, q, p, z, z, z, T)
    est = PoseEstimates(t, q.copy(), p.copy(), np.tile(np.eye(6) * 1e-4, (n, 1, 1)))
    return truth, est


def _merge(truths, yaw_error_deg=0.0):
    root = truths[0]
    out = {}
    for tr in truths:
        T = np.linalg.inv(root.T_ownToWorld) @ tr.T_ownToWorld
        R = Rotation.from_euler("z", yaw_error_deg if tr.agent_id != root.agent_id else 0.0, degrees=True)
        R = R * Rotation.from_matrix(T[:3, :3])
        out[str(tr.agent_id)] = {"q_AtoRoot": R.as_quat().tolist(), "p_AinRoot": T[:3, 3].tolist()}
    return {"root": str(root.agent_id), "transforms": out}


def test_exact_transforms_give_the_agents_own_errors_and_a_wrong_yaw_shows():
    rng = np.random.default_rng(0)
    pairs = [_agent(0, 10.0, [1.0, 2.0, 0.0], rng), _agent(1, 100.0, [-3.0, 0.5, 0.2], rng),
             _agent(2, -45.0, [0.0, -4.0, 0.0], rng)]
    truths = [p[0] for p in pairs]
    results = {p[0].agent_id: {"estimates": p[1]} for p in pairs}
    exact = merged_frame_metrics_from_truth(truths, results, _merge(truths))
    assert all(m["merged"] and m["ate_pos_m"] < 1e-9 and m["ate_rot_deg"] < 1e-6 for m in exact.values())
    off = merged_frame_metrics_from_truth(truths, results, _merge(truths, yaw_error_deg=2.0))
    assert off[0]["ate_pos_m"] < 1e-9  # the root is not moved
    for a in (1, 2):
        assert abs(off[a]["ate_rot_deg"] - 2.0) < 1e-6 and off[a]["ate_pos_m"] > 1e-3


def test_agents_the_merge_did_not_place_are_reported_unmerged():
    rng = np.random.default_rng(1)
    pairs = [_agent(0, 0.0, [0, 0, 0], rng), _agent(1, 30.0, [1, 1, 0], rng)]
    truths = [p[0] for p in pairs]
    merge = _merge(truths)
    del merge["transforms"]["1"]
    out = merged_frame_metrics_from_truth(truths, {p[0].agent_id: {"estimates": p[1]} for p in pairs}, merge)
    assert out[1] == {"merged": False} and out[0]["merged"]
