"""The estimator state and the ONE owner of its covariance (OpenVINS State/StateHelper).

Every variable (IMU, calibration, clone, SLAM feature) has a slot ``[idx, idx+size)`` in
the error state.  Updaters hand over ``(H_order, H, r, R)``; only the functions here touch
``P``: propagation (eq 9), EKF update, clone augmentation, marginalization, and
invertible feature initialization.  P is kept symmetric and a failed PSD check raises.

Error convention (zenvio.sensors, core/sensors.py): orientation LEFT/global,
R_ItoG = Exp(dtheta) R_ItoG_hat; IMU block [dtheta, dp, dv, dbg, dba] (15);
clone [dtheta, dp] (6); SLAM feature global XYZ dp_F (3); extrinsics
R_CtoI = Exp(dphi) R_CtoI_hat (phi in I), dp_CinI (6); time offset dt_d (1);
camera intrinsics zeta = (fx, fy, cx, cy, k1, k2, p1, p2) additive (8), kept in
``State.camera`` (a CameraModel) when calibrated online.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

from zenvio.agent.estimator.camera import camera_from_intrinsics, intrinsics_vector
from zenvio.geometry.so3 import exp_so3


class CovarianceError(RuntimeError):
    """The covariance lost symmetry / positive semi-definiteness."""


@dataclass(eq=False)
class Var:
    """One state variable's slot in the error state."""

    kind: str
    size: int
    idx: int = -1
    key: object = None


@dataclass
class ImuState:
    R_ItoG: np.ndarray
    p_IinG: np.ndarray
    v_IinG: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    # First estimates (FEJ): the values before the latest update, used by Phi.
    R_fej: np.ndarray = None
    p_fej: np.ndarray = None
    v_fej: np.ndarray = None

    def __post_init__(self):
        if self.R_fej is None:
            self.set_fej()

    def set_fej(self) -> None:
        self.R_fej = self.R_ItoG.copy()
        self.p_fej = self.p_IinG.copy()
        self.v_fej = self.v_IinG.copy()


@dataclass
class Clone:
    """IMU pose at a camera time; FEJ = the value when cloned."""

    t: float
    R_ItoG: np.ndarray
    p_IinG: np.ndarray
    var: Var
    R_fej: np.ndarray = None
    p_fej: np.ndarray = None


@dataclass
class SlamFeature:
    """Global-XYZ SLAM feature; FEJ = the triangulated value at initialization."""

    track_id: int
    p_FinG: np.ndarray
    var: Var
    p_fej: np.ndarray = None
    last_seen: float = 0.0
    n_rejected: int = 0          # consecutive gated-out updates


@dataclass
class State:
    t: float
    imu: ImuState
    R_CtoI: np.ndarray
    p_CinI: np.ndarray
    time_offset: float
    imu_var: Var = field(default_factory=lambda: Var("imu", 15))
    extr_var: Var | None = None
    td_var: Var | None = None
    intr_var: Var | None = None
    camera: object = None                             # CameraModel estimate (intrinsics on)
    pixel_sigma: float = 1.0                          # px, whitens the intrinsics Jacobian
    clones: dict = field(default_factory=dict)        # t -> Clone (insertion = time order)
    slam: dict = field(default_factory=dict)          # track_id -> SlamFeature
    variables: list = field(default_factory=list)
    P: np.ndarray = None
    # Centralized fusion (zenvio.agent.fusion.centralized_state.JointCovariance): when set, P is a
    # view of this agent's block of a joint covariance over several agents, and the
    # covariance functions below hand their work to that owner (None: single agent).
    joint: object = None

    # ------------------------------------------------------------------ layout
    def reindex(self) -> None:
        idx = 0
        for v in self.variables:
            v.idx = idx
            idx += v.size
        self.n = idx

    def cols(self, order: list[Var]) -> np.ndarray:
        """Error-state column indices of the variables in ``order``."""
        return np.concatenate([np.arange(v.idx, v.idx + v.size) for v in order])

    def clone_list(self) -> list[Clone]:
        return list(self.clones.values())


