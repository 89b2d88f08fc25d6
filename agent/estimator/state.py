"""The estimator state and the ONE owner of every covariance (OpenVINS State/StateHelper).

Every variable (IMU, calibration, clone, SLAM feature) has a slot ``[idx, idx+size)`` in
the error state. Only this module reads or writes a covariance matrix; the rest of zenvio
asks through its functions:

- reads: ``covariance`` (the whole P, read-only), ``marginal`` / ``marginal_of`` (over
  columns or variables: a copy), ``marginal_blocks`` (a block per row of an index array),
  ``chi2_value``;
- writes: ``propagate_covariance_inplace`` (eq 9), ``ekf_update_inplace`` (updaters hand
  over ``(H_order, H, r, R)``), ``apply_update_inplace`` (a posterior computed from P
  elsewhere: the CI-EKF of zenvio.agent.fusion.ci), ``augment_clone_inplace``,
  ``marginalize_inplace``, ``initialize_invertible_inplace``.

Where the matrix lives is the State's covariance store (``State.cov``, a CovarianceStore):
a ``DenseCovariance`` of its own, or its block of a ``JointCovariance`` over several agents
(the centralized references, ce-*), which implements the same operations on the joint
matrix. Both are here: no other module writes a covariance. P is kept symmetric and a
failed PSD check raises.

Error convention (zenvio.sensors, core/sensors.py): orientation LEFT/global,
R_ItoG = Exp(dtheta) R_ItoG_hat; IMU block [dtheta, dp, dv, dbg, dba] (15);
clone [dtheta, dp] (6); SLAM feature global XYZ dp_F (3); extrinsics
R_CtoI = Exp(dphi) R_CtoI_hat (phi in I), dp_CinI (6); time offset dt_d (1);
camera intrinsics zeta = (fx, fy, cx, cy, k1, k2, p1, p2) additive (8), kept in
``State.camera`` (a CameraModel) when calibrated online.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.linalg import solve_triangular

from zenvio.geometry.camera import camera_from_intrinsics, intrinsics_vector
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
    # Who holds the covariance: a DenseCovariance of its own, or its block of a
    # JointCovariance (the centralized references). Read and write it through this module.
    cov: CovarianceStore = None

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
    st.cov = DenseCovariance(0.5 * (P + P.T))
    return st


# ---------------------------------------------------------------------- helpers
def _symmetrize_inplace(P: np.ndarray) -> None:
    P += P.T
    P *= 0.5


def check_psd(P: np.ndarray, where: str) -> None:
    """Raise CovarianceError if P has a non-positive diagonal or non-finite entries."""
    d = np.diag(P)
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        bad = int(np.argmin(np.where(np.isfinite(d), d, -np.inf)))
        raise CovarianceError(f"covariance not PSD after {where}: P[{bad},{bad}]={d[bad]:.3e}")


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


# ---------------------------------------------------------------------- the store interface
class CovarianceStore(Protocol):
    """What holds a State's covariance. Each method acts on the State's own (n, n) block;
    a store over several States (JointCovariance) carries every cross-covariance along."""

    def matrix(self, st: State) -> np.ndarray: ...
    def propagate_inplace(self, st: State, Phi: np.ndarray, Q: np.ndarray) -> None: ...
    def ekf_update_inplace(self, st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray,
                           R: np.ndarray | None) -> None: ...
    def replace_inplace(self, st: State, P_post: np.ndarray, where: str) -> None: ...
    def augment_clone_inplace(self, st: State, t: float, omega_G: np.ndarray | None) -> Clone: ...
    def marginalize_inplace(self, st: State, var: Var) -> None: ...
    def initialize_invertible_inplace(self, st: State, new_var: Var, H_order: list[Var],
                                      H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> None: ...


# ---------------------------------------------------------------------- reads
def covariance(st: State) -> np.ndarray:
    """The State's whole covariance (n, n), read-only (a view: no copy)."""
    P = st.cov.matrix(st).view()
    P.flags.writeable = False
    return P


def marginal(st: State, cols: np.ndarray) -> np.ndarray:
    """The marginal covariance over error-state columns ``cols`` (len(cols), len(cols)), a copy."""
    return st.cov.matrix(st)[np.ix_(cols, cols)]


def marginal_of(st: State, order: list[Var]) -> np.ndarray:
    """The marginal covariance over the variables in ``order``, in that order (a copy)."""
    return marginal(st, st.cols(order))


