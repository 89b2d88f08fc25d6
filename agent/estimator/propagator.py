"""Batched IMU propagation between camera frames (CI-VIO eqs 8-11).

Mean: exact closed-form integration of the kinematics with piecewise-constant bias-
corrected rates over each IMU interval (mean of the two bounding samples):
    R_{k+1} = R_k Exp(w dt)
    v_{k+1} = v_k + g dt + R_k J_l(w dt) a dt
    p_{k+1} = p_k + v_k dt + 1/2 g dt^2 + R_k Gamma_2(w dt) a dt^2
State transition (left/global orientation error, order [dth, dp, dv, dbg, dba]) composed
over all steps of one frame interval with cumulative sums (no per-step Python loop).
Because the error is global, the theta columns of the composed Phi are closed form:
    dv/dth = -[v_N - v_0 - g T]x,  dp/dth = -[p_N - p_0 - v_0 T - 1/2 g T^2]x,
which with FEJ are evaluated at the first estimates (v_0, p_0 before the last update) so
the yaw/position nullspace propagates exactly.  Discrete noise Q (eq 11) sums the
per-step noise transported to the end of the interval.
"""
from __future__ import annotations

import numpy as np

from zenvio.geometry.so3 import _EPS, prefix_product, skew
from zenvio.sensors import ImuNoise


def exp_jl_gamma2(phi: np.ndarray):
    """zenvio.geometry.so3's exp_so3, jl_so3 and gamma2_so3 of phi (N,3) in one pass: the same
    expressions (so the same values), with the angle, its sine and cosine, [phi]x and
    [phi]x^2 formed once instead of once per function. Returns three (N,3,3)."""
    th2 = np.sum(phi * phi, axis=-1)
    th = np.sqrt(th2)
    small = th < _EPS
    ths = np.where(small, 1.0, th)
    sn, cs = np.sin(ths), np.cos(ths)
    a = np.where(small, 1.0 - th2 / 6.0, sn / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - cs) / (ths * ths))
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - sn) / (ths ** 3))
    d = np.where(small, 1.0 / 24.0 - th2 / 720.0, (th2 + 2.0 * cs - 2.0) / (2.0 * ths ** 4))
    K = skew(phi)
    KK = K @ K
    eye = np.broadcast_to(np.eye(3), K.shape)
    a, b, c, d = a[..., None, None], b[..., None, None], c[..., None, None], d[..., None, None]
    return eye + a * K + b * KK, eye + b * K + c * KK, 0.5 * eye + c * K + d * KK


