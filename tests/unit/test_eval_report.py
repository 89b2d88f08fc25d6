"""Run report JSON: fixed keys (ARCHITECTURE.md "Reports"), NaN-safe averages, strict JSON."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.eval import metrics
from zenvio.eval.report import evaluate_agent, mean_dicts, run_report, shared_segments, write_json
from zenvio.sensors import PoseEstimates
from zenvio.sim.types import AgentTruth

FIXED = ("ate_pos_m", "ate_rot_deg", "rpe", "nees_pos", "nees_ori", "frame_time_ms",
         "realtime_factor", "bandwidth", "path_length_m")


def _circle(agent_id, radius, n=400):
    t = np.linspace(0.0, 40.0, n)
    a = t / 40.0 * 2 * np.pi
    p = np.column_stack([radius * np.cos(a), radius * np.sin(a), 0.1 * np.sin(3 * a)])
    q = Rotation.from_euler("z", (a + np.pi / 2)[:, None]).as_quat()
    z = np.zeros((n, 3))
    return AgentTruth(agent_id, t, q, p, z, z.copy(), z.copy(), np.eye(4))


def _estimate(truth, rng, sigma, with_cov=True):
    n = len(truth.t)
    dp = rng.normal(0, sigma, (n, 3))
    dth = rng.normal(0, sigma / 10, (n, 3))
    R = Rotation.from_rotvec(-dth) * Rotation.from_quat(truth.q_ItoG)
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = (sigma / 10) ** 2 * np.eye(3)
    cov[:, 3:, 3:] = sigma**2 * np.eye(3)
    if not with_cov:
        cov[:] = np.nan
    return PoseEstimates(truth.t.copy(), R.as_quat(), truth.p_IinG - dp, cov)


def test_evaluate_agent_has_the_fixed_keys_and_consistent_values():
    truth = _circle(4, 5.0)
    est = _estimate(truth, np.random.default_rng(0), 0.05)
    row = evaluate_agent(est, truth, frame_times_s=np.full(100, 0.004), sim_duration_s=40.0, wall_s=2.0,
                         bandwidth={"sent_Bps": 1000.0, "received_Bps": 500.0, "by_type": {"state": 800.0}})
    for k in FIXED:
        assert k in row
    assert row["id"] == 4
    assert row["ate_pos_m"] == pytest.approx(metrics.ate(est, truth)["ate_pos_m"])
    assert row["ate_pos_m"] == pytest.approx(0.05 * np.sqrt(3), rel=0.1)
    assert row["path_length_m"] == pytest.approx(2 * np.pi * 5.0, rel=0.01)
    assert row["frame_time_ms"]["median"] == pytest.approx(4.0) and row["frame_time_ms"]["p95"] == pytest.approx(4.0)
    assert row["realtime_factor"] == pytest.approx(20.0)
    assert 2.0 < row["nees_pos"] < 4.0
    assert set(row["rpe"]) == {metrics.segment_key(s) for s in metrics.default_segments(row["path_length_m"])}
    assert row["bandwidth"]["by_type"] == {"state": 800.0}


def test_run_report_averages_over_seeds_and_agents_nan_safely(tmp_path):
    rng = np.random.default_rng(1)
    truths = [_circle(0, 5.0), _circle(1, 3.0)]
    per_seed = {}
    for seed, sig in ((0, 0.02), (1, 0.06)):
        per_seed[seed] = [
            evaluate_agent(_estimate(truths[0], rng, sig), truths[0], frame_times_s=[0.001, 0.003],
                           sim_duration_s=40.0, wall_s=4.0),
            # agent 1 has no covariance in seed 1 and no timing at all: NaN-safe averages
            evaluate_agent(_estimate(truths[1], rng, sig, with_cov=(seed == 0)), truths[1]),
        ]
    rep = run_report("indp-slam", per_seed)
    assert rep["variant"] == "indp-slam" and rep["seeds"] == [0, 1]
    assert [a["id"] for a in rep["agents"]] == [0, 1]
    a0, a1 = rep["agents"]
    assert len(a0["per_seed"]) == 2 and [r["seed"] for r in a0["per_seed"]] == [0, 1]
    assert a0["ate_pos_m"] == pytest.approx(np.mean([r["ate_pos_m"] for r in a0["per_seed"]]))
    assert a1["nees_pos"] == pytest.approx(a1["per_seed"][0]["nees_pos"])  # NaN in seed 1 skipped
    assert math.isnan(a1["realtime_factor"])
    avg = rep["average"]
    for k in FIXED:
        assert k in avg
    all_rows = a0["per_seed"] + a1["per_seed"]
    assert avg["ate_pos_m"] == pytest.approx(np.mean([r["ate_pos_m"] for r in all_rows]))
    assert avg["realtime_factor"] == pytest.approx(10.0)
    assert avg["frame_time_ms"]["median"] == pytest.approx(2.0)
    assert avg["n_runs"] == 4 and avg["n_agents"] == 2
    assert avg["n_poses"] == sum(r["n_poses"] for r in all_rows) == 4 * 400  # counts are totals
    # rpe keys of both agents (different path lengths) are all present in the average
    assert set(a0["rpe"]) | set(a1["rpe"]) == set(avg["rpe"])

    path = tmp_path / "sub" / "report.json"
    write_json(path, rep)
    text = path.read_text()
    assert "NaN" not in text
    back = json.loads(text)
    assert back["agents"][1]["realtime_factor"] is None
    assert back["average"]["ate_pos_m"] == pytest.approx(avg["ate_pos_m"])
    assert back["agents"][0]["bandwidth"].keys() >= {"sent_Bps", "received_Bps", "by_type"}


def test_numpy_values_become_plain_json():
    truth = _circle(2, 4.0, n=50)
    row = evaluate_agent(_estimate(truth, np.random.default_rng(2), 0.1), truth)
    row["extra"] = {"arr": np.arange(3), "f32": np.float32(1.5), "i64": np.int64(7)}
    rep = run_report("x", {np.int64(3): [row]})
    json.dumps(rep)  # no numpy types left (NaN allowed in memory)
    assert rep["seeds"] == [3] and type(rep["seeds"][0]) is int


def test_empty_estimate_gives_nan_metrics_not_a_crash():
    truth = _circle(0, 4.0, n=50)
    est = PoseEstimates(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
    row = evaluate_agent(est, truth)
    assert row["n_poses"] == 0 and math.isnan(row["ate_pos_m"])
    avg = mean_dicts([row, evaluate_agent(_estimate(truth, np.random.default_rng(0), 0.1), truth)])
    assert math.isfinite(avg["ate_pos_m"])


def test_shared_segments_come_from_the_shortest_judged_path():
    """Agents of 10 m and 40 m paths get one set of RPE segment lengths (10..50 % of 10 m),
    so the report's average RPE averages like with like."""
    def straight(length, aid):
        t = np.linspace(0.0, 10.0, 101)
        p = np.column_stack([t * length / 10.0, np.zeros_like(t), np.zeros_like(t)])
        q = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
        z = np.zeros_like(p)
        return (PoseEstimates(t, q, p, np.zeros((len(t), 6, 6))),
                AgentTruth(aid, t, q, p, z, z, z, np.eye(4)))

    short, long_ = straight(10.0, 0), straight(40.0, 1)
    assert shared_segments([short, long_]) == metrics.default_segments(10.0) == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert shared_segments([long_, (short[0], None)]) == metrics.default_segments(40.0)
    assert shared_segments([(short[0], None)]) == []
