"""A simulated device already moving, without its InitialState: init_mode "auto" starts it
from the dynamic (visual-inertial) initialization, and the run after that stays close to
the run started from the true state (bench/vi_init.py measures this over many seeds)."""
from __future__ import annotations

import dataclasses as dc
import json

import numpy as np

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.pipeline import run_agent
from zenvio.cli.main import main
from zenvio.eval.datasets import agent_truth_from
from zenvio.eval.metrics import ate, nees
from zenvio.sensors import ImuData, InitialState
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

T_START = 2.0


def _cut(sensors, truth, t_s, with_initial):
    frames = [f for f in sensors.frames if f.t >= t_s - 1e-9]
    t0 = frames[0].t
    m = sensors.imu.t >= t0 - 1e-9
    initial = None
    if with_initial:
        i = int(np.argmin(np.abs(truth.t - t0)))
        initial = InitialState(float(truth.t[i]), truth.q_ItoG[i], truth.p_IinG[i], truth.v_IinG[i], truth.bg[i],
                               truth.ba[i], sensors.initial.covariance)
    return dc.replace(sensors, frames=frames, initial=initial,
                      imu=ImuData(sensors.imu.t[m], sensors.imu.gyro[m], sensors.imu.accel[m]))


def test_self_initialized_run_in_motion():
    cfg = load_scenario("building", duration_s=T_START + 10.0, agents__count=1)
    sim = simulate(cfg, 0)
    s, truth = sim.sensors[0], sim.truth[0]
    assert np.linalg.norm(truth.v_IinG[np.searchsorted(truth.t, T_START)]) > 0.3   # moving at the cut

    self_run = run_agent("indp-slam", _cut(s, truth, T_START, False), EstimatorOptions(init_mode="auto"))
    ref_run = run_agent("indp-slam", _cut(s, truth, T_START, True))
    est = self_run.estimates
    assert len(est.t)
    t_init = float(est.t[0])
    assert t_init - T_START <= 2.0                           # initialized within 2 s of data
    own = agent_truth_from(truth, t_init)
    a_self, a_ref = ate(est, own), ate(ref_run.estimates, truth)
    assert a_self["ate_pos_m"] <= 2.0 * a_ref["ate_pos_m"]   # measured 0.019 vs 0.017 m
    assert a_self["ate_rot_deg"] < 1.5
    assert nees(est, own)["nees_pos"] < 10.0


def test_zenvio_run_self_init_judges_in_the_started_frame(tmp_path, capsys):
    """`zenvio run --self-init`: the estimators start themselves (no pose before the window
    fills), the report judges them in the frame they started in; refused for a cooperative
    variant and for a dataset."""
    rc = main(["run", "--scenario", "building", "--agents", "1", "--duration", "6", "--seed", "0", "--variant",
               "indp-slam", "--self-init", "--report", str(tmp_path / "r.json"), "-q"])
    assert rc == 0
    (agent,) = json.loads((tmp_path / "r.json").read_text())["agents"]
    assert agent["n_poses"] <= 61 - 14 and agent["ate_pos_m"] < 0.05   # 61 frames at 10 Hz, >= 1.4 s to initialize
    rc = main(["run", "--scenario", "building", "--duration", "1", "--variant", "dc-full-window", "--self-init",
               "--report", str(tmp_path / "x.json"), "-q"])
    assert rc != 0 and "--self-init applies to the single-agent variants" in capsys.readouterr().err