def marginal_blocks(st: State, idx: np.ndarray) -> np.ndarray:
    """(F, m, m): row f's block P[idx[f], idx[f]] for idx (F, m) of column indices."""
    return st.cov.matrix(st)[idx[:, :, None], idx[:, None, :]]


def chi2_value(st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray) -> float:
    """r^T (H P H^T + I)^-1 r for whitened measurements."""
    S = H @ marginal_of(st, H_order) @ H.T
    S.flat[::len(S) + 1] += 1.0
    try:
        return float(r @ np.linalg.solve(S, r))
    except np.linalg.LinAlgError:
        return np.inf


# ---------------------------------------------------------------------- writes
def propagate_covariance_inplace(st: State, Phi: np.ndarray, Q: np.ndarray) -> None:
    """Eq (9) on the IMU block: P_II <- Phi P_II Phi^T + Q, P_Ix <- Phi P_Ix."""
    st.cov.propagate_inplace(st, Phi, Q)


def ekf_update_inplace(st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray,
                       R: np.ndarray | None = None) -> None:
    """Standard EKF update with the Jacobian over the variables in ``H_order``.

    H (m, sum sizes), r (m,), R (m, m) or None for unit (whitened) noise.
    """
    st.cov.ekf_update_inplace(st, H_order, H, r, R)


def apply_update_inplace(st: State, dx: np.ndarray, P_post: np.ndarray, where: str) -> None:
    """An update computed elsewhere from ``covariance(st)``: P <- P_post (n, n, checked),
    then x <- x (+) dx (n,). ``where`` names it in a failed check."""
    st.cov.replace_inplace(st, P_post, where)
    apply_correction_inplace(st, dx)


def augment_clone_inplace(st: State, t: float, omega_G: np.ndarray | None = None) -> Clone:
    """Clone the current IMU pose (stochastic cloning).

    With an online time offset the clone also depends on t_d:
    dtheta_c = dtheta + omega_G dt_d, dp_c = dp + v dt_d (pose at t_cam + t_d).
    """
    return st.cov.augment_clone_inplace(st, t, omega_G)


def marginalize_inplace(st: State, var: Var) -> None:
    """Drop a variable: delete its rows and columns of P (exact marginal)."""
    st.cov.marginalize_inplace(st, var)


