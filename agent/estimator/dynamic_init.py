"""Visual-inertial initialization in motion from a short window of tracks and IMU samples.

For a device that does not start at rest (handheld, TUM-VI), static_init has no still
interval to read gravity from. This module recovers, from ~1-2 s of feature bearings and
the IMU, the gravity direction, the velocity and the gyro bias, in two steps:

1. **Linear closed form** (Dong-Si & Mourikis, "Estimator initialization in
   vision-aided inertial navigation with unknown camera-IMU calibration", IROS 2012;
   the form OpenVINS' ``DynamicInitializer`` implements, its "linear system" with the
   features kept and |g| constrained). Gyro and accelerometer are preintegrated in the
   first frame's IMU frame I0 with a bias guess (the preintegrated measurements of Forster
   et al., "On-manifold preintegration", TRO 2017; here integrated exactly for
   piecewise-constant rates by propagator.integrate):

       R_k = R_{Ik->I0},  alpha_k = sum R (a - ba) dt^2 terms,  beta_k = sum R (a - ba) dt

   so that, with unknowns the velocity v0 = v_{I0} in I0 and the gravity vector g (I0,
   m/s^2, pointing down) and with p_{I0} = 0,

       p_{Ik} = v0 dt_k + 1/2 g dt_k^2 + alpha_k,      v_{Ik} = v0 + g dt_k + beta_k.   (1)

   A bearing z = (x, y) of feature f (position p_f in I0) in camera k gives the two rows
   of the normalized projection ``[-1 0 x; 0 -1 y] R_{I0->Ck} (p_f - p_{Ck}) = 0``  (2)
   with p_{Ck} = p_{Ik} + R_k p_CinI: linear in (v0, g, p_f). The features are eliminated
   per track (Schur complement of their 3x3 blocks), leaving a 6x6 quadratic in (v0, g);
   v0 is eliminated too and g minimizes g^T S g - 2 s^T g subject to |g| = |g|_nominal,
   a trust-region-type problem solved exactly by the secular equation
   (S - lambda I) g = s, lambda < eig_min(S) (Gander, Golub & von Matt 1989). Before it,
   observations that jump off their track's gyro-compensated path are dropped; the solve
   is then iteratively reweighted (1/depth^2, which turns the rows of (2) into
   reprojection errors: unweighted they favour a smaller scale, and Cauchy weights).

2. **Maximum-likelihood refinement** (Levenberg-Marquardt, Huber loss, then plain) of
   [gravity direction (2 dof), v0 (3), bg (3), ba (3), features (3 each)] on the whitened
   reprojection errors with bias priors, the preintegration corrected to first order in
   the biases (Forster et al.'s bias update, Jacobians by finite differences). Its
   Gauss-Newton information, marginalized onto the 11 global parameters and pushed
   through to the newest frame's state (numerical Jacobian), is the prior covariance;
   the IMU's own white noise over the window is added, and the whole is inflated by
   ``cov_inflation`` (2 by default, measured in bench/results/vi_init.md).

The CI-VIO paper starts every robot from the ground truth (its §V), so none of its
equations apply here; the methods are named instead.

Output, as static_init's: the state at the newest frame of the window in a frame G with
gravity along -z, yaw 0 (static_init.gravity_aligned_rotation: the heading of the IMU's x
axis, or of its y axis when x is within ~26 deg of vertical) and p = 0. A window that
cannot fix the state is rejected with a reason: too few frames or tracks, too little
rotation-compensated parallax (static or pure rotation), an unconstrained |g| far from
nominal, large residuals, a bias pulled far out of its prior, or a covariance too wide.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from zenvio.agent.estimator.propagator import imu_segment, integrate
from zenvio.agent.estimator.static_init import gravity_aligned_rotation
from zenvio.geometry.so3 import exp_so3, log_so3

log = logging.getLogger(__name__)


@dataclass
class DynamicInitConfig:
    """Thresholds of the dynamic initialization (EstimatorOptions' dynamic_* fields).

    min_frames / max_frames: frames used from the window (evenly subsampled above max);
    min_tracks / max_tracks: tracks seen in >= min_track_obs frames (longest kept);
    min_parallax_deg: median rotation-compensated angle between a track's first and last
    bearing; max_gravity_error: accepted | |g_unconstrained| / |g| - 1 |; max_rms: accepted
    RMS whitened reprojection error of the inliers; max_sigma_tilt_deg / max_sigma_v_mps:
    accepted 1-sigma roll/pitch and velocity (per axis, largest) after the refinement;
    sigma_bg / sigma_ba: priors of the biases about the guess (rad/s, m/s^2); max_bias_sigmas:
    rejected if a refined bias lies further from its prior (in its sigmas); max_jump_sigma:
    an observation this far (in sigmas) off its track's smooth path is dropped before the
    linear solve; linear_irls_iterations: reweighting passes of the linear solve;
    max_iterations: Levenberg-Marquardt iterations per refinement;
    cov_inflation: factor on the output covariance (EstimatorOptions.dynamic_cov_inflation).
    """

    min_frames: int = 6
    max_frames: int = 20
    min_tracks: int = 15
    max_tracks: int = 80
    min_track_obs: int = 3
    min_parallax_deg: float = 2.0
    max_gravity_error: float = 0.3
    max_rms: float = 3.0
    max_sigma_tilt_deg: float = 2.0
    max_sigma_v_mps: float = 0.15
    sigma_bg: float = 0.02
    sigma_ba: float = 0.1
    cov_inflation: float = 2.0
    max_iterations: int = 20
    linear_irls_iterations: int = 4
    max_jump_sigma: float = 15.0
    max_bias_sigmas: float = 4.0


@dataclass
class DynamicInitResult:
    """The outcome of one attempt. ok False: ``reason`` says why (the other fields unset).

    t: newest frame time (s, IMU clock); R_ItoG (3, 3) yaw 0; v_IinG (3,) m/s; bg (3,)
    rad/s; ba (3,) m/s^2; cov15 (15, 15) over [dtheta_G, dp, dv, dbg, dba] (p and yaw
    fixed tightly: they are the frame's definition); info: diagnostics (frames, tracks,
    parallax_deg, gravity_error, rms, sigma_tilt_deg, sigma_v_mps, g_I0 (3,), v0_I0 (3,)).
    """

    ok: bool
    reason: str = ""
    t: float = float("nan")
    R_ItoG: np.ndarray | None = None
    v_IinG: np.ndarray | None = None
    bg: np.ndarray | None = None
    ba: np.ndarray | None = None
    cov15: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def as_tuple(self):
        """(R_ItoG, v_IinG, bg, ba, cov15), or None if rejected."""
        if not self.ok:
            return None
        return self.R_ItoG, self.v_IinG, self.bg, self.ba, self.cov15


def _reject(reason: str, **info) -> DynamicInitResult:
    return DynamicInitResult(False, reason, info=info)


# ---------------------------------------------------------------------------- IMU
def preintegrate(t_imu, gyro, accel, times, bg, ba):
    """Preintegrated IMU from times[0] to every times[k] in the frame I0 (Forster et al.).

    t_imu (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s^2 covering [times[0], times[-1]];
    times (K,) s increasing; bg, ba (3,) bias guesses. Returns dR (K, 3, 3) = R_{Ik->I0},
    alpha (K, 3) m and beta (K, 3) m/s of eq (1), integrated exactly for piecewise-constant
    rates (propagator.integrate with zero gravity and a zero start).
    """
    K = len(times)
    dR = np.empty((K, 3, 3))
    alpha = np.zeros((K, 3))
    beta = np.zeros((K, 3))
    dR[0] = np.eye(3)
    R, p, v = np.eye(3), np.zeros(3), np.zeros(3)
    zero = np.zeros(3)
    for k in range(1, K):
        dt, g, a = imu_segment(t_imu, gyro, accel, times[k - 1], times[k])
        R, p, v, _, _ = integrate(R, p, v, bg, ba, dt, g, a, zero, None, want_cov=False)
        dR[k], alpha[k], beta[k] = R, p, v
    return dR, alpha, beta


def _bias_jacobians(t_imu, gyro, accel, times, bg, ba, base):
    """First-order bias Jacobians of (dR, alpha, beta) by finite differences (the first-order
    bias update of Forster et al.).

    Returns J_R (K, 3, 3) with dR(bg + d) ~= dR(bg) Exp(J_R d), J_ag, J_aa, J_bg, J_ba
    (K, 3, 3) for alpha and beta w.r.t. bg and ba (the ba ones are exact: linear).
    """
    dR0, a0, b0 = base
    K = len(times)
    J_R, J_ag, J_bg = np.zeros((K, 3, 3)), np.zeros((K, 3, 3)), np.zeros((K, 3, 3))
    J_aa, J_ba = np.zeros((K, 3, 3)), np.zeros((K, 3, 3))
    eps_g, eps_a = 1e-4, 1e-2
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps_g
        dR, a, b = preintegrate(t_imu, gyro, accel, times, bg + e, ba)
        for k in range(K):
            J_R[k, :, i] = log_so3(dR0[k].T @ dR[k]) / eps_g
        J_ag[:, :, i] = (a - a0) / eps_g
        J_bg[:, :, i] = (b - b0) / eps_g
        e = np.zeros(3)
        e[i] = eps_a
        _, a, b = preintegrate(t_imu, gyro, accel, times, bg, ba + e)
        J_aa[:, :, i] = (a - a0) / eps_a
        J_ba[:, :, i] = (b - b0) / eps_a
    return J_R, J_ag, J_aa, J_bg, J_ba


# ---------------------------------------------------------------------------- linear
def _linear_rows(dR, alpha, dts, R_CtoI, p_CinI, ks, xs, ws):
    """Rows of eq (2) for one track, each observation's pair scaled by sqrt(weight):
    A (2n, 6) over (v0, g), B (2n, 3) over p_f, b (2n,)."""
    n = len(ks)
    A = np.zeros((2 * n, 6))
    B = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    for j, (k, x, w) in enumerate(zip(ks, xs, ws)):
        Pi = np.array([[-1.0, 0.0, x[0]], [0.0, -1.0, x[1]]]) * np.sqrt(w)
        M = Pi @ (dR[k] @ R_CtoI).T                       # Pi R_{I0->Ck}, (2, 3)
        dt = dts[k]
        A[2 * j:2 * j + 2, 0:3] = -M * dt
        A[2 * j:2 * j + 2, 3:6] = -M * (0.5 * dt * dt)
        B[2 * j:2 * j + 2] = M
        b[2 * j:2 * j + 2] = M @ (alpha[k] + dR[k] @ p_CinI)
    return A, B, b


def solve_constrained_gravity(S: np.ndarray, s: np.ndarray, g_norm: float) -> np.ndarray:
    """argmin_g g^T S g - 2 s^T g subject to |g| = g_norm (S (3, 3) symmetric PSD, s (3,)).

    The global minimizer is g = (S - lambda I)^-1 s with lambda < eig_min(S) the root of
    |g(lambda)| = g_norm (secular equation; monotone on that interval). In the "hard case"
    (s orthogonal to the smallest eigenvector) the bracket fails and the smallest
    eigenvector, scaled and signed towards s, is returned.
    """
    w, U = np.linalg.eigh(S)
    c = U.T @ s

    def norm_minus(lam):
        return float(np.sqrt(np.sum((c / (w - lam)) ** 2)) - g_norm)

    hi = w[0] - 1e-12 * max(1.0, abs(w[0]))
    lo = w[0] - np.linalg.norm(s) / g_norm - 1e-9
    if norm_minus(hi) <= 0:  # hard case
        u = U[:, 0]
        return g_norm * u * (1.0 if u @ s >= 0 else -1.0)
    lam = brentq(norm_minus, lo, hi, xtol=1e-14, maxiter=200)
    return U @ (c / (w - lam))


def _linear_solve(dR, alpha, dts, R_CtoI, p_CinI, tracks, g_norm):
    """(v0, g constrained, g unconstrained, features (F, 3)) of eqs (1)-(2) over ``tracks``
    [(frame indices, bearings, weights)]; None if singular."""
    N = np.zeros((6, 6))
    n = np.zeros(6)
    blocks = []
    for ks, xs, ws in tracks:
        A, B, b = _linear_rows(dR, alpha, dts, R_CtoI, p_CinI, ks, xs, ws)
        BtB = B.T @ B
        try:
            Binv = np.linalg.inv(BtB)
        except np.linalg.LinAlgError:
            return None
        N += A.T @ A - A.T @ B @ Binv @ B.T @ A
        n += A.T @ b - A.T @ B @ Binv @ (B.T @ b)
        blocks.append((A, B, b, Binv))
    Nvv, Nvg, Ngg = N[:3, :3], N[:3, 3:], N[3:, 3:]
    try:
        x_unc = np.linalg.solve(N, n)
        Nvv_inv = np.linalg.inv(Nvv)
    except np.linalg.LinAlgError:
        return None
    S = Ngg - Nvg.T @ Nvv_inv @ Nvg
    s = n[3:] - Nvg.T @ Nvv_inv @ n[:3]
    S = 0.5 * (S + S.T)
    g = solve_constrained_gravity(S, s, g_norm)
    v0 = Nvv_inv @ (n[:3] - Nvg @ g)
    x = np.concatenate([v0, g])
    feats = np.array([Binv @ (B.T @ (b - A @ x)) for A, B, b, Binv in blocks])
    return v0, g, x_unc[3:], feats


def _smooth_track_mask(dR, R_CtoI, dts, ks, xs, max_jump):
    """(n,) bool: observations of one track that lie on its smooth path.

    Bearings are rotated into I0 with the gyro (so what is left moves with the parallax
    only, smoothly over ~0.1 s) and projected on the plane of the track's mean bearing;
    each is compared with the linear interpolation (extrapolation at the ends) of its two
    neighbours in time. The worst one beyond ``max_jump`` (normalized units) is dropped,
    repeatedly, while at least 3 remain.
    """
    b = np.einsum("kij,kj->ki", dR[ks] @ R_CtoI, np.column_stack([xs, np.ones(len(ks))]))
    m = b.mean(axis=0)
    m /= np.linalg.norm(m)
    e1 = np.cross(m, [1.0, 0.0, 0.0] if abs(m[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(m, e1)
    depth = b @ m
    uv = np.column_stack([(b @ e1) / depth, (b @ e2) / depth])
    t = dts[ks]
    keep = np.ones(len(ks), bool)
    while keep.sum() > 3:
        idx = np.flatnonzero(keep)
        dev = np.zeros(len(idx))
        for j in range(len(idx)):
            if j == 0:
                a, c = idx[1], idx[2]
            elif j == len(idx) - 1:
                a, c = idx[-3], idx[-2]
            else:
                a, c = idx[j - 1], idx[j + 1]
            i = idx[j]
            w = (t[i] - t[a]) / (t[c] - t[a])
            dev[j] = np.linalg.norm(uv[i] - ((1 - w) * uv[a] + w * uv[c]))
        # An outlier also displaces its neighbours' predictions by about half its jump.
        worst = int(np.argmax(dev))
        if dev[worst] <= max_jump:
            break
        keep[idx[worst]] = False
    return keep


def _reprojection(dR, p_I, R_CtoI, p_CinI, feats, obs_k, obs_f):
    """Predicted normalized coordinates (M, 2) and depths (M,) of the observations."""
    R_CtoI0 = dR @ R_CtoI                                  # (K, 3, 3)
    p_C = p_I + dR @ p_CinI                                # (K, 3)
    d = feats[obs_f] - p_C[obs_k]                          # (M, 3) in I0
    pc = np.einsum("mji,mj->mi", R_CtoI0[obs_k], d)        # R_{I0->C} d
    z = pc[:, 2]
    zs = np.where(z > 1e-3, z, 1e-3)
    return pc[:, :2] / zs[:, None], z


# ---------------------------------------------------------------------------- main
def dynamic_initialize(frames, t_imu, gyro, accel, R_CtoI, p_CinI, gravity_mps2: float,
                       sigma_n: float, cfg: DynamicInitConfig | None = None,
                       gyro_white: float = 1.7e-4, accel_white: float = 2e-3,
                       bg_guess=None, ba_guess=None) -> DynamicInitResult:
    """Initialize the IMU state at the newest of ``frames`` from the window they span.

    frames: list of (t (s, IMU clock), track ids (M,) int, xn (M, 2) normalized undistorted
    bearings), time increasing; t_imu (N,), gyro (N, 3) rad/s, accel (N, 3) m/s^2 covering
    [frames[0].t, frames[-1].t]; R_CtoI (3, 3), p_CinI (3,) m: extrinsics; gravity_mps2:
    |g|; sigma_n: observation sigma in normalized coordinates (pixel sigma / focal);
    gyro_white / accel_white: noise densities (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)) added over
    the window; bg_guess / ba_guess (3,): bias linearization points and prior means (0).
    Returns a DynamicInitResult (ok False with a reason if the window is rejected).
    """
    cfg = cfg or DynamicInitConfig()
    bg0 = np.zeros(3) if bg_guess is None else np.asarray(bg_guess, float)
    ba0 = np.zeros(3) if ba_guess is None else np.asarray(ba_guess, float)
    R_CtoI = np.asarray(R_CtoI, float)
    p_CinI = np.asarray(p_CinI, float)
    if len(frames) < cfg.min_frames:
        return _reject(f"too few frames ({len(frames)} < {cfg.min_frames})")
    if len(frames) > cfg.max_frames:
        pick = np.unique(np.round(np.linspace(0, len(frames) - 1, cfg.max_frames)).astype(int))
        frames = [frames[i] for i in pick]
    times = np.array([float(f[0]) for f in frames])
    if t_imu[0] > times[0] + 1e-9 or t_imu[-1] < times[-1] - 1e-9:
        return _reject("IMU does not cover the window")
    K = len(times)
    dts = times - times[0]

    # Tracks seen in enough frames of the window, longest first.
    obs: dict[int, list] = {}
    for k, (_, ids, xn) in enumerate(frames):
        for tid, x in zip(np.asarray(ids).tolist(), np.asarray(xn, float)):
            obs.setdefault(tid, []).append((k, x))
    tracks = [(tid, o) for tid, o in obs.items() if len({k for k, _ in o}) >= cfg.min_track_obs]
    tracks.sort(key=lambda to: (-len(to[1]), to[0]))
    tracks = tracks[:cfg.max_tracks]
    if len(tracks) < cfg.min_tracks:
        return _reject(f"too few tracks ({len(tracks)} < {cfg.min_tracks})", frames=K)

    base = preintegrate(t_imu, gyro, accel, times, bg0, ba0)
    dR, alpha, beta = base

    # Rotation-compensated parallax: first vs last bearing of each track, in I0.
    par = []
    for _, o in tracks:
        (k1, x1), (k2, x2) = o[0], o[-1]
        b1 = dR[k1] @ R_CtoI @ np.array([x1[0], x1[1], 1.0])
        b2 = dR[k2] @ R_CtoI @ np.array([x2[0], x2[1], 1.0])
        c = b1 @ b2 / (np.linalg.norm(b1) * np.linalg.norm(b2))
        par.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    parallax = float(np.median(par))
    info = {"frames": K, "tracks": len(tracks), "window_s": float(dts[-1]), "parallax_deg": parallax}
    if parallax < cfg.min_parallax_deg:
        return _reject(f"too little parallax ({parallax:.2f} deg < {cfg.min_parallax_deg})", **info)

    # Observations that jump off their track's smooth rotation-compensated path (outliers,
    # track switches) would ruin the linear solve: leave them out first.
    lin_tracks = []
    n_jumps = 0
    for _, o in tracks:
        ks = np.array([k for k, _ in o])
        xs = np.array([x for _, x in o])
        good = _smooth_track_mask(dR, R_CtoI, dts, ks, xs, cfg.max_jump_sigma * sigma_n)
        n_jumps += int(np.sum(~good))
        if good.sum() >= cfg.min_track_obs:
            lin_tracks.append((ks[good].tolist(), list(xs[good]), np.ones(int(good.sum()))))
    info["jumps_removed"] = n_jumps
    if len(lin_tracks) < cfg.min_tracks:
        return _reject(f"too few smooth tracks ({len(lin_tracks)} < {cfg.min_tracks})", **info)
    # Linear solve, iteratively reweighted (Cauchy weights on each observation's
    # reprojection error) so that outlier observations do not steer it.
    for it in range(cfg.linear_irls_iterations + 1):
        sol = _linear_solve(dR, alpha, dts, R_CtoI, p_CinI, lin_tracks, gravity_mps2)
        if sol is None:
            return _reject("singular linear system", **info)
        v0, g, g_unc, feats = sol
        p_I = v0 * dts[:, None] + 0.5 * g * (dts * dts)[:, None] + alpha
        errs, depths = [], []
        for (ks, xs, _), f in zip(lin_tracks, feats):
            pred, z = _reprojection(dR, p_I, R_CtoI, p_CinI, f[None, :], np.array(ks), np.zeros(len(ks), int))
            e = np.linalg.norm(pred - np.array(xs), axis=1) / sigma_n
            errs.append(np.where(z > 0, e, 1e6))
            depths.append(z)
        med = float(np.median(np.concatenate(errs)))
        log.debug("linear %d: v0 %s g %s median reprojection error %.2f sigma", it, v0, g, med)
        if it == cfg.linear_irls_iterations:
            break
        # 1/depth^2 turns the algebraic rows into reprojection errors (unweighted, they
        # favour a smaller scale); Cauchy down-weights what does not fit.
        c = max(3.0, 1.5 * med)
        z_ref = float(np.median(np.concatenate(depths)))
        lin_tracks = [(ks, xs, 1.0 / (1.0 + (e / c) ** 2) / np.maximum(z, 0.1 * abs(z_ref) + 1e-6) ** 2)
                      for (ks, xs, _), e, z in zip(lin_tracks, errs, depths)]
    # What the reweighted solution cannot explain is left out of the refinement.
    c = max(3.0, 1.5 * med)
    keep_tracks, keep_feats = [], []
    for (ks, xs, _), e, f in zip(lin_tracks, errs, feats):
        good = e < 3.0 * c
        if good.sum() >= cfg.min_track_obs:
            keep_tracks.append(([k for k, gd in zip(ks, good) if gd], [x for x, gd in zip(xs, good) if gd],
                                np.ones(int(good.sum()))))
            keep_feats.append(f)
    if len(keep_tracks) < cfg.min_tracks:
        return _reject(f"too few consistent tracks ({len(keep_tracks)} < {cfg.min_tracks})", **info)
    lin_tracks, feats = keep_tracks, np.array(keep_feats)
    g_err = float(np.linalg.norm(g_unc) / gravity_mps2 - 1.0)
    info.update(gravity_error=g_err, g_I0_linear=g.copy(), v0_I0_linear=v0.copy())
    if abs(g_err) > cfg.max_gravity_error:
        return _reject(f"unconstrained |g| off by {100 * g_err:+.0f} % (> {100 * cfg.max_gravity_error:.0f} %)",
                       **info)

    # Observations as flat arrays.
    obs_k = np.array([k for ks, _, _ in lin_tracks for k in ks], int)
    obs_f = np.array([i for i, (ks, _, _) in enumerate(lin_tracks) for _ in ks], int)
    obs_x = np.array([x for _, xs, _ in lin_tracks for x in xs], float)
    F = len(lin_tracks)
    J_R, J_ag, J_aa, J_bg, J_ba = _bias_jacobians(t_imu, gyro, accel, times, bg0, ba0, base)
    g_hat = g / np.linalg.norm(g)
    e1 = np.cross(g_hat, [1.0, 0.0, 0.0] if abs(g_hat[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    E = np.column_stack([e1, np.cross(g_hat, e1)])       # (3, 2) tangent basis at g_hat

    def unpack(th):
        gv = gravity_mps2 * exp_so3(E @ th[0:2]) @ g_hat
        return gv, th[2:5], th[5:8], th[8:11]

    def window(th):
        """(dR (K,3,3), p_I (K,3), beta (K,3)) at the parameters th (first-order biases)."""
        gv, v, bg, ba = unpack(th)
        dbg, dba = bg - bg0, ba - ba0
        Rk = dR @ exp_so3(J_R @ dbg)
        al = alpha + J_ag @ dbg + J_aa @ dba
        be = beta + J_bg @ dbg + J_ba @ dba
        p_I = v * dts[:, None] + 0.5 * gv * (dts * dts)[:, None] + al
        return Rk, p_I, be, gv, v

    def residual(th):
        Rk, p_I, _, _, _ = window(th)
        pred, _ = _reprojection(Rk, p_I, R_CtoI, p_CinI, th[11:].reshape(-1, 3), obs_k, obs_f)
        r = ((pred - obs_x) / sigma_n).ravel()
        return np.concatenate([r, (th[5:8] - bg0) / cfg.sigma_bg, (th[8:11] - ba0) / cfg.sigma_ba])

    th = np.concatenate([np.zeros(2), v0, bg0, ba0, feats.ravel()])
    for _ in range(3):
        # Huber first (outliers down-weighted), then drop what it cannot explain.
        th = _levenberg_marquardt(residual, th, obs_f, F, huber=3.0, iters=cfg.max_iterations)
        M = len(obs_k)
        e = np.linalg.norm(residual(th)[:2 * M].reshape(-1, 2), axis=1)
        keep = np.flatnonzero(e < 4.0)
        log.debug("refine: %d of %d observations within 4 sigma, median %.2f", len(keep), M, np.median(e))
        if len(keep) == M:
            break
        obs_k, obs_f, obs_x = obs_k[keep], obs_f[keep], obs_x[keep]
        if np.sum(np.bincount(obs_f, minlength=F) >= 2) < cfg.min_tracks:
            return _reject("too few inlier tracks after refinement", **info)
    # The maximum-likelihood solution over the inliers; its Jacobian gives the information.
    th = _levenberg_marquardt(residual, th, obs_f, F, huber=None, iters=cfg.max_iterations)
    M = len(obs_k)
    r_all = residual(th)
    r_obs = r_all[:2 * M].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r_obs ** 2, axis=1) / 2.0)))
    info["rms"] = rms
    if rms > cfg.max_rms:
        return _reject(f"reprojection RMS {rms:.2f} sigma (> {cfg.max_rms})", **info)
    J = _jacobian(residual, th, r_all, obs_f)

    # Covariance of the 11 global parameters (features marginalized), then of the state.
    counts = np.bincount(obs_f, minlength=F)
    if np.any(counts < 2):  # features with a single observation carry no information
        cols = np.concatenate([np.arange(11)] + [11 + 3 * f + np.arange(3) for f in np.flatnonzero(counts >= 2)])
        J = J[:, cols]
    H = J.T @ J
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return _reject("singular information matrix", **info)
    P11 = 0.5 * (Hinv[:11, :11] + Hinv[:11, :11].T)
    if not np.all(np.isfinite(P11)) or np.min(np.linalg.eigvalsh(P11)) < -1e-9 * max(np.max(np.diag(P11)), 1e-30):
        return _reject("information matrix not positive definite", **info)

    def state_of(glob):
        full = np.concatenate([glob, th[11:]])
        Rk, _, be, gv, v = window(full)
        up_IK = Rk[-1].T @ (-gv / np.linalg.norm(gv))
        R_IKtoG = gravity_aligned_rotation(up_IK)
        vK = v + gv * dts[-1] + be[-1]
        return R_IKtoG, R_IKtoG @ Rk[-1].T @ vK, full[5:8], full[8:11]

    R, v, bg, ba = state_of(th[:11])
    Js = np.zeros((12, 11))
    for i in range(11):
        h = 1e-6 * max(1.0, abs(th[i]))
        d = th[:11].copy()
        d[i] += h
        R2, v2, bg2, ba2 = state_of(d)
        Js[:, i] = np.concatenate([log_so3(R2 @ R.T), v2 - v, bg2 - bg, ba2 - ba]) / h
    P12 = Js @ P11 @ Js.T
    T = float(dts[-1])
    cov = np.zeros((15, 15))
    idx = np.r_[0:3, 6:15]
    cov[np.ix_(idx, idx)] = P12
    cov[0:3, 0:3] += np.eye(3) * (gyro_white ** 2 * T)
    cov[6:9, 6:9] += np.eye(3) * (accel_white ** 2 * T)
    cov *= cfg.cov_inflation
    cov[2, 2] += 1e-6 ** 2          # yaw and position: the frame's definition
    cov[3:6, 3:6] += np.eye(3) * 1e-6 ** 2
    cov = 0.5 * (cov + cov.T)
    sig_tilt = float(np.degrees(np.sqrt(max(cov[0, 0], cov[1, 1]))))
    sig_v = float(np.sqrt(np.max(np.diag(cov)[6:9])))
    gv, v0r, _, _ = unpack(th)
    info.update(sigma_tilt_deg=sig_tilt, sigma_v_mps=sig_v, g_I0=gv, v0_I0=v0r, inliers=int(M))
    z_bias = float(max(np.max(np.abs(th[5:8] - bg0)) / cfg.sigma_bg, np.max(np.abs(th[8:11] - ba0)) / cfg.sigma_ba))
    info["bias_prior_sigmas"] = z_bias
    if z_bias > cfg.max_bias_sigmas:
        # the data pulled a bias far out of its prior: a wrong minimum (low parallax or
        # excitation), not a plausible device
        return _reject(f"bias {z_bias:.1f} sigma from its prior (> {cfg.max_bias_sigmas})", **info)
    if sig_tilt > cfg.max_sigma_tilt_deg:
        return _reject(f"tilt sigma {sig_tilt:.2f} deg (> {cfg.max_sigma_tilt_deg})", **info)
    if sig_v > cfg.max_sigma_v_mps:
        return _reject(f"velocity sigma {sig_v:.3f} m/s (> {cfg.max_sigma_v_mps})", **info)
    return DynamicInitResult(True, "", float(times[-1]), R, v, bg, ba, cov, info)


def _jacobian(residual, th, r0, obs_f):
    """Forward-difference Jacobian (rows of r0, len(th)) of the refinement's residual: the 11
    global columns one by one, the features' in three evaluations (an observation's two
    rows depend on its own feature only: all features' x, then y, then z move together)."""
    n = len(th)
    J = np.zeros((len(r0), n))
    for i in range(11):
        h = 1e-7 * max(1.0, abs(th[i]))
        d = th.copy()
        d[i] += h
        J[:, i] = (residual(d) - r0) / h
    M2 = 2 * len(obs_f)
    rows = np.arange(M2)
    f2 = np.repeat(np.asarray(obs_f), 2)
    for c in range(3):
        h = 1e-7 * max(1.0, float(np.max(np.abs(th[11 + c::3])))) if n > 11 else 1e-7
        d = th.copy()
        d[11 + c::3] += h
        J[rows, 11 + 3 * f2 + c] = (residual(d)[:M2] - r0[:M2]) / h
    return J


def _levenberg_marquardt(residual, th, obs_f, F, huber: float | None, iters: int):
    """Levenberg-Marquardt (Nielsen's damping, diagonal scaling) on sum rho(|r_obs|) +
    |r_prior|^2 with Huber's rho at ``huber`` sigma (None: least squares), dense normal
    equations (11 + 3F unknowns). Returns the parameters."""
    M = len(obs_f)

    def weights(r):
        w = np.ones(len(r))
        if huber is not None:
            e = np.linalg.norm(r[:2 * M].reshape(-1, 2), axis=1)
            w[:2 * M] = np.repeat(np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12)), 2)
        return w

    def cost(r):
        if huber is None:
            return float(r @ r)
        e = np.linalg.norm(r[:2 * M].reshape(-1, 2), axis=1)
        rho = np.where(e <= huber, e * e, 2.0 * huber * e - huber * huber)
        return float(np.sum(rho) + r[2 * M:] @ r[2 * M:])

    r = residual(th)
    c = cost(r)
    lam, nu = 1e-4, 2.0
    for _ in range(iters):
        J = _jacobian(residual, th, r, obs_f)
        w = weights(r)
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        D = np.maximum(np.diag(A), 1e-12)
        while True:
            try:
                step = -np.linalg.solve(A + lam * np.diag(D), g)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                th_new = th + step
                r_new = residual(th_new)
                c_new = cost(r_new)
                if c_new < c:
                    break
            lam *= nu
            nu *= 2.0
            if lam > 1e8:
                return th
        rel = (c - c_new) / max(c, 1e-30)
        th, r, c = th_new, r_new, c_new
        lam, nu = max(lam / 3.0, 1e-9), 2.0
        if rel < 1e-9 or np.linalg.norm(step) < 1e-10 * (1.0 + np.linalg.norm(th)):
            break
    return th


__all__ = ["DynamicInitConfig", "DynamicInitResult", "dynamic_initialize", "preintegrate",
           "solve_constrained_gravity"]
