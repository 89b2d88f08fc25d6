"""State/covariance owner: EKF update, cloning, marginalization, feature init, PSD."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.unit.test_estimator_world import make_world, run
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.static_init import static_initialize
from zenvio.agent.variants import ALL, make_estimator


def _state(rng, n_clones=3):
    A = rng.normal(size=(15, 15))
    st = sh.make_state(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                       A @ A.T * 1e-2 + np.eye(15) * 1e-3, np.eye(3), np.zeros(3), 0.0)
    for k in range(n_clones):
        sh.augment_clone_inplace(st, float(k))
        B = rng.normal(size=(15, 15)) * 0.1
        sh.propagate_covariance_inplace(st, np.eye(15) + B, np.eye(15) * 1e-3)
    return st


def test_ekf_update_matches_textbook_formula():
    rng = np.random.default_rng(0)
    st = _state(rng)
    order = [c.var for c in st.clones.values()][:2]
    cols = st.cols(order)
    H = rng.normal(size=(5, len(cols)))
    r = rng.normal(size=5) * 0.1
    P0 = sh.covariance(st).copy()
    Hf = np.zeros((5, st.n))
    Hf[:, cols] = H
    S = Hf @ P0 @ Hf.T + np.eye(5)
    K = P0 @ Hf.T @ np.linalg.inv(S)
    P_ref = P0 - K @ S @ K.T
    dx_ref = K @ r
    p_before = st.imu.p_IinG.copy()
    sh.ekf_update_inplace(st, order, H, r)
    assert np.allclose(sh.covariance(st), P_ref, atol=1e-10)
    assert np.allclose(st.imu.p_IinG - p_before, dx_ref[3:6], atol=1e-12)


def test_clone_marginalize_and_invertible_init():
    rng = np.random.default_rng(1)
    st = _state(rng, n_clones=2)
    n = st.n
    # The newest clone is an exact copy of the IMU pose: identical covariance blocks.
    c = sh.augment_clone_inplace(st, 5.0)
    i = c.var.idx
    assert np.allclose(sh.covariance(st)[i:i + 6, i:i + 6], sh.covariance(st)[:6, :6])
    assert np.allclose(sh.covariance(st)[i:i + 6, :n], sh.covariance(st)[:6, :n])
    # Invertible init: P_ff = Hf^-1 (Hx P Hx^T + I) Hf^-T, P_fx = -Hf^-1 Hx P.
    order = [c.var]
    Hx = rng.normal(size=(3, 6))
    Hf = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    P0 = sh.covariance(st).copy()
    var = sh.Var("slam", 3, key=7)
    sh.initialize_invertible_inplace(st, var, order, Hx, Hf, np.zeros(3))
    Hi = np.linalg.inv(Hf)
    cols = np.arange(i, i + 6)
    Pff = Hi @ (Hx @ P0[np.ix_(cols, cols)] @ Hx.T + np.eye(3)) @ Hi.T
    assert np.allclose(sh.covariance(st)[-3:, -3:], Pff)
    assert np.allclose(sh.covariance(st)[-3:, :-3], -Hi @ Hx @ P0[cols, :])
    # Marginalizing a clone removes exactly its rows/cols.
    first = next(iter(st.clones.values()))
    j = first.var.idx
    keep = np.r_[0:j, j + 6:st.n]
    P_before = sh.covariance(st).copy()
    sh.marginalize_inplace(st, first.var)
    assert np.allclose(sh.covariance(st), P_before[np.ix_(keep, keep)])
    assert var.idx == st.n - 3


def test_covariance_stays_symmetric_psd_through_a_run():
    w = make_world(duration=8.0, seed=5)

    s = w.sensors
    est = make_estimator("indp-slam", s.calibration, s.initial)
    j = 0
    worst = 0.0
    for fr in s.frames:
        k = int(np.searchsorted(s.imu.t, fr.t, side="right"))
        est.feed_imu_batch(s.imu.t[j:k], s.imu.gyro[j:k], s.imu.accel[j:k])
        j = k
        est.feed_frame(fr)
        P = sh.covariance(est.st)
        assert np.array_equal(P, P.T)
        ev = np.linalg.eigvalsh(P)
        worst = min(worst, ev[0] / ev[-1])
    assert worst > -1e-9
    assert len(est.st.slam) > 0


def test_pose_output_convention():
    """pose() gives q_ItoG (scipy xyzw) of the state's R_ItoG, cov over [dth, dp]."""
    w = make_world(duration=2.0, seed=1, n_landmarks=600)
    _, poses, est = run(w, "indp")
    t, q, p, cov = poses[-1]
    assert np.allclose(Rotation.from_quat(q).as_matrix(), est.st.imu.R_ItoG, atol=1e-12)
    assert np.allclose(cov, sh.covariance(est.st)[:6, :6])
    assert abs(t - w.sensors.frames[-1].t) < 1e-9
    # Position block grows, orientation block tiny: [dtheta, dp] ordering.
    assert cov.shape == (6, 6) and cov[3, 3] > cov[0, 0]


def test_options_and_variants_validation():
    with pytest.raises(ValueError, match=r"estimator\.num_clone: unknown key"):  # zenvio.config's format
        EstimatorOptions.from_dict({"num_clone": 4})
    with pytest.raises(ValueError, match="max_slam"):
        EstimatorOptions.from_dict({"max_slam": "five"})
    with pytest.raises(ValueError, match="init_mode"):
        EstimatorOptions.from_dict({"init_mode": "guess"})
    o = EstimatorOptions.from_dict({"max_slam": 3, "chi2_multiplier": 2})
    assert o.max_slam == 3 and o.chi2_multiplier == 2.0
    w = make_world(duration=0.5, n_landmarks=60)
    with pytest.raises(ValueError) as exc:
        make_estimator("indp-slamm", w.sensors.calibration, w.sensors.initial)
    for name in ALL:  # the error lists every variant, single-agent and cooperative
        assert name in str(exc.value)


def test_options_from_toml(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("[estimator]\nnum_clones = 8\nuse_fej = false\n")
    o = EstimatorOptions.from_toml(f)
    assert o.num_clones == 8 and o.use_fej is False
    f.write_text("[estimator]\nbogus = 1\n")
    with pytest.raises(ValueError, match="bogus"):
        EstimatorOptions.from_toml(f)


def test_static_initialization_recovers_tilt_and_gyro_bias():
    rng = np.random.default_rng(3)
    R_true = Rotation.from_euler("xyz", [0.1, -0.2, 0.0]).as_matrix()
    n = 800
    t = np.arange(n) / 400.0
    bg = np.array([0.002, -0.001, 0.003])
    accel = np.tile(R_true.T @ np.array([0, 0, 9.81]), (n, 1)) + rng.normal(0, 0.04, (n, 3))
    gyro = bg + rng.normal(0, 0.003, (n, 3))
    R, bg_est, ba_est, cov = static_initialize(t, gyro, accel, t[-1], 1.0, 0.05, 9.81)
    # Gravity direction (roll, pitch) recovered: R maps measured specific force to +z.
    assert np.allclose(R @ (R_true.T @ np.array([0, 0, 1.0])), [0, 0, 1], atol=2e-3)
    assert np.allclose(bg_est, bg, atol=5e-4)
    # A moving device is refused.
    gyro_moving = gyro + np.sin(t)[:, None] * 0.5
    assert static_initialize(t, gyro_moving, accel, t[-1], 1.0, 0.05, 9.81) is None
