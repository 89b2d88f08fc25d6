"""Covariance-intersection EKF update and the nullspace projections of CI-VIO §IV-C/D/E.

Pure linear algebra on numpy arrays; the estimator's covariance owner applies the result.
Robot ``i`` (this agent) updates only its own state x_i and auto-covariance P_ii; the
other robots' states x_o enter the measurement, and their unknown cross-correlations with
x_i are bounded by covariance intersection (eq 19):

    Diag(P_ii / w_i, P_11 / w_1, ..., P_LL / w_L) >= P,   w > 0, sum(w) = 1.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize


@dataclass(frozen=True)
class OtherRobot:
    """One other robot's part of a measurement: H_o (m, n_o) and its covariance P_oo (n_o, n_o)."""

    H: np.ndarray
    P: np.ndarray


def innovation_covariance(P_ii, H_i, others: list[OtherRobot], R, weights) -> np.ndarray:
    """S (m, m) of eq 22: sum_o H_o P_oo H_o^T / w_o + R.  weights[0] is w_i."""
    S = (H_i @ P_ii @ H_i.T) / weights[0] + R
    for w, other in zip(weights[1:], others):
        # Rows of features this robot did not see are zero in H_o: its term is nonzero on
        # the (rows, rows) block of the others only.
        rows = np.flatnonzero(np.any(other.H != 0.0, axis=1))
        if len(rows) == len(S):
            S = S + (other.H @ other.P @ other.H.T) / w
        elif len(rows):
            H = other.H[rows]
            S[np.ix_(rows, rows)] += (H @ other.P @ H.T) / w
    return 0.5 * (S + S.T)


def ci_ekf_update(P_ii, H_i, others: list[OtherRobot], r, R, weights, cols=None):
    """The CI-EKF update of robot i (eqs 20–22).

    P_ii (n, n), H_i (m, n), r (m,), R (m, m), weights (1 + L,) with weights[0] = w_i.
    cols: if given, H_i is (m, len(cols)) over those columns of the state (the others'
    columns of H_i are zero; the products then skip them).
    Returns (dx_i (n,), P_ii_post (n, n)).
    """
    weights = np.asarray(weights, dtype=float)
    if weights.shape != (1 + len(others),) or np.any(weights <= 0) or abs(weights.sum() - 1) > 1e-9:
        raise ValueError(f"CI weights must be positive, one per robot, and sum to 1: {weights}")
    P_scaled = P_ii / weights[0]
    if cols is None:
        S = innovation_covariance(P_ii, H_i, others, R, weights)
        PHt = P_scaled @ H_i.T
    else:
        cols = np.asarray(cols)
        S = innovation_covariance(P_ii[np.ix_(cols, cols)], H_i, others, R, weights)
        PHt = P_scaled[:, cols] @ H_i.T
    cho = scipy.linalg.cho_factor(S)
    K = scipy.linalg.cho_solve(cho, PHt.T).T  # (n, m) = P H^T S^-1 / w_i
    dx = K @ r  # eq 20
    # Joseph-like symmetric form of eq 21: P/w - (P/w) H^T S^-1 H (P/w).
    P_post = P_scaled - K @ PHt.T
    return dx, 0.5 * (P_post + P_post.T)


def fixed_weights(n_others: int, w_other: float = 0.001) -> np.ndarray:
    """The paper's fixed weights (§V): each other robot w_o, this robot 1 - L w_o."""
    if n_others * w_other >= 1.0:
        raise ValueError(f"{n_others} other robots at weight {w_other} leave no weight for this robot")
    return np.array([1.0 - n_others * w_other] + [w_other] * n_others)


