"""The synthetic IMU is the exact derivative of the camera/truth motion, and its noise
matches the configured densities."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation

from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _integrate(imu_t, gyro, accel, q0, p0, v0, gravity, t_eval):
    """Integrate IMU (cubic interpolation of the samples) with solve_ivp (DOP853)."""
    g_sp = make_interp_spline(imu_t, gyro, k=3, axis=0)
    a_sp = make_interp_spline(imu_t, accel, k=3, axis=0)
    g_G = np.array([0.0, 0.0, -gravity])

    def rhs(t, y):
        R = y[:9].reshape(3, 3)
        v = y[9:12]
        dR = R @ _skew(g_sp(t))
        dv = R @ a_sp(t) + g_G
        return np.concatenate([dR.ravel(), dv, v])

    y0 = np.concatenate([Rotation.from_quat(q0).as_matrix().ravel(), v0, p0])
    sol = solve_ivp(rhs, (imu_t[0], t_eval[-1]), y0, method="DOP853", t_eval=t_eval,
                    rtol=1e-11, atol=1e-11)
    assert sol.success
    return sol.y[12:15].T, sol.y[:9].T.reshape(-1, 3, 3)


@pytest.mark.parametrize("frames, duration", [("shared", 60.0), ("own", 20.0)])
def test_noise_free_imu_integrates_to_truth_60s(frames, duration):
    cfg = load_scenario("ar_table", duration_s=duration, frames=frames,
                        agents={"count": 1}, imu={"noise": False})
    res = simulate(cfg, seed=3)
    s, tr = res.sensors[0], res.truth[0]
    assert s.imu.t[0] == pytest.approx(0.0) and tr.t[0] == s.imu.t[0]
    t_eval = np.unique([s.frames[j].t for j in range(0, len(s.frames), 50)] + [s.frames[-1].t])
    p, R = _integrate(s.imu.t, s.imu.gyro, s.imu.accel, s.initial.q_ItoG, s.initial.p_IinG,
                      s.initial.v_IinG, s.calibration.gravity_mps2, t_eval)
    idx = np.searchsorted(tr.t, t_eval)
    err = np.linalg.norm(p - tr.p_IinG[idx], axis=1)
    assert t_eval[-1] == pytest.approx(duration)
    assert err.max() < 0.01, f"position drift {err.max():.4f} m after 60 s"
    R_true = Rotation.from_quat(tr.q_ItoG[idx]).as_matrix()
    ang = Rotation.from_matrix(np.einsum("nji,njk->nik", R_true, R)).magnitude()
    assert np.rad2deg(ang.max()) < 0.01
    # The path is a real handheld motion, not a trivial one.
    assert np.sum(np.linalg.norm(np.diff(tr.p_IinG, axis=0), axis=1)) > 0.3 * duration


def test_imu_noise_matches_densities():
    cfg = load_scenario("ar_table", duration_s=60.0, agents={"count": 1})
    res = simulate(cfg, seed=5)
    cfg_nf = load_scenario("ar_table", duration_s=60.0, agents={"count": 1}, imu={"noise": False})
    clean = simulate(cfg_nf, seed=5)
    s, tr = res.sensors[0], res.truth[0]
    rate = s.calibration.imu_rate_hz
    n = s.calibration.imu_noise
    white_g = s.imu.gyro - clean.sensors[0].imu.gyro - tr.bg
    white_a = s.imu.accel - clean.sensors[0].imu.accel - tr.ba
    N = white_g.size
    for white, dens in ((white_g, n.gyro_white), (white_a, n.accel_white)):
        sd = dens * np.sqrt(rate)
        # Std of a sample std estimate ~ sd / sqrt(2 N): allow 5 of those.
        assert abs(white.std() - sd) < 5 * sd / np.sqrt(2 * N)
        assert abs(white.mean()) < 5 * sd / np.sqrt(N)
    dt = 1.0 / rate
    for b, dens in ((tr.bg, n.gyro_walk), (tr.ba, n.accel_walk)):
        steps = np.diff(b, axis=0)
        sd = dens * np.sqrt(dt)
        assert abs(steps.std() - sd) < 5 * sd / np.sqrt(2 * steps.size)
