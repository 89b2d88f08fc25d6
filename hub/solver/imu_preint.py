"""IMU preintegration between keyframes and its residual for the batch least squares.

The CM paper's IMU cost term (eq 5, first term of eq 22) is written here in the
on-manifold preintegrated form (Forster et al., as the paper's refs [16], [26], [27]):
between keyframes i and j,

    r_R = Log( (dR Exp(J_R^g dbg))ᵀ R_iᵀ R_j )
    r_v = R_iᵀ (v_j - v_i - g Δt) - (dv + J_v^g dbg + J_v^a dba)
    r_p = R_iᵀ (p_j - p_i - v_i Δt - ½ g Δt²) - (dp + J_p^g dbg + J_p^a dba)
    r_bg = bg_j - bg_i,  r_ba = ba_j - ba_i,   dbg = bg_i - bg_lin, dba = ba_i - ba_lin

with R = R_ItoG, g = [0, 0, -gravity]. State error order per keyframe (zenvio.sensors):
[dtheta (LEFT/global: R = Exp(dtheta) R_hat), dp, dv, dbg, dba]. The classic Jacobians
are for a right perturbation dphi = Rᵀ dtheta; they are converted by ∂/∂dtheta = ∂/∂dphi Rᵀ.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenvio.geometry.so3 import exp_so3, log_so3, right_jacobian, right_jacobian_inv, skew
from zenvio.sensors import ImuNoise


@dataclass
class Preintegrated:
    """Preintegrated IMU between two keyframe times (batched: leading axis M factors).

    dt (M,) s; dR (M,3,3); dv, dp (M,3); bias Jacobians J_R_bg, J_v_bg, J_v_ba, J_p_bg,
    J_p_ba (M,3,3); bg_lin, ba_lin (M,3) the biases used; cov (M,15,15) over
    [r_R, r_v, r_p, r_bg, r_ba].
    """

    dt: np.ndarray
    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    J_R_bg: np.ndarray
    J_v_bg: np.ndarray
    J_v_ba: np.ndarray
    J_p_bg: np.ndarray
    J_p_ba: np.ndarray
    bg_lin: np.ndarray
    ba_lin: np.ndarray
    cov: np.ndarray

    def __len__(self) -> int:
        return len(self.dt)


def preintegrate(
    t: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    t_kf: np.ndarray,
    bg: np.ndarray,
    ba: np.ndarray,
    noise: ImuNoise,
    midpoint: bool = True,
) -> Preintegrated:
    """Preintegrate IMU samples over each interval [t_kf[m], t_kf[m+1]].

    t (N,) s, gyro (N,3) rad/s, accel (N,3) m/s², t_kf (K,) keyframe times, bg/ba (K-1,3)
    linearization biases per interval. Over [t_k, t_{k+1}) (clipped to each interval) the
    rates are the mean of samples k and k+1 (midpoint: second-order accurate for IMU
    samples of a continuous motion), or sample k alone (midpoint=False, zero-order hold,
    exact for piecewise-constant synthetic signals). Returns K-1 factors.
    """
    t = np.asarray(t, float)
    t_kf = np.asarray(t_kf, float)
    if len(t_kf) < 2:
        raise ValueError("preintegrate: need at least 2 keyframes")
    if t_kf[0] < t[0] - 1e-9 or t_kf[-1] > t[-1] + 1e-9:
        raise ValueError("preintegrate: IMU samples do not cover the keyframe times")
    M = len(t_kf) - 1
    out = {k: np.zeros((M, 3, 3)) for k in ("dR", "J_R_bg", "J_v_bg", "J_v_ba", "J_p_bg", "J_p_ba")}
    dv = np.zeros((M, 3))
    dp = np.zeros((M, 3))
    cov = np.zeros((M, 15, 15))
    sg2 = noise.gyro_white**2
    sa2 = noise.accel_white**2
    I3 = np.eye(3)
    for m in range(M):
        ta, tb = t_kf[m], t_kf[m + 1]
        k0 = max(0, int(np.searchsorted(t, ta, side="right")) - 1)
        k1 = int(np.searchsorted(t, tb, side="left"))
        R = I3.copy()
        v = np.zeros(3)
        p = np.zeros(3)
        JRg = np.zeros((3, 3))
        Jvg = np.zeros((3, 3))
        Jva = np.zeros((3, 3))
        Jpg = np.zeros((3, 3))
        Jpa = np.zeros((3, 3))
        C = np.zeros((9, 9))
        for k in range(k0, max(k1, k0 + 1)):
            s0 = max(t[k], ta)
            s1 = min(t[k + 1] if k + 1 < len(t) else tb, tb)
            h = s1 - s0
            if h <= 0:
                continue
            k2 = k + 1 if (midpoint and k + 1 < len(t)) else k
            w = 0.5 * (gyro[k] + gyro[k2]) - bg[m]
            a = 0.5 * (accel[k] + accel[k2]) - ba[m]
            dRk = exp_so3(w * h)
            Jr = right_jacobian(w * h)
            Ra_x = R @ skew(a)
            # noise propagation over [dphi, dv, dp] (discrete densities sigma²/h)
            A = np.eye(9)
            A[0:3, 0:3] = dRk.T
            A[3:6, 0:3] = -Ra_x * h
            A[6:9, 0:3] = -0.5 * Ra_x * h * h
            A[6:9, 3:6] = I3 * h
            Bg = np.zeros((9, 3))
            Bg[0:3] = Jr * h
            Ba = np.zeros((9, 3))
            Ba[3:6] = R * h
            Ba[6:9] = 0.5 * R * h * h
            C = A @ C @ A.T + Bg @ Bg.T * (sg2 / h) + Ba @ Ba.T * (sa2 / h)
            # bias Jacobians (Forster's recursions), before updating R
            Jpa = Jpa + Jva * h - 0.5 * R * h * h
            Jpg = Jpg + Jvg * h - 0.5 * Ra_x @ JRg * h * h
            Jva = Jva - R * h
            Jvg = Jvg - Ra_x @ JRg * h
            JRg = dRk.T @ JRg - Jr * h
            p = p + v * h + 0.5 * R @ a * h * h
            v = v + R @ a * h
            R = R @ dRk
        T = tb - ta
        out["dR"][m], out["J_R_bg"][m] = R, JRg
        out["J_v_bg"][m], out["J_v_ba"][m] = Jvg, Jva
        out["J_p_bg"][m], out["J_p_ba"][m] = Jpg, Jpa
        dv[m], dp[m] = v, p
        cov[m, :9, :9] = C
        cov[m, 9:12, 9:12] = I3 * noise.gyro_walk**2 * T
        cov[m, 12:15, 12:15] = I3 * noise.accel_walk**2 * T
    return Preintegrated(
        dt=np.diff(t_kf), dv=dv, dp=dp, bg_lin=np.asarray(bg, float).copy(),
        ba_lin=np.asarray(ba, float).copy(), cov=cov, **out,
    )


def imu_residual(
    pre: Preintegrated,
    Ri: np.ndarray, pi: np.ndarray, vi: np.ndarray, bgi: np.ndarray, bai: np.ndarray,
    Rj: np.ndarray, pj: np.ndarray, vj: np.ndarray, bgj: np.ndarray, baj: np.ndarray,
    gravity: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched residual (M,15) and Jacobians (M,15,15) w.r.t. keyframe i and j states.

    All inputs batched over M; R* (M,3,3) R_ItoG, others (M,3). Unwhitened.
    """
    g = np.array([0.0, 0.0, -gravity])
    dt = pre.dt[:, None]
    dbg = bgi - pre.bg_lin
    dba = bai - pre.ba_lin
    RiT = np.swapaxes(Ri, 1, 2)
    corr = np.einsum("mij,mj->mi", pre.J_R_bg, dbg)
    dR_c = pre.dR @ exp_so3(corr)
    E = np.swapaxes(dR_c, 1, 2) @ RiT @ Rj
    rR = log_so3(E)
    u_v = vj - vi - g * dt
    u_p = pj - pi - vi * dt - 0.5 * g * dt * dt
    rv = np.einsum("mji,mj->mi", Ri, u_v) - (
        pre.dv + np.einsum("mij,mj->mi", pre.J_v_bg, dbg) + np.einsum("mij,mj->mi", pre.J_v_ba, dba))
    rp = np.einsum("mji,mj->mi", Ri, u_p) - (
        pre.dp + np.einsum("mij,mj->mi", pre.J_p_bg, dbg) + np.einsum("mij,mj->mi", pre.J_p_ba, dba))
    r = np.concatenate([rR, rv, rp, bgj - bgi, baj - bai], axis=1)
    M = len(r)
    Ji = np.zeros((M, 15, 15))
    Jj = np.zeros((M, 15, 15))
    Jrinv = right_jacobian_inv(rR)
    I3 = np.eye(3)
    # right-perturbation Jacobians (dphi), then to left: d/dtheta = d/dphi @ R^T
    dRR_dphi_i = -Jrinv @ np.swapaxes(Rj, 1, 2) @ Ri
    Ji[:, 0:3, 0:3] = dRR_dphi_i @ RiT
    Jj[:, 0:3, 0:3] = Jrinv @ np.swapaxes(Rj, 1, 2)
    Ji[:, 0:3, 9:12] = -Jrinv @ np.swapaxes(exp_so3(rR), 1, 2) @ right_jacobian(corr) @ pre.J_R_bg
    Ji[:, 3:6, 0:3] = skew(np.einsum("mji,mj->mi", Ri, u_v)) @ RiT
    Ji[:, 3:6, 6:9] = -RiT
    Jj[:, 3:6, 6:9] = RiT
    Ji[:, 3:6, 9:12] = -pre.J_v_bg
    Ji[:, 3:6, 12:15] = -pre.J_v_ba
    Ji[:, 6:9, 0:3] = skew(np.einsum("mji,mj->mi", Ri, u_p)) @ RiT
    Ji[:, 6:9, 3:6] = -RiT
    Jj[:, 6:9, 3:6] = RiT
    Ji[:, 6:9, 6:9] = -RiT * dt[:, :, None]
    Ji[:, 6:9, 9:12] = -pre.J_p_bg
    Ji[:, 6:9, 12:15] = -pre.J_p_ba
    Ji[:, 9:12, 9:12] = -I3
    Jj[:, 9:12, 9:12] = I3
    Ji[:, 12:15, 12:15] = -I3
    Jj[:, 12:15, 12:15] = I3
    return r, Ji, Jj


def whitening(cov: np.ndarray) -> np.ndarray:
    """(M,n,n) covariances -> (M,n,n) W with WᵀW = cov⁻¹ (W = chol(cov)⁻¹)."""
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)
