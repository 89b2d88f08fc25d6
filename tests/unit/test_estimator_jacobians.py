"""Finite-difference checks of every analytic Jacobian in agent/estimator."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.features import jacobians, predict, project_jacobian
from zenvio.agent.estimator.propagator import integrate
from zenvio.agent.estimator.state import augment_clone_inplace, make_state
from zenvio.geometry.camera import distort, distort_jacobian, undistort
from zenvio.geometry.so3 import exp_so3, gamma2_so3, jl_so3, log_so3, prefix_product, rot_to_quat
from zenvio.sensors import CameraModel, ImuNoise

GRAV = np.array([0.0, 0.0, -9.81])


def _boxminus(x1, x0):
    """15-dof error x1 (-) x0 in [dth (global), dp, dv, dbg, dba]."""
    R1, p1, v1, bg1, ba1 = x1
    R0, p0, v0, bg0, ba0 = x0
    return np.concatenate([log_so3(R1 @ R0.T), p1 - p0, v1 - v0, bg1 - bg0, ba1 - ba0])


def _boxplus(x, d):
    R, p, v, bg, ba = x
    return (exp_so3(d[:3]) @ R, p + d[3:6], v + d[6:9], bg + d[9:12], ba + d[12:15])


def _segment(rng, n=40, dt=1 / 400):
    t = np.arange(n) * dt
    gyro = np.stack([0.8 * np.sin(3 * t), 0.5 * np.cos(2 * t), 1.2 + 0.3 * t], 1) + rng.normal(0, 0.01, (n, 3))
    accel = np.stack([1.0 + np.sin(4 * t), 0.5 * np.cos(t), 9.5 + 0.2 * t], 1)
    return np.full(n, dt), gyro, accel


def test_so3_closed_forms_match_quadrature():
    """J_l and Gamma_2 equal their defining integrals; Exp agrees with scipy."""
    phi = np.array([0.3, -0.7, 0.4])
    s = (np.arange(4000) + 0.5) / 4000
    E = exp_so3(s[:, None] * phi)
    assert np.allclose(jl_so3(phi), E.mean(0), atol=1e-6)
    assert np.allclose(gamma2_so3(phi), ((1 - s)[:, None, None] * E).mean(0), atol=1e-6)
    assert np.allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    small = np.array([1e-9, 2e-9, -1e-9])
    assert np.allclose(jl_so3(small), np.eye(3), atol=1e-8)

    for rv in np.random.default_rng(7).normal(0, 1.5, (200, 3)):
        q_ref = Rotation.from_rotvec(rv).as_quat()
        q_ref = q_ref if q_ref[3] >= 0 else -q_ref
        assert np.allclose(rot_to_quat(Rotation.from_rotvec(rv).as_matrix()), q_ref, atol=1e-12)
    M = exp_so3(np.random.default_rng(1).normal(0, 0.3, (13, 3)))
    C = prefix_product(M)
    ref = np.eye(3)
    for k in range(13):
        ref = ref @ M[k]
        assert np.allclose(C[k], ref, atol=1e-12)


def test_propagation_phi_matches_finite_difference():
    """The composed 15x15 Phi of a 0.1 s interval equals the numerical Jacobian."""
    rng = np.random.default_rng(0)
    dt, gyro, accel = _segment(rng)
    x0 = (Rotation.from_rotvec([0.2, -0.1, 0.9]).as_matrix(), np.array([1.0, 2, 0.5]),
          np.array([0.5, -0.3, 0.2]), np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.05, -0.1]))

    def f(x):
        R, p, v, _, _ = integrate(*x, dt, gyro, accel, GRAV, None, want_cov=False)
        return (R, p, v, x[3], x[4])

    _, _, _, Phi, _ = integrate(*x0, dt, gyro, accel, GRAV, ImuNoise())
    y0 = f(x0)
    num = np.zeros((15, 15))
    eps = 1e-6
    for i in range(15):
        d = np.zeros(15)
        d[i] = eps
        num[:, i] = (_boxminus(f(_boxplus(x0, d)), y0) - _boxminus(f(_boxplus(x0, -d)), y0)) / (2 * eps)
    # Bias columns use the leading-order terms of the per-step bias Jacobians.
    assert np.allclose(Phi[:, :9], num[:, :9], atol=1e-6)
    assert np.allclose(Phi[:, 9:], num[:, 9:], atol=2e-5, rtol=1e-3)


def test_propagation_batched_q_matches_sequential_recursion():
    """Batched Phi/Q equal the per-step recursion P <- Phi P Phi^T + Q (eq 9)."""
    rng = np.random.default_rng(3)
    dt, gyro, accel = _segment(rng, n=30)
    x = (Rotation.from_rotvec([0.1, 0.2, -0.4]).as_matrix(), np.zeros(3), np.array([1.0, 0, 0]),
         np.array([0.003, 0.0, -0.002]), np.array([0.02, 0.01, 0.0]))
    A = rng.normal(size=(15, 15))
    P0 = A @ A.T * 1e-3
    noise = ImuNoise()
    _, _, _, Phi, Q = integrate(*x, dt, gyro, accel, GRAV, noise)
    P_batch = Phi @ P0 @ Phi.T + Q
    P = P0.copy()
    cur = x
    for k in range(len(dt)):
        R, p, v, F, Qk = integrate(*cur, dt[k:k + 1], gyro[k:k + 1], accel[k:k + 1], GRAV, noise)
        P = F @ P @ F.T + Qk
        cur = (R, p, v, cur[3], cur[4])
    assert np.allclose(P_batch, P, atol=1e-9, rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(Q) > -1e-15)


def test_projection_and_feature_jacobians():
    rng = np.random.default_rng(2)
    M = 5
    R = Rotation.from_rotvec(rng.normal(0, 0.3, (M, 3))).as_matrix()
    p = rng.normal(0, 0.5, (M, 3))
    R_CtoI = Rotation.from_rotvec([1.2, -1.1, 1.3]).as_matrix()
    p_CinI = np.array([0.05, -0.02, 0.01])
    # A point in front of every camera.
    pf = p[0] + R[0] @ (R_CtoI @ np.array([0.2, -0.1, 4.0]) + p_CinI)
    _, pc, _ = predict(R, p, pf, R_CtoI, p_CinI)
    assert np.all(pc[:, 2] > 0)
    H_th, H_p, H_f, H_phi, H_pc = jacobians(R, p, pf, R_CtoI, p_CinI)
    eps = 1e-6
    z0 = predict(R, p, pf, R_CtoI, p_CinI)[2]
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        zt = predict(exp_so3(e) @ R, p, pf, R_CtoI, p_CinI)[2]
        zm = predict(exp_so3(-e) @ R, p, pf, R_CtoI, p_CinI)[2]
        assert np.allclose((zt - zm) / (2 * eps), H_th[:, :, i], atol=1e-6)
        zt = predict(R, p + e, pf, R_CtoI, p_CinI)[2]
        zm = predict(R, p - e, pf, R_CtoI, p_CinI)[2]
        assert np.allclose((zt - zm) / (2 * eps), H_p[:, :, i], atol=1e-6)
        zt = predict(R, p, pf + e, R_CtoI, p_CinI)[2]
        zm = predict(R, p, pf - e, R_CtoI, p_CinI)[2]
        assert np.allclose((zt - zm) / (2 * eps), H_f[:, :, i], atol=1e-6)
        zt = predict(R, p, pf, exp_so3(e) @ R_CtoI, p_CinI)[2]
        zm = predict(R, p, pf, exp_so3(-e) @ R_CtoI, p_CinI)[2]
        assert np.allclose((zt - zm) / (2 * eps), H_phi[:, :, i], atol=1e-6)
        zt = predict(R, p, pf, R_CtoI, p_CinI + e)[2]
        zm = predict(R, p, pf, R_CtoI, p_CinI - e)[2]
        assert np.allclose((zt - zm) / (2 * eps), H_pc[:, :, i], atol=1e-6)
    assert np.allclose(z0[:, 0], pc[:, 0] / pc[:, 2])
    Hp = project_jacobian(pc)
    assert Hp.shape == (M, 2, 3)


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0),
                                  (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)])
def test_distortion_jacobian_and_undistort_roundtrip(dist):
    cam = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375, dist)
    rng = np.random.default_rng(4)
    xn = rng.uniform([-0.75, -0.5], [0.75, 0.5], (200, 2))
    J = distort_jacobian(cam, xn)
    eps = 1e-7
    num = np.stack([(distort(cam, xn + [eps, 0]) - distort(cam, xn - [eps, 0])) / (2 * eps),
                    (distort(cam, xn + [0, eps]) - distort(cam, xn - [0, eps])) / (2 * eps)], axis=2)
    assert np.allclose(J, num, rtol=1e-5, atol=1e-4)
    # cv2.undistortPoints (tight criteria) inverts the model to far below a pixel.
    back = undistort(cam, distort(cam, xn))
    assert np.abs(back - xn).max() * cam.fx < 1e-6


def test_time_offset_clone_jacobian():
    """d(clone pose)/d t_d = [R_ItoG (w - bg), v] (global rotation error), numerically."""

    R0 = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    v0 = np.array([0.4, -0.1, 0.2])
    bg = np.array([0.01, 0.0, -0.02])
    gyro = np.array([[0.5, -0.3, 0.8]])
    accel = np.array([[0.2, 0.1, 9.9]])
    d = 1e-5
    R1, p1, v1, _, _ = integrate(R0, np.zeros(3), v0, bg, np.zeros(3), np.array([d]), gyro, accel,
                                 GRAV, None, want_cov=False)
    num = np.concatenate([log_so3(R1 @ R0.T), p1]) / d
    st = make_state(0.0, R0, np.zeros(3), v0, bg, np.zeros(3), np.eye(15) * 1e-4, np.eye(3),
                    np.zeros(3), 0.0, calib_time_offset=True, sig_td=0.01)
    omega_G = R0 @ (gyro[0] - bg)
    c = augment_clone_inplace(st, 0.0, omega_G)
    J = sh.covariance(st)[c.var.idx:c.var.idx + 6, st.td_var.idx] / sh.covariance(st)[st.td_var.idx, st.td_var.idx]
    assert np.allclose(J, num, atol=1e-4)