def initialize_invertible_inplace(st: State, new_var: Var, H_order: list[Var],
                                  H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> None:
    """Add a variable f from a measurement r = H_x x~ + H_f f~ + n with square H_f.

    (OpenVINS StateHelper::initialize_invertible, unit noise): f~ = H_f^-1 (r - H_x x~ - n),
    P_ff = H_f^-1 (H_x P H_x^T + I) H_f^-T, P_fx = -H_f^-1 H_x P_x.  The caller has already
    set the feature estimate so that r is the residual at the new estimate (r ~ 0).
    """
    st.cov.initialize_invertible_inplace(st, new_var, H_order, H_x, H_f, r)


def _invertible_blocks(P: np.ndarray, cols: np.ndarray, H_x: np.ndarray, H_f: np.ndarray, m: int):
    """(P_fx (3, N), P_ff (3, 3)) of a feature initialized from r = H_x x~ + H_f f~ + n over
    P's columns ``cols`` (unit noise, m rows): P_fx = -H_f^-1 H_x P_x,
    P_ff = H_f^-1 (H_x P H_x^T + I) H_f^-T."""
    Hinv = np.linalg.inv(H_f)
    M = H_x @ P[cols, :]                         # (3, N)
    S = M[:, cols] @ H_x.T + np.eye(m)
    return -Hinv @ M, Hinv @ S @ Hinv.T


def drop_variable(st: State, var: Var) -> None:
    """The State's bookkeeping of a marginalized variable (its store has dropped the rows)."""
    st.variables.remove(var)
    st.reindex()
    if var.kind == "clone":
        del st.clones[var.key]
    elif var.kind == "slam":
        del st.slam[var.key]


def register_clone(st: State, t: float, var: Var) -> Clone:
    """The State's bookkeeping of a new clone of the current IMU pose (its store has the rows)."""
    c = Clone(t, st.imu.R_ItoG.copy(), st.imu.p_IinG.copy(), var,
              st.imu.R_ItoG.copy(), st.imu.p_IinG.copy())
    st.clones[t] = c
    return c


# ---------------------------------------------------------------------- one agent's covariance
class DenseCovariance:
    """A State's own covariance P (n, n) (every single-agent and distributed estimator)."""

    def __init__(self, P: np.ndarray):
        self.P = P

    def matrix(self, st: State) -> np.ndarray:
        return self.P

    def propagate_inplace(self, st: State, Phi: np.ndarray, Q: np.ndarray) -> None:
        P = self.P
        PhiP = Phi @ P[:15, :]
        P[:15, :] = PhiP
        P[:, :15] = PhiP.T
        P[:15, :15] = PhiP[:, :15] @ Phi.T + Q
        _symmetrize_inplace(P)

    def ekf_update_inplace(self, st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray,
                           R: np.ndarray | None) -> None:
        P = self.P
        A, dx = ekf_factors(P, st.cols(H_order), H, r, R)
        P -= A.T @ A
        _symmetrize_inplace(P)
        check_psd(P, "EKF update")
        apply_correction_inplace(st, dx)

    def replace_inplace(self, st: State, P_post: np.ndarray, where: str) -> None:
        if P_post.shape != (st.n, st.n):
            raise CovarianceError(f"{where}: posterior {P_post.shape} for a state of dimension {st.n}")
        self.P = np.ascontiguousarray(P_post)
        check_psd(self.P, where)

    def augment_clone_inplace(self, st: State, t: float, omega_G: np.ndarray | None) -> Clone:
        n = st.n
        J = clone_jacobian(st, omega_G)
        P = self.P
        JP = J @ P
        Pn = np.empty((n + 6, n + 6))
        Pn[:n, :n] = P
        Pn[n:, :n] = JP
        Pn[:n, n:] = JP.T
        Pn[n:, n:] = JP @ J.T
        var = Var("clone", 6, n, key=t)
        st.variables.append(var)
        st.reindex()
        self.P = Pn
        _symmetrize_inplace(self.P)
        return register_clone(st, t, var)

    def marginalize_inplace(self, st: State, var: Var) -> None:
        keep = np.ones(st.n, bool)
        keep[var.idx:var.idx + var.size] = False
        self.P = np.ascontiguousarray(self.P[np.ix_(keep, keep)])
        drop_variable(st, var)

    def initialize_invertible_inplace(self, st: State, new_var: Var, H_order: list[Var],
                                      H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> None:
        P = self.P
        n = st.n
        Pfx, Pff = _invertible_blocks(P, st.cols(H_order), H_x, H_f, len(r))
        Pn = np.empty((n + new_var.size, n + new_var.size))
        Pn[:n, :n] = P
        Pn[n:, :n] = Pfx
        Pn[:n, n:] = Pfx.T
        Pn[n:, n:] = Pff
        new_var.idx = n
        st.variables.append(new_var)
        st.reindex()
        self.P = Pn
        _symmetrize_inplace(self.P)
        check_psd(self.P, "feature initialization")


# ---------------------------------------------------------------------- several agents' covariance
# The centralized references (CI-VIO §V, ``ce-*``, zenvio.agent.fusion.centralized): several
# agents' States (IMU, clones, SLAM features, calibration) form one joint error state
# x = [x_1; ...; x_L] with ONE covariance P, cross-covariances included (the paper's §III:
# "in the centralized formulation this is the state that we jointly estimate along with the
# cross-covariance terms").
#
# Layout: agent k owns the rows/columns ``[off_k, off_k + cap_k)``; its n_k live variables sit
# at the start of that block in its own State order (``Var.idx`` stays local), the rest is
# zero padding, so clones and SLAM features come and go without reallocating P (a variable is
# added in the padding; a marginalized one shifts only the agent's later rows). Padding rows
# are zero, so full-width products leave them zero. The joint covariance is the
# CovarianceStore of every attached State: a read sees the agent's diagonal block, and
# - propagation (eq 9) acts on the agent's IMU rows across ALL columns (P_Ix <- Phi P_Ix for
#   x in every agent);
# - an EKF update over some agents' variables updates the whole P and corrects every
#   correlated agent (x_j <- x_j (+) dx_j);
# - cloning and invertible feature initialization add rows correlated with everything the
#   agent is correlated with; marginalization deletes rows (the exact marginal).
# P is kept exactly symmetric by construction (mirror-image row/column writes).

class JointCovariance:
    """The one covariance over several agents' States (see module docstring).

    margin: padding (error-state dimensions) kept free per agent beyond its current size.
    """

    def __init__(self, margin: int = 48):
        if margin < 6:
            raise ValueError(f"JointCovariance margin must be >= 6, got {margin}")
        self.margin = int(margin)
        self.states: list[State] = []
        self.off: list[int] = []
        self.cap: list[int] = []
        self.P = np.zeros((0, 0))  # the joint matrix: written only by this class
        self._slot: dict[int, int] = {}
        self.updates = 0            # EKF updates applied (diagnostics)

    # ------------------------------------------------------------------ layout
    def attach(self, st: State, capacity: int | None = None) -> int:
        """Add an agent's State (its covariance becomes a block, uncorrelated with the
        others: independent priors). capacity: rows reserved (default n + margin).
        Returns the agent's slot k."""
        if isinstance(st.cov, JointCovariance):
            raise ValueError("state is already part of a joint covariance")
        k = len(self.states)
        cap = max(int(capacity or 0), st.n + self.margin)
        N = self.P.shape[0]
        Pn = np.zeros((N + cap, N + cap))
        Pn[:N, :N] = self.P
        Pn[N:N + st.n, N:N + st.n] = covariance(st)
        self.P = Pn
        self.states.append(st)
        self.off.append(N)
        self.cap.append(cap)
        self._slot[id(st)] = k
        st.cov = self
        return k

    def holds(self, st: State) -> bool:
        """Whether ``st``'s covariance is part of this joint one."""
        return id(st) in self._slot and st.cov is self

    def slot(self, st: State) -> int:
        try:
            return self._slot[id(st)]
        except KeyError:
            raise ValueError("state is not attached to this joint covariance") from None

    @property
    def dim(self) -> int:
        """Live joint error-state dimension (sum of the agents' n)."""
        return int(sum(st.n for st in self.states))

    def cols(self, st: State, order: list[Var]) -> np.ndarray:
        """Joint column indices of an agent's variables ``order``."""
        return self.off[self.slot(st)] + st.cols(order)

    def block(self, st_a: State, st_b: State) -> np.ndarray:
        """P_ab (n_a, n_b): the (cross-)covariance of two agents' live states (a copy)."""
        a, b = self.slot(st_a), self.slot(st_b)
        oa, ob = self.off[a], self.off[b]
        return self.P[oa:oa + st_a.n, ob:ob + st_b.n].copy()

    def live_cols(self) -> np.ndarray:
        """Joint indices of every agent's live variables, agent after agent."""
        return np.concatenate([np.arange(o, o + st.n) for o, st in zip(self.off, self.states)])

    def dense(self) -> np.ndarray:
        """The joint covariance over live variables only (dim, dim), agent after agent."""
        c = self.live_cols()
        return self.P[np.ix_(c, c)]

    def marginal(self, cols: np.ndarray) -> np.ndarray:
        """The marginal over joint columns ``cols`` (a copy)."""
        return self.P[np.ix_(cols, cols)]

    # ------------------------------------------------------------------ the store of each attached State
    def matrix(self, st: State) -> np.ndarray:
        """Agent st's diagonal block (n, n): a view of the joint matrix."""
        o = self.off[self.slot(st)]
        return self.P[o:o + st.n, o:o + st.n]

    def replace_inplace(self, st: State, P_post: np.ndarray, where: str) -> None:
        raise CovarianceError(f"{where}: a joint covariance takes joint EKF updates only, not a "
                                 "posterior of one agent's block (its cross-covariances would be lost)")

    def _reserve(self, k: int, extra: int) -> None:
        """Make room for ``extra`` more rows in agent k's block (rare: reallocates P)."""
        st = self.states[k]
        if st.n + extra <= self.cap[k]:
            return
        grow = max(extra, self.margin)
        N = self.P.shape[0]
        end = self.off[k] + self.cap[k]
        old = np.arange(N)
        new = old + np.where(old >= end, grow, 0)
        Pn = np.zeros((N + grow, N + grow))
        Pn[np.ix_(new, new)] = self.P
        self.P = Pn
        self.cap[k] += grow
        for j in range(k + 1, len(self.off)):
            self.off[j] += grow

    def _check_psd(self, where: str, ks=None) -> None:
        for k in (range(len(self.states)) if ks is None else ks):
            o, n = self.off[k], self.states[k].n
            d = np.diagonal(self.P)[o:o + n]
            if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
                bad = int(np.argmin(np.where(np.isfinite(d), d, -np.inf)))
                raise CovarianceError(f"joint covariance not PSD after {where}: agent slot {k}, "
                                         f"P[{bad},{bad}]={d[bad]:.3e}")

    # ------------------------------------------------------------------ propagation
    def propagate_inplace(self, st: State, Phi: np.ndarray, Q: np.ndarray) -> None:
        """Eq (9) on agent st's IMU rows of the joint P: P_II <- Phi P_II Phi^T + Q and
        P_Ix <- Phi P_Ix for every x of every agent (cost 15 x 15 x N)."""
        k = self.slot(st)
        g0 = self.off[k] + st.imu_var.idx
        g = slice(g0, g0 + 15)
        P = self.P
        PhiP = Phi @ P[g, :]
        P[g, :] = PhiP
        P[:, g] = PhiP.T
        B = PhiP[:, g] @ Phi.T + Q
        P[g, g] = 0.5 * (B + B.T)

    # ------------------------------------------------------------------ update
    def ekf_update_inplace(self, st: State, H_order: list[Var], H: np.ndarray, r: np.ndarray,
                           R: np.ndarray | None) -> None:
        """One agent's own update (state.ekf_update_inplace), applied to the joint P."""
        self.update_inplace([(st, H_order)], H, r, R)

    def update_inplace(self, parts: list[tuple[State, list[Var]]], H: np.ndarray, r: np.ndarray,
                       R: np.ndarray | None = None) -> np.ndarray:
        """Standard EKF update of the joint state with a Jacobian over several agents'
        variables: H (m, sum of the parts' sizes, in the order of ``parts``), r (m,),
        R (m, m) or None for unit (whitened) noise. Updates all of P (the N^2 m cost
        of the centralized filter) and corrects every agent with a non-zero share of
        dx = P H^T S^-1 r. Returns dx over the padded joint layout (N,)."""
        cols = np.concatenate([self.cols(s, order) for s, order in parts])
        P = self.P
        A, dx = ekf_factors(P, cols, H, r, R)                          # A (m, N)
        # np.dot of a matrix with its own transpose runs BLAS syrk: half the flops of a
        # general product and an exactly symmetric result, so P stays exactly symmetric
        # (every other operation here writes rows and columns as mirror images) without
        # an N^2 symmetrization per update.
        P -= np.dot(A.T, A)
        self._check_psd("joint EKF update")
        for k, s in enumerate(self.states):
            o = self.off[k]
            d = dx[o:o + s.n]
            if np.any(d != 0.0):
                apply_correction_inplace(s, d)
        self.updates += 1
        return dx

    # ------------------------------------------------------------------ clones
    def augment_clone_inplace(self, st: State, t: float, omega_G: np.ndarray | None = None) -> Clone:
        """Stochastic cloning (state.augment_clone_inplace) into the agent's padding."""
        k = self.slot(st)
        self._reserve(k, 6)
        n = st.n
        o = self.off[k]
        J = clone_jacobian(st, omega_G)
        P = self.P
        JP = J @ P[o:o + n, :]                      # (6, N); zero in the new slot
        new = slice(o + n, o + n + 6)
        P[new, :] = JP
        P[:, new] = JP.T
        B = JP[:, o:o + n] @ J.T
        P[new, new] = 0.5 * (B + B.T)
        var = Var("clone", 6, n, key=t)
        st.variables.append(var)
        st.reindex()
        return register_clone(st, t, var)

    def marginalize_inplace(self, st: State, var: Var) -> None:
        """Drop a variable of agent st: delete its rows/columns of the joint P (exact)."""
        k = self.slot(st)
        o, n, m = self.off[k], st.n, var.size
        a = o + var.idx
        b, e = a + m, o + n
        P = self.P
        P[a:e - m, :] = P[b:e, :]                   # numpy buffers overlapping copies
        P[:, a:e - m] = P[:, b:e]
        P[e - m:e, :] = 0.0
        P[:, e - m:e] = 0.0
        drop_variable(st, var)

    # ------------------------------------------------------------------ features
    def initialize_invertible_inplace(self, st: State, new_var: Var, H_order: list[Var],
                                      H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> None:
        """state.initialize_invertible_inplace on the joint P: the new feature is
        correlated with every agent the agent's variables in H_order are correlated with."""
        k = self.slot(st)
        self._reserve(k, new_var.size)
        cols = self.cols(st, H_order)
        n, o = st.n, self.off[k]
        P = self.P
        Pfx, Pff = _invertible_blocks(P, cols, H_x, H_f, len(r))
        new = slice(o + n, o + n + new_var.size)
        P[new, :] = Pfx
        P[:, new] = Pfx.T
        P[new, new] = 0.5 * (Pff + Pff.T)
        new_var.idx = n
        st.variables.append(new_var)
        st.reindex()
        self._check_psd("feature initialization", [k])