class _WeightCost:
    """The CI posterior cost of eq 21 as a function of the weights, on (m, m) matrices only.

    With P~ = P_ii / w_0, S(w) = H_i P_ii H_i^T / w_0 + sum_l A_l / w_l + R and
    A_l = H_l P_ll H_l^T (eq 22), the posterior P~ - P~ H_i^T S^-1 H_i P~ has
      trace  = tr(P_ii) / w_0 - tr(S^-1 M) / w_0^2,          M = H_i P_ii^2 H_i^T,
      logdet = logdet P_ii - n log w_0 + logdet S_o - logdet S,  S_o = S - H_i P_ii H_i^T / w_0
    (matrix determinant lemma), so one evaluation costs an (m, m) Cholesky instead of the
    (n, n) posterior. value_and_grad gives the cost and its gradient in the weights.
    """

    def __init__(self, P_ii, H_i, others: list[OtherRobot], R, criterion: str) -> None:
        PHt = P_ii @ H_i.T
        self.n = P_ii.shape[0]
        self.criterion = criterion
        self.A = [H_i @ PHt] + [o.H @ o.P @ o.H.T for o in others]
        self.M = PHt.T @ PHt
        self.trP = float(np.trace(P_ii))
        self.R = np.asarray(R, dtype=float)

    def value_and_grad(self, w: np.ndarray) -> tuple[float, np.ndarray]:
        S = self.R + sum(A / wl for A, wl in zip(self.A, w))
        try:
            cS = scipy.linalg.cho_factor(S)
        except np.linalg.LinAlgError:
            return np.inf, np.zeros(len(w))
        w0 = w[0]
        g = np.zeros(len(w))
        if self.criterion == "trace":
            SiM = scipy.linalg.cho_solve(cS, self.M)
            t = float(np.trace(SiM))
            X = scipy.linalg.cho_solve(cS, SiM.T)  # S^-1 M S^-1 (symmetric)
            # d tr(S^-1 M) / d w_l = tr(A_l X) / w_l^2
            dt = np.array([float(np.sum(A * X)) for A in self.A]) / w**2
            g[0] = -self.trP / w0**2 + 2.0 * t / w0**3
            g -= dt / w0**2
            return self.trP / w0 - t / w0**2, g
        S_o = S - self.A[0] / w0
        try:
            cSo = scipy.linalg.cho_factor(S_o)
        except np.linalg.LinAlgError:
            return np.inf, g
        logdet = lambda c: 2.0 * float(np.sum(np.log(np.diag(c[0]))))
        val = -self.n * np.log(w0) + logdet(cSo) - logdet(cS)
        trS = np.array([float(np.sum(scipy.linalg.cho_solve(cS, A).diagonal())) for A in self.A])
        trSo = np.array([0.0] + [float(np.sum(scipy.linalg.cho_solve(cSo, A).diagonal())) for A in self.A[1:]])
        g = (trS - trSo) / w**2
        g[0] -= self.n / w0
        return val, g


def optimal_weights(P_ii, H_i, others: list[OtherRobot], R, criterion: str = "trace",
                    start: np.ndarray | None = None) -> np.ndarray:
    """CI weights minimizing the trace or log-determinant of P_ii,k|k ([24], §IV-C.1).

    Weights live on the simplex, w = softmax([0, z]); L-BFGS-B on z with the analytic
    gradient of _WeightCost, started from ``start`` (default: equal weights) and never
    returning weights worse than that start.
    """
    if criterion not in ("trace", "det"):
        raise ValueError(f"criterion must be 'trace' or 'det', got {criterion!r}")
    n = 1 + len(others)
    if n == 1:
        return np.ones(1)
    cost = _WeightCost(P_ii, H_i, others, R, criterion)

    def weights_of(z):
        logits = np.concatenate([[0.0], z])
        w = np.exp(logits - logits.max())
        return w / w.sum()

    def fun(z):
        w = weights_of(z)
        f, g = cost.value_and_grad(w)
        return f, w[1:] * (g[1:] - g @ w)  # chain rule through the softmax (z_0 = 0 fixed)

    w_start = np.full(n, 1.0 / n) if start is None else np.asarray(start, float)
    z0 = np.log(w_start[1:] / w_start[0])
    res = scipy.optimize.minimize(fun, z0, jac=True, method="L-BFGS-B", bounds=[(-25.0, 25.0)] * (n - 1))
    return weights_of(res.x) if res.fun <= fun(z0)[0] else w_start


