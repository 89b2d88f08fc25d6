"""The visual-inertial initialization in motion (agent/estimator/dynamic_init.py) on
synthetic windows: an analytic trajectory, its exact IMU and its bearings."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from zenvio.agent.estimator import Estimator, EstimatorOptions
from zenvio.agent.estimator.dynamic_init import (
    DynamicInitConfig,
    dynamic_initialize,
    preintegrate,
    solve_constrained_gravity,
)
from zenvio.geometry.so3 import exp_so3, log_so3
from zenvio.sensors import Calibration, CameraFrame, CameraModel

G = 9.81
R_CtoI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # camera looks along I's x
P_CinI = np.array([0.02, -0.01, 0.03])
SIGMA_N = 1.0 / 450.0                                                        # 1 px at f = 450 px


def motion(kind: str):
    """(R(t) (3,3) R_ItoW, p(t), v(t), a(t), w_body (3,)) for 'moving', 'static', 'rotation'."""
    R0 = exp_so3(np.array([0.15, -0.1, 0.4]))
    w = {"moving": np.array([0.1, -0.25, 0.15]), "static": np.zeros(3),
         "rotation": np.array([0.3, -0.5, 0.4])}[kind]
    amp = np.array([0.35, 0.25, 0.12]) if kind == "moving" else np.zeros(3)
    om = np.array([1.3, 1.7, 2.1])
    v_lin = np.array([0.4, 0.2, 0.0]) if kind == "moving" else np.zeros(3)

    def R(t):
        return R0 @ exp_so3(w * t)

    def p(t):
        return v_lin * t + amp * np.sin(om * t)

    def v(t):
        return v_lin + amp * om * np.cos(om * t)

    def a(t):
        return -amp * om ** 2 * np.sin(om * t)

    return R, p, v, a, w


def window(kind: str, duration=1.5, rate=400.0, fps=10.0, pixel_noise=0.0, imu_noise=False, bg=None, seed=0,
           outliers=0.0):
    """Frames [(t, ids, xn)], IMU (t, gyro, accel) and the truth at the first and last frame."""
    rng = np.random.default_rng(seed)
    R, p, v, a, w = motion(kind)
    bg = np.zeros(3) if bg is None else np.asarray(bg)
    t_imu = np.arange(int(round(duration * rate)) + 1) / rate
    g_w = np.array([0.0, 0.0, -G])
    gyro = np.tile(w + bg, (len(t_imu), 1))
    accel = np.array([R(t).T @ (a(t) - g_w) for t in t_imu])
    if imu_noise:
        gyro = gyro + rng.normal(0, 1.7e-4 * np.sqrt(rate), gyro.shape)
        accel = accel + rng.normal(0, 2e-3 * np.sqrt(rate), accel.shape)
    # landmarks in front of the first camera, 2-5 m away
    Rc0 = R(0.0) @ R_CtoI
    pc0 = p(0.0) + R(0.0) @ P_CinI
    n = 60
    d = np.column_stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n), np.ones(n)])
    lm = pc0 + (d * rng.uniform(2.0, 5.0, n)[:, None]) @ Rc0.T
    frames = []
    for t in np.arange(0.0, duration + 1e-9, 1.0 / fps):
        Rc = R(t) @ R_CtoI
        pc = p(t) + R(t) @ P_CinI
        x = (lm - pc) @ Rc                                   # R_CtoW^T (lm - pc)
        xn = x[:, :2] / x[:, 2:3] + rng.normal(0, pixel_noise * SIGMA_N, (n, 2))
        bad = rng.random(n) < outliers
        xn[bad] = rng.uniform(-0.6, 0.6, (int(bad.sum()), 2))
        frames.append((float(t), np.arange(n), xn))
    truth = {"R0": R(0.0), "v0": v(0.0), "R1": R(frames[-1][0]), "v1": v(frames[-1][0]), "bg": bg}
    return frames, (t_imu, gyro, accel), truth


def _run(frames, imu, cfg=None, **kw):
    t, g, a = imu
    return dynamic_initialize(frames, t, g, a, R_CtoI, P_CinI, G, SIGMA_N, cfg, **kw)


def _errors(out, truth):
    """(tilt error deg, velocity error m/s in the body) of an accepted result."""
    up_true = truth["R1"].T @ np.array([0, 0, 1.0])
    up_est = out.R_ItoG.T @ np.array([0, 0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1)))
    dv = out.R_ItoG.T @ out.v_IinG - truth["R1"].T @ truth["v1"]
    return tilt, float(np.linalg.norm(dv))


def test_constrained_gravity_solve_keeps_the_norm_and_minimizes():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(8, 3))
    S = A.T @ A
    s = rng.normal(size=3) * 5
    g = solve_constrained_gravity(S, s, G)
    assert abs(np.linalg.norm(g) - G) < 1e-9
    cost = lambda x: x @ S @ x - 2 * s @ x  # noqa: E731
    for _ in range(200):  # no point of the sphere does better
        u = rng.normal(size=3)
        assert cost(g) <= cost(G * u / np.linalg.norm(u)) + 1e-9


def test_preintegration_matches_the_analytic_rotation():
    frames, (t, gyro, accel), truth = window("moving")
    times = np.array([f[0] for f in frames])
    dR, alpha, beta = preintegrate(t, gyro, accel, times, np.zeros(3), np.zeros(3))
    R, *_ = motion("moving")
    for k, tk in enumerate(times):
        assert np.linalg.norm(log_so3((R(0.0).T @ R(tk)).T @ dR[k])) < 1e-9


def test_linear_solve_recovers_gravity_and_velocity_without_noise():
    frames, imu, truth = window("moving")
    out = _run(frames, imu)
    assert out.ok, out.reason
    g_true = truth["R0"].T @ np.array([0.0, 0.0, -G])        # gravity in I0
    v_true = truth["R0"].T @ truth["v0"]
    # the closed form alone (before any refinement)
    assert np.linalg.norm(out.info["g_I0_linear"] - g_true) < 2e-3 * G
    assert np.linalg.norm(out.info["v0_I0_linear"] - v_true) < 2e-3
    assert abs(out.info["gravity_error"]) < 1e-3
    tilt, dv = _errors(out, truth)
    assert tilt < 0.01 and dv < 1e-3
    assert out.info["rms"] < 0.01
    # gravity-aligned with the yaw-0 rule, position and yaw tight
    assert np.allclose(out.R_ItoG @ (truth["R1"].T @ [0, 0, 1.0]), [0, 0, 1], atol=2e-4)
    assert np.all(np.linalg.eigvalsh(out.cov15) > 0) and out.cov15[3, 3] < 1e-10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_window_within_tolerance_and_its_covariance(seed):
    """1 px bearings, Table-I IMU noise, a gyro bias and 3 % outliers: gravity within 1 deg,
    velocity within 0.1 m/s, the bias within 5 mrad/s, and the errors within 4 sigma."""
    bg = np.array([0.004, -0.003, 0.002])
    frames, imu, truth = window("moving", pixel_noise=1.0, imu_noise=True, bg=bg, seed=seed, outliers=0.03)
    out = _run(frames, imu)
    assert out.ok, out.reason
    tilt, dv = _errors(out, truth)
    assert tilt < 1.0 and dv < 0.1
    assert np.linalg.norm(out.bg - bg) < 5e-3
    assert out.info["rms"] < 1.3
    sig_tilt = np.degrees(np.sqrt(max(out.cov15[0, 0], out.cov15[1, 1])))
    assert tilt < 4 * sig_tilt * np.sqrt(2)


@pytest.mark.parametrize("kind", ["static", "rotation"])
def test_static_or_pure_rotation_window_is_rejected(kind, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "P_CinI", np.zeros(3))   # rotation about the camera centre
    frames, imu, _ = window(kind, pixel_noise=1.0, imu_noise=True)
    out = _run(frames, imu)
    assert not out.ok and out.as_tuple() is None
    assert "parallax" in out.reason


def test_too_few_tracks_and_frames_are_rejected():
    frames, imu, _ = window("moving")
    few = [(t, ids[:10], xn[:10]) for t, ids, xn in frames]
    out = _run(few, imu)
    assert not out.ok and "too few tracks" in out.reason
    out = _run(frames[:3], imu)
    assert not out.ok and "too few frames" in out.reason


def test_a_loose_covariance_gate_rejects():
    """Hold the same window to an impossible tilt sigma: the gate, not the solve, rejects."""
    frames, imu, _ = window("moving", pixel_noise=1.0)
    out = _run(frames, imu, DynamicInitConfig(max_sigma_tilt_deg=1e-3))
    assert not out.ok and "tilt sigma" in out.reason


def _calibration():
    cam = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)
    return Calibration(camera=cam, R_CtoI=R_CtoI, p_CinI=P_CinI, pixel_sigma=1.0, gravity_mps2=G)


def test_estimator_auto_mode_initializes_in_motion():
    """init_mode 'auto' with no InitialState: not still (static refuses), so the window of
    frames becomes a dynamic initialization at the frame it fills."""
    frames, (t, gyro, accel), truth = window("moving", duration=2.0, pixel_noise=1.0)
    calib = _calibration()
    est = Estimator(calib, None, EstimatorOptions(init_mode="auto", dynamic_window_s=1.5))
    cam = calib.camera
    methods, fed = [], -1.0
    for tf, ids, xn in frames:
        sel = (t > fed) & (t <= tf + 1e-12)
        est.feed_imu_batch(t[sel], gyro[sel], accel[sel])
        fed = tf
        uv = np.column_stack([xn[:, 0] * cam.fx + cam.cx, xn[:, 1] * cam.fy + cam.cy])
        res = est.feed_frame(CameraFrame(tf, ids, uv, np.zeros((len(ids), 32), np.uint8)))
        methods.append(res.init_method)
        if res.initialized:
            break
    assert methods[-1] == "dynamic" and 1.3 <= est.st.t <= 1.6
    assert est.init_attempts >= 1 and est.last_init_reason == ""