def make_state(t: float, R_ItoG, p, v, bg, ba, cov15, R_CtoI, p_CinI, time_offset,
               calib_extrinsics=False, calib_time_offset=False, sig_rot=0.005, sig_pos=0.01,
               sig_td=0.005, calib_intrinsics=False, camera=None,
               sig_intrinsics=(1.0, 1.0, 1.0, 1.0, 0.005, 0.005, 0.001, 0.001),
               pixel_sigma=1.0) -> State:
    """A state with only the IMU (and optional calibration) variables.

    calib_intrinsics needs ``camera`` (CameraModel, the initial zeta); sig_intrinsics (8,)
    prior sigmas of (fx, fy, cx, cy [px], k1, k2, p1, p2).
    """
    imu = ImuState(np.array(R_ItoG, float), np.array(p, float), np.array(v, float),
                   np.array(bg, float), np.array(ba, float))
    st = State(t=t, imu=imu, R_CtoI=np.array(R_CtoI, float), p_CinI=np.array(p_CinI, float),
               time_offset=float(time_offset), pixel_sigma=float(pixel_sigma))
    st.variables = [st.imu_var]
    diag = []
    if calib_extrinsics:
        st.extr_var = Var("extrinsics", 6)
        st.variables.append(st.extr_var)
        diag += [sig_rot ** 2] * 3 + [sig_pos ** 2] * 3
    if calib_time_offset:
        st.td_var = Var("time_offset", 1)
        st.variables.append(st.td_var)
        diag += [sig_td ** 2]
    if calib_intrinsics:
        if camera is None:
            raise ValueError("calib_intrinsics needs the initial camera model")
        st.intr_var = Var("intrinsics", 8)
        st.variables.append(st.intr_var)
        st.camera = camera
        diag += [float(s) ** 2 for s in sig_intrinsics]
    st.reindex()
    P = np.zeros((st.n, st.n))
    P[:15, :15] = np.asarray(cov15, float)
    if diag:
        P[15:, 15:] = np.diag(diag)
    st.P = 0.5 * (P + P.T)
    return st


# ---------------------------------------------------------------------- propagation
def propagate_covariance_inplace(st: State, Phi: np.ndarray, Q: np.ndarray) -> None:
    """Eq (9) on the IMU block: P_II <- Phi P_II Phi^T + Q, P_Ix <- Phi P_Ix."""
    if st.joint is not None:
        return st.joint.propagate_covariance_inplace(st, Phi, Q)
    P = st.P
    PhiP = Phi @ P[:15, :]
    P[:15, :] = PhiP
    P[:, :15] = PhiP.T
    P[:15, :15] = PhiP[:, :15] @ Phi.T + Q
    _symmetrize_inplace(P)


def _symmetrize_inplace(P: np.ndarray) -> None:
    P += P.T
    P *= 0.5


def check_psd(P: np.ndarray, where: str) -> None:
    """Raise CovarianceError if P has a non-positive diagonal or non-finite entries."""
    d = np.diag(P)
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        bad = int(np.argmin(np.where(np.isfinite(d), d, -np.inf)))
        raise CovarianceError(f"covariance not PSD after {where}: P[{bad},{bad}]={d[bad]:.3e}")


# ---------------------------------------------------------------------- EKF update
def apply_correction_inplace(st: State, dx: np.ndarray) -> None:
    """x <- x (+) dx for every variable (left/global rotation retraction)."""
    imu = st.imu
    i = st.imu_var.idx
    imu.R_ItoG = exp_so3(dx[i:i + 3]) @ imu.R_ItoG
    imu.p_IinG = imu.p_IinG + dx[i + 3:i + 6]
    imu.v_IinG = imu.v_IinG + dx[i + 6:i + 9]
    imu.bg = imu.bg + dx[i + 9:i + 12]
    imu.ba = imu.ba + dx[i + 12:i + 15]
    if st.extr_var is not None:
        j = st.extr_var.idx
        st.R_CtoI = exp_so3(dx[j:j + 3]) @ st.R_CtoI
        st.p_CinI = st.p_CinI + dx[j + 3:j + 6]
    if st.td_var is not None:
        st.time_offset += float(dx[st.td_var.idx])
    if st.intr_var is not None:
        j = st.intr_var.idx
        st.camera = camera_from_intrinsics(st.camera, intrinsics_vector(st.camera) + dx[j:j + 8])
    if st.clones:
        cl = list(st.clones.values())
        idx = np.array([c.var.idx for c in cl])
        d = dx[idx[:, None] + np.arange(6)]                 # (C,6), one batched Exp
        E = exp_so3(d[:, :3])
        for k, c in enumerate(cl):
            c.R_ItoG = E[k] @ c.R_ItoG
            c.p_IinG = c.p_IinG + d[k, 3:]
    for f in st.slam.values():
        j = f.var.idx
        f.p_FinG = f.p_FinG + dx[j:j + 3]