def left_nullspace_split(H_f: np.ndarray):
    """Q1 (m, r), Q2 (m, m - r), U (r, k) with H_f = [Q1 Q2] [U; 0] (full QR, rank r = k)."""
    Q, U = scipy.linalg.qr(H_f, mode="full")
    k = H_f.shape[1]
    return Q[:, :k], Q[:, k:], U[:k]


@dataclass
class SplitSystem:
    """Result of the split projection (eqs 23–24).

    joint: (H_x_i (p, n_i), H_x_others list of (p, n_o), r (p,)) — depends on x_i and the others,
        feature eliminated by the second nullspace projection; goes to the CI-EKF update.
    own: (H_x_i (q, n_i), r (q,)) — depends on x_i alone; a standard EKF update.
    Noise stays isotropic (orthonormal projections), sigma^2 I in both.
    """

    joint_H_i: np.ndarray
    joint_H_others: list[np.ndarray]
    joint_r: np.ndarray
    own_H_i: np.ndarray
    own_r: np.ndarray


def split_projection(H_x_i, H_f_i, r_i, others: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> SplitSystem:
    """The proposed projection of §IV-D.

    H_x_i (m_i, n_i), H_f_i (m_i, 3), r_i (m_i,): this robot's rows of eq 23;
    others: per other robot (H_x_o (m_o, n_o), H_f_o (m_o, 3), r_o (m_o,)).
    Each robot's rows are projected onto the range and left nullspace of its own feature
    Jacobian; the other robots' nullspace rows are dropped (they do not involve x_i, and
    without cross-covariances they cannot update it); the stacked range rows
    [U_i; U_o...] are projected once more onto the left nullspace of that (small) stack.
    Requires every other robot's observations to constrain the feature (m_o >= 3).
    """
    Q1, Q2, U_i = left_nullspace_split(H_f_i)
    own_H, own_r = Q2.T @ H_x_i, Q2.T @ r_i  # eq 24, second equation
    rows_H_i = [Q1.T @ H_x_i]
    rows_r = [Q1.T @ r_i]
    rows_U = [U_i]
    rows_H_o = []
    for H_x_o, H_f_o, r_o in others:
        Q1o, _, U_o = left_nullspace_split(H_f_o)
        rows_H_o.append(Q1o.T @ H_x_o)
        rows_r.append(Q1o.T @ r_o)
        rows_U.append(U_o)
    U = np.vstack(rows_U)  # (3 (1 + L), 3)
    _, N, _ = left_nullspace_split(U)  # second projection, on a 3(1+L) x 3 matrix only
    sizes = [3] * (1 + len(others))
    offsets = np.cumsum([0] + sizes)
    # Block structure: robot l's range rows occupy rows offsets[l]:offsets[l+1] of the stack.
    H_i_stack = np.zeros((offsets[-1], H_x_i.shape[1]))
    H_i_stack[: offsets[1]] = rows_H_i[0]
    joint_H_i = N.T @ H_i_stack
    joint_H_others = []
    for l, H_o in enumerate(rows_H_o, start=1):
        stack = np.zeros((offsets[-1], H_o.shape[1]))
        stack[offsets[l] : offsets[l + 1]] = H_o
        joint_H_others.append(N.T @ stack)
    joint_r = N.T @ np.concatenate(rows_r)
    return SplitSystem(joint_H_i, joint_H_others, joint_r, own_H, own_r)


def combined_projection(H_x_i, H_f_i, r_i, others):
    """The naive "combined" projection (Table V baseline): one nullspace of the stacked H_f.

    Returns (H_i (p, n_i), [H_o (p, n_o)], r (p,)), every row possibly involving all robots.
    """
    H_f = np.vstack([H_f_i] + [o[1] for o in others])
    _, N, _ = left_nullspace_split(H_f)
    m_i = H_x_i.shape[0]
    blocks_H = []
    offset = m_i
    total = H_f.shape[0]
    H_i_full = np.zeros((total, H_x_i.shape[1]))
    H_i_full[:m_i] = H_x_i
    for H_x_o, H_f_o, _ in others:
        full = np.zeros((total, H_x_o.shape[1]))
        full[offset : offset + H_x_o.shape[0]] = H_x_o
        blocks_H.append(N.T @ full)
        offset += H_x_o.shape[0]
    r = N.T @ np.concatenate([r_i] + [o[2] for o in others])
    return N.T @ H_i_full, blocks_H, r


def feature_constraint(p_fa: np.ndarray, p_fb: np.ndarray):
    """The SLAM-feature constraint of eqs 27–29: p_fa - p_fb = 0.

    Returns (r (3,), H_fa (3, 3), H_fb (3, 3)) with r = 0 - r_c(x_hat) ≈ H_fa dp_fa + H_fb dp_fb.
    """
    r = -(np.asarray(p_fa, float) - np.asarray(p_fb, float))
    return r, np.eye(3), -np.eye(3)


def naive_ekf_update(P_ii, H_i, others: list[OtherRobot], r, R):
    """The naive fusion CI replaces: an EKF on x_i that treats the other robots' estimates
    as independent of x_i (cross-covariances taken as zero, no CI weights).

    Inconsistent once robots have exchanged information (their errors are correlated);
    kept only to show that (tests, bench). Same shapes and returns as ci_ekf_update.
    """
    S = innovation_covariance(P_ii, H_i, others, R, np.ones(1 + len(others)))
    PHt = P_ii @ H_i.T
    cho = scipy.linalg.cho_factor(S)
    K = scipy.linalg.cho_solve(cho, PHt.T).T
    P_post = P_ii - K @ PHt.T
    return K @ r, 0.5 * (P_post + P_post.T)


def split_projection_joint_many(features: list) -> list[tuple[np.ndarray, list[np.ndarray], np.ndarray]]:
    """The joint rows of split_projection (eq 24, first equation) for many features at once.

    features: per feature (H_x_i, H_f_i, r_i, others) as split_projection's arguments.
    Returns per feature (joint_H_i, joint_H_others, joint_r), the same rows as
    split_projection up to an orthonormal change of basis (the range and nullspace bases
    come from the same Householder QR, batched over every robot's H_f in one call), which
    leaves the update and its chi2 unchanged. The own nullspace rows are not formed: the
    estimator's MSCKF already applied them.
    """
    sys_ = [(H, Hf, r) for H_x_i, Hf_i, r_i, others in features for H, Hf, r in [(H_x_i, Hf_i, r_i)] + list(others)]
    m = max(len(s[1]) for s in sys_)
    Hf = np.zeros((len(sys_), m, 3))
    for j, s in enumerate(sys_):
        Hf[j, :len(s[1])] = s[1]
    Q1, U = np.linalg.qr(Hf, mode="reduced")                     # (V, m, 3), (V, 3, 3)
    first = np.cumsum([0] + [1 + len(f[3]) for f in features])[:-1]
    # The left nullspace of each feature's stacked [U_i; U_o...] (3n, 3): one complete QR
    # per group of features with the same number of robots n (a batched QR is the QR of
    # each matrix).
    by_n: dict = {}
    for f, feat in enumerate(features):
        by_n.setdefault(1 + len(feat[3]), []).append(f)
    null = [None] * len(features)
    for n, fs in by_n.items():
        Q, _ = np.linalg.qr(np.stack([U[first[f]:first[f] + n].reshape(3 * n, 3) for f in fs]), mode="complete")
        for f, q in zip(fs, Q):
            null[f] = q[:, 3:]
    out = []
    for f, (H_x_i, _, _, others) in enumerate(features):
        j, n, N = first[f], 1 + len(others), null[f]
        rows_H = [Q1[j + l, :len(s[1])].T @ s[0] for l, s in enumerate(sys_[j:j + n])]
        rows_r = np.concatenate([Q1[j + l, :len(s[1])].T @ s[2] for l, s in enumerate(sys_[j:j + n])])
        out.append((N[:3].T @ rows_H[0], [N[3 * l:3 * l + 3].T @ rows_H[l] for l in range(1, n)], N.T @ rows_r))
    return out