def integrate(R0, p0, v0, bg, ba, dt, gyro, accel, gravity, noise: ImuNoise | None,
              p0_fej=None, v0_fej=None, want_cov=True):
    """Integrate N constant-rate steps.

    dt (N,), gyro/accel (N,3) measurements held over each step.  Returns
    (R_N, p_N, v_N, Phi (15,15), Q (15,15)); Phi/Q are None if not want_cov.
    gravity: (3,) gravity vector in G (e.g. [0, 0, -9.81]).
    """
    N = len(dt)
    g = np.asarray(gravity, float)
    if N == 0:
        return R0.copy(), p0.copy(), v0.copy(), np.eye(15), np.zeros((15, 15))
    w = gyro - bg                                  # (N,3) body rates
    a = accel - ba                                 # (N,3) body specific force
    phi = w * dt[:, None]
    E, Jl, G2 = exp_jl_gamma2(phi)                 # (N,3,3) each
    C = prefix_product(E)                          # R0^-1 R_{k+1}
    Rk = np.empty((N + 1, 3, 3))
    Rk[0] = R0
    Rk[1:] = R0 @ C
    Rj = Rk[:-1]                                   # rotation at the start of each step
    RJl = Rj @ Jl
    RG2 = Rj @ G2
    dv = (RJl @ a[:, :, None])[:, :, 0] * dt[:, None]                 # R_k J_l a dt
    dp = (RG2 @ a[:, :, None])[:, :, 0] * (dt * dt)[:, None]          # R_k G2 a dt^2
    t = np.concatenate(([0.0], np.cumsum(dt)))
    vk = np.empty((N + 1, 3))
    vk[0] = v0
    vk[1:] = v0 + g * t[1:, None] + np.cumsum(dv, axis=0)
    pk = np.empty((N + 1, 3))
    pk[0] = p0
    pk[1:] = p0 + np.cumsum(vk[:-1] * dt[:, None] + 0.5 * g * (dt * dt)[:, None] + dp, axis=0)
    R_N, p_N, v_N = Rk[-1], pk[-1], vk[-1]
    if not want_cov:
        return R_N, p_N, v_N, None, None

    # Per-step bias (and noise) Jacobians.
    A = -RJl * dt[:, None, None]                   # dth'/dbg
    Gv = A                                         # dv'/dba (same expression)
    Dp = -RG2 * (dt * dt)[:, None, None]     # dp'/dba
    Rax = Rj @ skew(a)
    Fv = Rax * (0.5 * dt * dt)[:, None, None]      # dv'/dbg (leading order)
    Cp = Rax * (dt ** 3 / 6.0)[:, None, None]      # dp'/dbg (leading order)
    Ev = -skew(dv)                                 # dv'/dth
    Bp = -skew(dp)                                 # dp'/dth

    def excl_cumsum(X):
        out = np.zeros((N + 1,) + X.shape[1:])
        np.cumsum(X, axis=0, out=out[1:])
        return out

    S = excl_cumsum(A)                             # dth_k/dbg
    Vth = excl_cumsum(Ev)
    Vbg = excl_cumsum(Ev @ S[:-1] + Fv)
    Vba = excl_cumsum(Gv)
    Pbg = excl_cumsum(Bp @ S[:-1] + dt[:, None, None] * Vbg[:-1] + Cp)
    Pba = excl_cumsum(Dp + dt[:, None, None] * Vba[:-1])
    Pth = excl_cumsum(Bp + dt[:, None, None] * Vth[:-1])

    def phi_at(k_slice, th_v, th_p, T):
        m = len(T)
        F = np.zeros((m, 15, 15))
        F[:, range(15), range(15)] = 1.0
        F[:, 0:3, 9:12] = S[k_slice]
        F[:, 3:6, 0:3] = th_p
        F[:, 3:6, 6:9] = T[:, None, None] * np.eye(3)
        F[:, 3:6, 9:12] = Pbg[k_slice]
        F[:, 3:6, 12:15] = Pba[k_slice]
        F[:, 6:9, 0:3] = th_v
        F[:, 6:9, 9:12] = Vbg[k_slice]
        F[:, 6:9, 12:15] = Vba[k_slice]
        return F

    # Phi(k <- 0) for k = 1..N (mean trajectory) for the noise transport.
    Fk = phi_at(slice(1, None), Vth[1:], Pth[1:], t[1:])
    # Per-step noise entering at step j, expressed at time j+1: G_j diag G_j^T.
    Qj = np.zeros((N, 15, 15))
    if noise is not None:
        sg2 = noise.gyro_white ** 2 / dt            # discrete white-noise variances
        sa2 = noise.accel_white ** 2 / dt
        Gg = np.concatenate([A, Cp, Fv], axis=1)    # (N,9,3) on [th, p, v]
        Ga = np.concatenate([np.zeros_like(A), Dp, Gv], axis=1)
        Qj[:, :9, :9] = (sg2[:, None, None] * Gg @ Gg.transpose(0, 2, 1)
                         + sa2[:, None, None] * Ga @ Ga.transpose(0, 2, 1))
        Qj[:, 9:12, 9:12] = (noise.gyro_walk ** 2 * dt)[:, None, None] * np.eye(3)
        Qj[:, 12:15, 12:15] = (noise.accel_walk ** 2 * dt)[:, None, None] * np.eye(3)
    # Q = Phi(N<-0) [sum_j Phi(j+1<-0)^-1 Q_j Phi(j+1<-0)^-T] Phi(N<-0)^T
    # Phi - I is nilpotent (bg -> th -> v -> p: (Phi - I)^4 = 0), so the inverse is the
    # finite series I - E + E^2 - E^3: three batched matmuls instead of N LU solves.
    E1 = Fk.copy()
    E1[:, range(15), range(15)] -= 1.0
    E2 = E1 @ E1
    Finv = E2 - E1 - E2 @ E1
    Finv[:, range(15), range(15)] += 1.0
    inner = (Finv @ Qj @ Finv.transpose(0, 2, 1)).sum(axis=0)
    Phi_mean = Fk[-1]
    Q = Phi_mean @ inner @ Phi_mean.T
    Q = 0.5 * (Q + Q.T)

    Phi = Phi_mean.copy()
    if p0_fej is not None and v0_fej is not None:
        T = t[-1]
        Phi[6:9, 0:3] = -skew(v_N - v0_fej - g * T)
        Phi[3:6, 0:3] = -skew(p_N - p0_fej - v0_fej * T - 0.5 * g * T * T)
    return R_N, p_N, v_N, Phi, Q


def imu_segment(t_buf, gyro_buf, accel_buf, t0: float, t1: float):
    """Steps covering [t0, t1] from buffered samples (linear interpolation at the ends).

    Each step's rate is the mean of its two end samples (trapezoid-consistent hold).
    Returns dt (N,), gyro (N,3), accel (N,3).  Buffers must cover [t0, t1].
    """
    i0 = np.searchsorted(t_buf, t0, side="right")
    i1 = np.searchsorted(t_buf, t1, side="left")
    inner_t = t_buf[i0:i1]
    ts = np.concatenate(([t0], inner_t, [t1]))

    def interp(tq):
        j = np.clip(np.searchsorted(t_buf, tq) , 1, len(t_buf) - 1)
        ta, tb = t_buf[j - 1], t_buf[j]
        s = np.where(tb > ta, (tq - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0)
        s = np.clip(s, 0.0, 1.0)[:, None]
        return (1 - s) * gyro_buf[j - 1] + s * gyro_buf[j], (1 - s) * accel_buf[j - 1] + s * accel_buf[j]

    ge, ae = interp(np.array([t0, t1]))
    gs = np.concatenate((ge[:1], gyro_buf[i0:i1], ge[1:]))
    as_ = np.concatenate((ae[:1], accel_buf[i0:i1], ae[1:]))
    dt = np.diff(ts)
    keep = dt > 1e-12
    gm = 0.5 * (gs[:-1] + gs[1:])
    am = 0.5 * (as_[:-1] + as_[1:])
    return dt[keep], gm[keep], am[keep]