def ekf_factors(P: np.ndarray, cols: np.ndarray, H: np.ndarray, r: np.ndarray,
                R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The EKF update of covariance P (n, n) by H (m, len(cols)) over P's columns
    ``cols``, r (m,), R (m, m) or None for unit (whitened) noise, as A (m, n) and
    dx (n,): with S = H P H^T + R = L L^T and A = L^-1 (P H^T)^T, the update is
    P <- P - A^T A and x <- x + dx (dx = A^T L^-1 r = K r). P is not changed here."""

    PHt = P[:, cols] @ H.T                       # (n, m)
    S = H @ PHt[cols, :]
    if R is None:
        S.flat[::len(S) + 1] += 1.0
    else:
        S += R
    S = 0.5 * (S + S.T)
    L = np.linalg.cholesky(S)
    A = solve_triangular(L, PHt.T, lower=True, check_finite=False)
    w = solve_triangular(L, r, lower=True, check_finite=False)
    return A, A.T @ w


def ekf_update_inplace(st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray,
                       R: np.ndarray | None = None) -> None:
    """Standard EKF update with the Jacobian over the variables in ``H_order``.

    H (m, sum sizes), r (m,), R (m, m) or None for unit (whitened) noise.
    """
    if st.joint is not None:
        return st.joint.ekf_update_inplace(st, H_order, H, r, R)
    P = st.P
    A, dx = ekf_factors(P, st.cols(H_order), H, r, R)
    P -= A.T @ A
    _symmetrize_inplace(P)
    check_psd(P, "EKF update")
    apply_correction_inplace(st, dx)


def chi2_value(st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray) -> float:
    """r^T (H P H^T + I)^-1 r for whitened measurements."""
    cols = st.cols(H_order)
    S = H @ st.P[np.ix_(cols, cols)] @ H.T
    S.flat[::len(S) + 1] += 1.0
    try:
        return float(r @ np.linalg.solve(S, r))
    except np.linalg.LinAlgError:
        return np.inf


# ---------------------------------------------------------------------- clones
def clone_jacobian(st: State, omega_G: np.ndarray | None = None) -> np.ndarray:
    """(6, n) Jacobian of a new clone's error [dtheta, dp] in the current error state:
    the IMU pose, plus omega_G / v on t_d with an online time offset."""
    J = np.zeros((6, st.n))
    i = st.imu_var.idx
    J[:, i:i + 6] = np.eye(6)
    if st.td_var is not None and omega_G is not None:
        J[0:3, st.td_var.idx] = omega_G
        J[3:6, st.td_var.idx] = st.imu.v_IinG
    return J


def augment_clone_inplace(st: State, t: float, omega_G: np.ndarray | None = None) -> Clone:
    """Clone the current IMU pose (stochastic cloning).

    With an online time offset the clone also depends on t_d:
    dtheta_c = dtheta + omega_G dt_d, dp_c = dp + v dt_d (pose at t_cam + t_d).
    """
    if st.joint is not None:
        return st.joint.augment_clone_inplace(st, t, omega_G)
    n = st.n
    J = clone_jacobian(st, omega_G)
    P = st.P
    JP = J @ P
    Pn = np.empty((n + 6, n + 6))
    Pn[:n, :n] = P
    Pn[n:, :n] = JP
    Pn[:n, n:] = JP.T
    Pn[n:, n:] = JP @ J.T
    var = Var("clone", 6, n, key=t)
    st.variables.append(var)
    st.reindex()
    st.P = Pn
    _symmetrize_inplace(st.P)
    c = Clone(t, st.imu.R_ItoG.copy(), st.imu.p_IinG.copy(), var,
              st.imu.R_ItoG.copy(), st.imu.p_IinG.copy())
    st.clones[t] = c
    return c


def marginalize_inplace(st: State, var: Var) -> None:
    """Drop a variable: delete its rows and columns of P (exact marginal)."""
    if st.joint is not None:
        return st.joint.marginalize_inplace(st, var)
    keep = np.ones(st.n, bool)
    keep[var.idx:var.idx + var.size] = False
    st.P = np.ascontiguousarray(st.P[np.ix_(keep, keep)])
    st.variables.remove(var)
    st.reindex()
    if var.kind == "clone":
        del st.clones[var.key]
    elif var.kind == "slam":
        del st.slam[var.key]


# ---------------------------------------------------------------------- features
def initialize_invertible_inplace(st: State, new_var: Var, H_order: list[Var],
                                  H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> None:
    """Add a variable f from a measurement r = H_x x~ + H_f f~ + n with square H_f.

    (OpenVINS StateHelper::initialize_invertible, unit noise): f~ = H_f^-1 (r - H_x x~ - n),
    P_ff = H_f^-1 (H_x P H_x^T + I) H_f^-T, P_fx = -H_f^-1 H_x P_x.  The caller has already
    set the feature estimate so that r is the residual at the new estimate (r ~ 0).
    """
    if st.joint is not None:
        return st.joint.initialize_invertible_inplace(st, new_var, H_order, H_x, H_f, r)
    cols = st.cols(H_order)
    P = st.P
    n = st.n
    Hinv = np.linalg.inv(H_f)
    M = H_x @ P[cols, :]                         # (3, n)
    Pfx = -Hinv @ M
    S = M[:, cols] @ H_x.T + np.eye(len(r))
    Pff = Hinv @ S @ Hinv.T
    Pn = np.empty((n + new_var.size, n + new_var.size))
    Pn[:n, :n] = P
    Pn[n:, :n] = Pfx
    Pn[:n, n:] = Pfx.T
    Pn[n:, n:] = Pff
    new_var.idx = n
    st.variables.append(new_var)
    st.reindex()
    st.P = Pn
    _symmetrize_inplace(st.P)
    check_psd(st.P, "feature initialization")
