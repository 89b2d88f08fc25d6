"""A tiny self-contained synthetic world for the estimator tests (no sim/ dependency).

Smooth analytic trajectory inside a textured box room; IMU synthesized from the exact
derivatives (+ Table I noise and bias walks); a pinhole camera with optional radtan
distortion observes wall landmarks with 1 px noise and persistent track ids.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.agent.estimator.propagator import imu_segment, integrate
from zenvio.agent.variants import make_estimator
from zenvio.geometry.camera import distort
from zenvio.sensors import AgentSensors, Calibration, CameraFrame, CameraModel, ImuData, ImuNoise, InitialState

G = 9.81


@dataclass
class World:
    sensors: AgentSensors
    t: np.ndarray            # truth times (IMU grid)
    R_ItoG: np.ndarray       # (N,3,3)
    p: np.ndarray
    v: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    landmarks: np.ndarray

    def truth_at(self, tq: float):
        i = int(np.argmin(np.abs(self.t - tq)))
        return self.R_ItoG[i], self.p[i], self.v[i], self.bg[i], self.ba[i]


def _pose(t, speed):
    s = speed * t
    p = np.stack([2.0 * np.sin(0.35 * s), 1.5 * np.sin(0.5 * s + 0.3), 1.2 + 0.3 * np.sin(0.8 * s)], -1)
    rv = np.stack([0.15 * np.sin(0.9 * s), 0.12 * np.cos(0.7 * s), 0.8 * np.sin(0.25 * s)], -1)
    return p, rv


def make_world(duration=20.0, seed=0, imu_rate=400.0, cam_rate=10.0, n_feats=40,
               distortion=(0.0, 0.0, 0.0, 0.0), noise=ImuNoise(), pixel_sigma=1.0,
               outlier_frac=0.0, blackout=None, speed=1.0, n_landmarks=1500,
               noisy=True, time_offset=0.0) -> World:
    rng = np.random.default_rng(seed)
    dt = 1.0 / imu_rate
    t = np.arange(0.0, duration + 1e-9, dt)
    p, rv = _pose(t, speed)
    R = Rotation.from_rotvec(rv).as_matrix()
    h = 1e-5
    pp, rp = _pose(t + h, speed)
    pm, rm = _pose(t - h, speed)
    v = (pp - pm) / (2 * h)
    acc = (pp - 2 * p + pm) / (h * h)
    Rp = Rotation.from_rotvec(rp)
    Rm = Rotation.from_rotvec(rm)
    w_body = (Rm.inv() * Rp).as_rotvec() / (2 * h)
    grav = np.array([0.0, 0.0, -G])
    a_body = np.einsum("nji,nj->ni", R, acc - grav)
    # Bias random walks.
    bg0 = rng.normal(0, 0.002, 3) if noisy else np.zeros(3)
    ba0 = rng.normal(0, 0.02, 3) if noisy else np.zeros(3)
    n = len(t)
    k = 1.0 if noisy else 0.0
    bg = bg0 + k * np.cumsum(rng.normal(0, noise.gyro_walk * np.sqrt(dt), (n, 3)), axis=0)
    ba = ba0 + k * np.cumsum(rng.normal(0, noise.accel_walk * np.sqrt(dt), (n, 3)), axis=0)
    gyro = w_body + bg + k * rng.normal(0, noise.gyro_white / np.sqrt(dt), (n, 3))
    accel = a_body + ba + k * rng.normal(0, noise.accel_white / np.sqrt(dt), (n, 3))

    # Room landmarks on the walls of [-7,7]^2 x [-1,5].
    L = []
    m = n_landmarks // 6
    for axis in range(3):
        for sgn in (-1, 1):
            q = rng.uniform(-1, 1, (m, 3)) * np.array([7, 7, 3]) + np.array([0, 0, 2])
            q[:, axis] = sgn * (7 if axis < 2 else 3) + (2 if axis == 2 else 0)
            L.append(q)
    L = np.concatenate(L)
    cam = CameraModel(640, 480, 400.0, 400.0, 320.0, 240.0, tuple(distortion))
    # Camera looks along the IMU x axis (z_C = x_I), small offset.
    R_CtoI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p_CinI = np.array([0.03, -0.01, 0.02])
    calib = Calibration(cam, R_CtoI, p_CinI, noise, pixel_sigma, imu_rate, cam_rate)

    step = int(round(imu_rate / cam_rate))
    frames = []
    active: dict[int, int] = {}          # landmark -> track id
    next_id = 0
    for i in range(step, n, step):
        tc = t[i]
        R_CtoG = R[i] @ R_CtoI
        p_CinG = p[i] + R[i] @ p_CinI
        pc = (L - p_CinG) @ R_CtoG
        ok = pc[:, 2] > 0.3
        xn = np.zeros((len(L), 2))
        xn[ok] = pc[ok, :2] / pc[ok, 2:3]
        uv = np.full((len(L), 2), -1.0)
        uv[ok] = distort(cam, xn[ok])
        vis = ok & (uv[:, 0] > 5) & (uv[:, 0] < cam.width - 5) & (uv[:, 1] > 5) & (uv[:, 1] < cam.height - 5)
        if blackout is not None and blackout[0] <= tc < blackout[1]:
            vis[:] = False
        vis_idx = set(np.flatnonzero(vis).tolist())
        active = {l: tid for l, tid in active.items() if l in vis_idx}
        # Random track loss (models the frontend) keeps tracks of varied length.
        active = {l: tid for l, tid in active.items() if rng.random() > 0.04}
        cand = [l for l in vis_idx if l not in active]
        rng.shuffle(cand)
        for l in cand[:max(n_feats - len(active), 0)]:
            active[l] = next_id
            next_id += 1
        ls = np.array(sorted(active), dtype=int)
        if len(ls):
            obs = uv[ls] + (rng.normal(0, pixel_sigma, (len(ls), 2)) if noisy else 0.0)
            if outlier_frac > 0:
                bad = rng.random(len(ls)) < outlier_frac
                obs[bad] += rng.uniform(-40, 40, (bad.sum(), 2))
            ids = np.array([active[l] for l in ls], dtype=np.int64)
        else:
            obs = np.zeros((0, 2))
            ids = np.zeros(0, dtype=np.int64)
        frames.append(CameraFrame(float(tc) - time_offset, ids, obs, np.zeros((len(ids), 32), np.uint8)))

    cov0 = np.diag([1e-4 ** 2] * 3 + [1e-3 ** 2] * 3 + [0.01 ** 2] * 3 + [0.002 ** 2] * 3
                   + [0.02 ** 2] * 3)
    q0 = Rotation.from_matrix(R[0]).as_quat()
    init = InitialState(0.0, q0, p[0].copy(), v[0].copy(), np.zeros(3), np.zeros(3), cov0)
    imu = ImuData(t, gyro, accel)
    sensors = AgentSensors(0, calib, init, imu, frames)
    return World(sensors, t, R, p, v, bg, ba, L)


def run(world: World, variant="indp", options=None, initial=None):
    """Run an estimator over the world; returns (results, est_poses list, estimator).

    IMU is fed up to each frame's time (as the brief's API contract says)."""

    s = world.sensors
    est = make_estimator(variant, s.calibration, initial or s.initial, options)
    imu = s.imu
    j = 0
    out, poses = [], []
    for fr in s.frames:
        k = int(np.searchsorted(imu.t, fr.t, side="right"))
        est.feed_imu_batch(imu.t[j:k], imu.gyro[j:k], imu.accel[j:k])
        j = k
        out.append(est.feed_frame(fr))
        if est.initialized:
            poses.append(est.pose())
    return out, poses, est


def errors(world: World, poses):
    """Per-pose (e_theta (3,) global, e_p (3,), cov) with e = truth (-) estimate."""
    res = []
    for t, q, p, cov in poses:
        Rt, pt, *_ = world.truth_at(t)
        Re = Rotation.from_quat(q).as_matrix()
        eth = Rotation.from_matrix(Rt @ Re.T).as_rotvec()
        res.append((eth, pt - p, cov))
    return res


def nees(world: World, poses):
    ep = []
    eo = []
    for eth, e_p, cov in errors(world, poses):
        eo.append(eth @ np.linalg.solve(cov[:3, :3], eth))
        ep.append(e_p @ np.linalg.solve(cov[3:, 3:], e_p))
    return float(np.mean(ep)), float(np.mean(eo))


def test_world_imu_integrates_to_truth():
    """Noise-free IMU through the propagator reproduces the analytic trajectory."""

    w = make_world(duration=3.0, noisy=False, n_landmarks=60)
    t, g, a = w.sensors.imu.t, w.sensors.imu.gyro, w.sensors.imu.accel
    dt, gm, am = imu_segment(t, g, a, 0.0, 3.0)
    R, p, v, _, _ = integrate(w.R_ItoG[0], w.p[0], w.v[0], np.zeros(3), np.zeros(3), dt, gm,
                              am, np.array([0, 0, -G]), None, want_cov=False)
    assert np.linalg.norm(p - w.p[-1]) < 2e-3
    assert np.linalg.norm(v - w.v[-1]) < 2e-3
    assert np.linalg.norm(Rotation.from_matrix(R @ w.R_ItoG[-1].T).as_rotvec()) < 1e-4
