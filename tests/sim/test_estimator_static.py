"""A device standing still (EuRoC MH_04 sits on the ground ~10-18 s before take-off):
without parallax the MSCKF window drifts; the zero-velocity update holds it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.sim.test_estimator_consistency import _run
from zenvio.agent.estimator import EstimatorOptions
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

MH04 = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "euroc" / "MH_04_difficult.csv"


def test_zero_velocity_update_bridges_the_static_start(shared_data):
    cfg = load_scenario("room", duration_s=22.0, agents__count=1, trajectory__kind="file",
                        trajectory__files=[str(MH04)])
    sim = simulate(cfg, 0)
    s, tr = sim.sensors[0], sim.truth[0]
    speed = np.linalg.norm(tr.v_IinG, axis=1)
    assert np.mean(speed < 0.02) > 0.2            # the scenario really has a still phase
    on = _run(s, tr, "indp", EstimatorOptions(max_slam=5))
    off = _run(s, tr, "indp", EstimatorOptions(max_slam=5, zupt=False))
    assert sum(o.zupt for o in on["out"]) > 20
    assert sum(o.zupt for o in off["out"]) == 0
    assert on["ate_p"] < off["ate_p"]
    assert on["nees_p"] < 6.0
