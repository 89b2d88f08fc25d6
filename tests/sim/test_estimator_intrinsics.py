"""Online camera intrinsics on a seeded simulator run (room, 20 s, seed 0, 3 agents).

The estimator starts with fx +3 px, cx -3 px and k1 +0.01 wrong (EuRoC-like camera);
with calib_intrinsics the errors shrink, the 8-dof intrinsics error is consistent with
its covariance and the trajectory is far better than running on the wrong calibration.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh
from zenvio.agent.variants import make_estimator
from zenvio.geometry.camera import intrinsics_vector
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

D0 = np.array([3.0, 0.0, -3.0, 0.0, 0.01, 0.0, 0.0, 0.0])   # injected zeta_wrong - zeta_true


def _run(sensors, truth, opts):
    est = make_estimator("indp-slam", sensors.calibration, sensors.initial, opts)
    imu = sensors.imu
    j = 0
    e2, n_p, n_o = [], [], []
    for fr in sensors.frames:
        k = int(np.searchsorted(imu.t, fr.t, side="right"))
        est.feed_imu_batch(imu.t[j:k], imu.gyro[j:k], imu.accel[j:k])
        j = k
        est.feed_frame(fr)
        t, q, p, cov = est.pose()
        i = int(np.argmin(np.abs(truth.t - t)))
        eth = (Rotation.from_quat(truth.q_ItoG[i]) * Rotation.from_quat(q).inv()).as_rotvec()
        ep = truth.p_IinG[i] - p
        e2.append(ep @ ep)
        n_p.append(ep @ np.linalg.solve(cov[3:, 3:], ep))
        n_o.append(eth @ np.linalg.solve(cov[:3, :3], eth))
    return est, float(np.sqrt(np.mean(e2))), float(np.mean(n_p)), float(np.mean(n_o))


@pytest.fixture(scope="module")
def runs():
    sim = simulate(load_scenario("room", duration_s=20.0), 0)
    opts = EstimatorOptions(calib_intrinsics=True, sigma_intrinsic_focal_px=3.0,
                            sigma_intrinsic_center_px=3.0, sigma_intrinsic_radial=0.01)
    out = []
    for s, tr in zip(sim.sensors, sim.truth):
        cam = s.calibration.camera
        k = cam.distortion
        wrong = dataclasses.replace(cam, fx=cam.fx + D0[0], cx=cam.cx + D0[2],
                                    distortion=(k[0] + D0[4], k[1], k[2], k[3]))
        s_wrong = dataclasses.replace(s, calibration=dataclasses.replace(s.calibration,
                                                                         camera=wrong))
        est, ate, nees_p, nees_o = _run(s_wrong, tr, opts)
        _, ate_off, _, _ = _run(s_wrong, tr, EstimatorOptions())
        out.append(dict(true=intrinsics_vector(cam), est=est, ate=ate, ate_off=ate_off,
                        nees_p=nees_p, nees_o=nees_o))
    return out


def test_wrong_intrinsics_converge(runs):
    for r in runs:
        e = r["true"] - intrinsics_vector(r["est"].st.camera)
        assert abs(e[0]) < 0.5 * D0[0], e          # fx
        assert abs(e[2]) < 0.5 * abs(D0[2]), e     # cx
        assert abs(e[4]) < 0.4 * D0[4], e          # k1
        assert abs(e[1]) < 1.5 and abs(e[3]) < 1.5, e   # fy, cy stay near truth


def test_intrinsics_covariance_is_consistent(runs):
    # Sum of the 3 agents' 8-dof NEES ~ chi2(24); reject only its 99.9 % tail.
    total = 0.0
    for r in runs:
        st = r["est"].st
        e = r["true"] - intrinsics_vector(st.camera)
        i = st.intr_var.idx
        total += e @ np.linalg.solve(sh.marginal(st, np.arange(i, i + 8)), e)
    assert total < chi2.ppf(0.999, 24), total
    assert np.mean([r["nees_p"] for r in runs]) < 6.0
    assert np.mean([r["nees_o"] for r in runs]) < 6.0


def test_online_intrinsics_recover_accuracy(runs):
    ate = np.mean([r["ate"] for r in runs])
    ate_off = np.mean([r["ate_off"] for r in runs])
    assert ate < 0.6 * ate_off, (ate, ate_off)
