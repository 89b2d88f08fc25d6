"""IMU preintegration: exactness on zero-order-hold motion and FD checks of Jacobians."""
from __future__ import annotations

import numpy as np

from zenvio.geometry.so3 import exp_so3
from zenvio.hub.solver.imu_preint import imu_residual, preintegrate
from zenvio.sensors import ImuNoise

G = 9.81


def _zoh_motion(rng, n=201, h=0.005):
    """Random IMU samples and the states they produce under exact ZOH integration."""
    t = np.arange(n) * h
    gyro = rng.normal(scale=0.5, size=(n, 3))
    accel = rng.normal(scale=1.0, size=(n, 3)) + [0, 0, G]
    bg = rng.normal(scale=0.01, size=3)
    ba = rng.normal(scale=0.05, size=3)
    g = np.array([0, 0, -G])
    R = [exp_so3(rng.normal(size=3))]
    v = [rng.normal(size=3)]
    p = [rng.normal(size=3)]
    for k in range(n - 1):
        a_w = R[-1] @ (accel[k] - ba) + g
        p.append(p[-1] + v[-1] * h + 0.5 * a_w * h * h)
        v.append(v[-1] + a_w * h)
        R.append(R[-1] @ exp_so3((gyro[k] - bg) * h))
    return t, gyro, accel, bg, ba, np.array(R), np.array(p), np.array(v)


def test_preintegration_is_exact_for_zoh_motion():
    rng = np.random.default_rng(0)
    t, gyro, accel, bg, ba, R, p, v = _zoh_motion(rng)
    kf = np.array([0, 60, 140, 200])
    pre = preintegrate(t, gyro, accel, t[kf], np.tile(bg, (3, 1)), np.tile(ba, (3, 1)), ImuNoise(),
                       midpoint=False)
    i, j = kf[:-1], kf[1:]
    r, _, _ = imu_residual(pre, R[i], p[i], v[i], np.tile(bg, (3, 1)), np.tile(ba, (3, 1)),
                           R[j], p[j], v[j], np.tile(bg, (3, 1)), np.tile(ba, (3, 1)), G)
    assert np.abs(r).max() < 1e-9
    # covariance is SPD and grows with the interval
    assert np.all(np.linalg.eigvalsh(pre.cov) > 0)
    assert np.trace(pre.cov[1]) > np.trace(pre.cov[0])


def _state_plus(x, d):
    R, p, v, bg, ba = x
    return (exp_so3(d[0:3]) @ R, p + d[3:6], v + d[6:9], bg + d[9:12], ba + d[12:15])


def test_imu_residual_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    t, gyro, accel, bg, ba, R, p, v = _zoh_motion(rng, n=81)
    pre = preintegrate(t, gyro, accel, t[[0, 80]], bg[None], ba[None], ImuNoise())
    # a linearization point away from the truth, with bias offsets from bg_lin
    xi = (exp_so3(rng.normal(scale=0.1, size=3)) @ R[0], p[0] + 0.1, v[0] - 0.2,
          bg + 0.02, ba - 0.03)
    xj = (exp_so3(rng.normal(scale=0.1, size=3)) @ R[80], p[80] - 0.3, v[80] + 0.1,
          bg - 0.01, ba + 0.02)

    def res(a, b):
        return imu_residual(pre, *(e[None] for e in a), *(e[None] for e in b), G)[0][0]

    _, Ji, Jj = imu_residual(pre, *(e[None] for e in xi), *(e[None] for e in xj), G)
    eps = 1e-6
    for which, J in ((0, Ji[0]), (1, Jj[0])):
        num = np.zeros((15, 15))
        for k in range(15):
            d = np.zeros(15)
            d[k] = eps
            if which == 0:
                num[:, k] = (res(_state_plus(xi, d), xj) - res(_state_plus(xi, -d), xj)) / (2 * eps)
            else:
                num[:, k] = (res(xi, _state_plus(xj, d)) - res(xi, _state_plus(xj, -d))) / (2 * eps)
        np.testing.assert_allclose(J, num, atol=1e-6, rtol=1e-5)
