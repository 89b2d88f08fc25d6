"""FEJ: the unobservable directions (global yaw, global position) gain no information."""
from __future__ import annotations

import numpy as np

from tests.unit.test_estimator_world import make_world
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.slam_init import feature_system
from zenvio.agent.estimator.updaters import Track
from zenvio.agent.variants import make_estimator
from zenvio.geometry.so3 import skew

GHAT = np.array([0.0, 0.0, 1.0])


def _imu_nullspace(p, v):
    """(15,4) yaw + position directions of the IMU state at (p, v), left/global error."""
    N = np.zeros((15, 4))
    N[0:3, 0] = GHAT
    N[3:6, 0] = skew(GHAT) @ p
    N[6:9, 0] = skew(GHAT) @ v
    N[3:6, 1:4] = np.eye(3)
    return N


def _info(est):
    imu = est.st.imu
    N = _imu_nullspace(imu.p_fej, imu.v_fej)
    return N.T @ np.linalg.solve(sh.covariance(est.st)[:15, :15], N)


def _run_info(use_fej: bool, seed=2, duration=12.0):
    w = make_world(duration=duration, seed=seed)
    s = w.sensors
    init = s.initial
    cov = init.covariance.copy()
    cov[2, 2] = 0.05 ** 2          # yaw prior: visibly uncertain
    cov[3:6, 3:6] = np.eye(3) * 0.3 ** 2
    init = type(init)(init.t, init.q_ItoG, init.p_IinG, init.v_IinG, init.bg, init.ba, cov)
    est = make_estimator("indp-slam", s.calibration, init, EstimatorOptions(use_fej=use_fej))
    info0 = _info(est)
    j = 0
    n_slam = 0
    for fr in s.frames:
        k = int(np.searchsorted(s.imu.t, fr.t, side="right"))
        est.feed_imu_batch(s.imu.t[j:k], s.imu.gyro[j:k], s.imu.accel[j:k])
        j = k
        r = est.feed_frame(fr)
        n_slam = max(n_slam, r.slam_in_state)
    return info0, _info(est), n_slam, est


def test_fej_adds_no_information_on_yaw_and_position():
    info0, info1, n_slam, _ = _run_info(True)
    assert n_slam > 0
    # Information matrix along N may only shrink (propagation noise), never grow.
    growth = np.linalg.eigvalsh(info1 - info0)
    assert growth.max() <= 1e-6 * np.abs(info0).max()
    # Without FEJ the filter gains spurious yaw/position information (the bug FEJ fixes).
    info0n, info1n, _, _ = _run_info(False)
    assert np.linalg.eigvalsh(info1n - info0n).max() > 10 * max(growth.max(), 1e-9)


def test_measurement_jacobians_annihilate_the_nullspace():
    """H_x N_x + H_f N_f = 0 for a feature system at the FEJ linearization points."""
    _, _, _, est = _run_info(True, duration=3.0)
    st = est.st
    clones = list(st.clones.values())
    rng = np.random.default_rng(0)
    pf = clones[-1].p_fej + rng.normal(0, 1, 3) + np.array([3.0, 0, 0])
    tr = Track([c.t for c in clones], [np.zeros(2)] * len(clones), [np.eye(2) * 400] * len(clones))
    order, H_x, H_f, r, _ = feature_system(st, tr, pf, pf, True)
    Nx = np.zeros((H_x.shape[1], 4))
    for m, c in enumerate(clones):
        Nx[6 * m:6 * m + 3, 0] = GHAT
        Nx[6 * m + 3:6 * m + 6, 0] = skew(GHAT) @ c.p_fej
        Nx[6 * m + 3:6 * m + 6, 1:] = np.eye(3)
    Nf = np.zeros((3, 4))
    Nf[:, 0] = skew(GHAT) @ pf
    Nf[:, 1:] = np.eye(3)
    resid = H_x @ Nx + H_f @ Nf
    assert np.abs(resid).max() < 1e-9 * np.abs(H_x).max()
