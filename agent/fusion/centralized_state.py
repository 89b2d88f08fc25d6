"""The joint covariance of the centralized references (CI-VIO §V, ``ce-*``): one owner.

Several agents' estimator States (IMU, clones, SLAM features, calibration) form one
joint error state x = [x_1; ...; x_L] with ONE covariance P, cross-covariances included
(the state the paper's centralized filter estimates, §III "in the centralized formulation
this is the state that we jointly estimate along with the cross-covariance terms").

Layout: agent k owns the rows/columns ``[off_k, off_k + cap_k)``; its n_k live variables
sit at the start of that block in its own State order (``Var.idx`` stays local), the rest
is zero padding, so clones and SLAM features come and go without reallocating P
(a variable is added in the padding; a marginalized one shifts only the agent's later
rows). Padding rows are zero, so full-width products leave them zero.

Each attached State gets ``st.joint = self`` and ``st.P`` = a VIEW of its diagonal block,
so every read the estimator does (gating, pose covariance, shares) sees the joint
marginal; zenvio.agent.estimator.state hands each covariance operation on such a State to the
method of the same name here:

- propagation (eq 9) acts on the agent's IMU rows across ALL columns (P_Ix <- Phi P_Ix
  for x in every agent);
- an EKF update over some agents' variables updates the whole P and corrects every
  correlated agent (x_j <- x_j (+) dx_j);
- cloning and invertible feature initialization add rows correlated with everything the
  agent is correlated with; marginalization deletes rows (the exact marginal).
Error conventions are the State's (core/sensors.py: left/global rotation error).
P is kept exactly symmetric by construction (mirror-image row/column writes).
"""
from __future__ import annotations

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.state import Clone, State, Var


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
        self.P = np.zeros((0, 0))
        self._slot: dict[int, int] = {}
        self.updates = 0            # EKF updates applied (diagnostics)

    # ------------------------------------------------------------------ layout
    def attach(self, st: State, capacity: int | None = None) -> int:
        """Add an agent's State (its covariance becomes a block, uncorrelated with the
        others: independent priors). capacity: rows reserved (default n + margin).
        Returns the agent's slot k."""
        if st.joint is not None:
            raise ValueError("state is already part of a joint covariance")
        k = len(self.states)
        cap = max(int(capacity or 0), st.n + self.margin)
        N = self.P.shape[0]
        Pn = np.zeros((N + cap, N + cap))
        Pn[:N, :N] = self.P
        Pn[N:N + st.n, N:N + st.n] = st.P
        self.P = Pn
        self.states.append(st)
        self.off.append(N)
        self.cap.append(cap)
        self._slot[id(st)] = k
        st.joint = self
        self._refresh_all()
        return k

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

    def _refresh(self, k: int) -> None:
        st, o = self.states[k], self.off[k]
        st.P = self.P[o:o + st.n, o:o + st.n]

    def _refresh_all(self) -> None:
        for k in range(len(self.states)):
            self._refresh(k)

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
        self._refresh_all()

    def _check_psd(self, where: str, ks=None) -> None:
        for k in (range(len(self.states)) if ks is None else ks):
            o, n = self.off[k], self.states[k].n
            d = np.diagonal(self.P)[o:o + n]
            if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
                bad = int(np.argmin(np.where(np.isfinite(d), d, -np.inf)))
                raise sh.CovarianceError(f"joint covariance not PSD after {where}: agent slot {k}, "
                                         f"P[{bad},{bad}]={d[bad]:.3e}")

    # ------------------------------------------------------------------ propagation
    def propagate_covariance_inplace(self, st: State, Phi: np.ndarray, Q: np.ndarray) -> None:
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
                           R: np.ndarray | None = None) -> None:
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
        A, dx = sh.ekf_factors(P, cols, H, r, R)                          # A (m, N)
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
                sh.apply_correction_inplace(s, d)
        self.updates += 1
        return dx

    # ------------------------------------------------------------------ clones
    def augment_clone_inplace(self, st: State, t: float, omega_G: np.ndarray | None = None) -> Clone:
        """Stochastic cloning (state.augment_clone_inplace) into the agent's padding."""
        k = self.slot(st)
        self._reserve(k, 6)
        n = st.n
        o = self.off[k]
        J = sh.clone_jacobian(st, omega_G)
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
        self._refresh(k)
        c = Clone(t, st.imu.R_ItoG.copy(), st.imu.p_IinG.copy(), var,
                  st.imu.R_ItoG.copy(), st.imu.p_IinG.copy())
        st.clones[t] = c
        return c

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
        st.variables.remove(var)
        st.reindex()
        self._refresh(k)
        if var.kind == "clone":
            del st.clones[var.key]
        elif var.kind == "slam":
            del st.slam[var.key]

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
        Hinv = np.linalg.inv(H_f)
        M = H_x @ P[cols, :]                        # (3, N)
        Pfx = -Hinv @ M
        S = M[:, cols] @ H_x.T + np.eye(len(r))
        Pff = Hinv @ S @ Hinv.T
        new = slice(o + n, o + n + new_var.size)
        P[new, :] = Pfx
        P[:, new] = Pfx.T
        P[new, new] = 0.5 * (Pff + Pff.T)
        new_var.idx = n
        st.variables.append(new_var)
        st.reindex()
        self._refresh(k)
        self._check_psd("feature initialization", [k])
