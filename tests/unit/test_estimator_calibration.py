"""Online calibration (off by default): extrinsics and camera-IMU time offset converge."""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from tests.unit.test_estimator_world import make_world, nees, run
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh


def test_online_extrinsics_reduce_a_wrong_calibration():
    # Extrinsics need rotational excitation: a brisk version of the test trajectory.
    w = make_world(duration=25.0, seed=11, speed=3.0)
    true = w.sensors.calibration
    dR = Rotation.from_rotvec([0.004, -0.006, 0.003]).as_matrix()
    wrong = dataclasses.replace(true, R_CtoI=dR @ true.R_CtoI, p_CinI=true.p_CinI + [0.015, -0.01, 0.01])
    w.sensors.calibration = wrong
    opts = EstimatorOptions(calib_extrinsics=True, sigma_extrinsic_rot_rad=0.01,
                            sigma_extrinsic_pos_m=0.02)
    _, _, est = run(w, "indp-slam", opts)
    rot_err0 = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec())
    rot_err = np.linalg.norm(Rotation.from_matrix(est.st.R_CtoI @ true.R_CtoI.T).as_rotvec())
    pos_err0 = np.linalg.norm(wrong.p_CinI - true.p_CinI)
    pos_err = np.linalg.norm(est.st.p_CinI - true.p_CinI)
    assert rot_err < 0.25 * rot_err0
    assert pos_err < 0.75 * pos_err0
    i = est.st.extr_var.idx
    e = np.concatenate([Rotation.from_matrix(true.R_CtoI @ est.st.R_CtoI.T).as_rotvec(),
                        true.p_CinI - est.st.p_CinI])
    assert e @ np.linalg.solve(sh.covariance(est.st)[i:i + 6, i:i + 6], e) < 25.0   # chi2(6) far tail
    # Off by default: the calibration is then left untouched.
    _, _, est2 = run(w, "indp")
    assert np.array_equal(est2.st.R_CtoI, wrong.R_CtoI)


def test_online_time_offset_converges():
    td = 0.008
    w = make_world(duration=20.0, seed=12, time_offset=td)
    opts = EstimatorOptions(calib_time_offset=True, sigma_time_offset_s=0.01)
    _, poses, est = run(w, "indp-slam", opts)
    assert abs(est.st.time_offset - td) < 0.0015
    j = est.st.td_var.idx
    assert np.sqrt(sh.covariance(est.st)[j, j]) < 0.3 * opts.sigma_time_offset_s
    assert nees(w, poses)[0] < 6.0
