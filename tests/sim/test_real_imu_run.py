"""indp-slam on the real EuRoC IMU (MH_04, first 20 s) with the simulated camera.

Bounds, from measurements of this setup (seeds 0-1, 3.3 m of take-off and flight):
ATE ~0.02 m / 0.25 deg and NEES ~2 / ~2. Before the real-IMU fixes (camera on a
smoothed spline, datasheet accel noise) the same run gave 4.6 m / 1.4 deg, NEES 122 /
131; with the recorded poses but the datasheet accel noise 0.09 m, NEES 63 / 12. The
bounds (3x the ATE, NEES < 8 for one 20 s run) sit between.
"""
from __future__ import annotations

import pytest

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.pipeline import run_agent
from zenvio.eval.metrics import ate, nees
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


@pytest.mark.parametrize("seed", [0, 1])
def test_indp_slam_with_real_imu_stays_accurate_and_consistent(shared_data, seed):
    d = shared_data / "euroc"
    cfg = load_scenario("room", duration_s=20.0, agents={"count": 1},
                        trajectory={"kind": "file", "files": [str(d / "MH_04_difficult.csv")]},
                        imu={"files": [str(d / "MH_04_difficult_imu0.csv")]})
    res = simulate(cfg, seed=seed)
    run = run_agent("indp-slam", res.sensors[0], EstimatorOptions(max_slam=5))
    a, n = ate(run.estimates, res.truth[0]), nees(run.estimates, res.truth[0])
    msg = f"seed {seed}: {a['ate_pos_m']:.3f} m / {a['ate_rot_deg']:.3f} deg, NEES {n['nees_pos']:.2f} / {n['nees_ori']:.2f}"
    assert a["ate_pos_m"] < 0.06 and a["ate_rot_deg"] < 0.75, msg
    assert n["nees_pos"] < 8.0 and n["nees_ori"] < 8.0, msg
