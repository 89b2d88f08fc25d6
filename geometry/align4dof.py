"""4-dof (yaw + translation) alignment between two gravity-aligned frames.

CM paper (Guo et al.) §V-B: given the same physical points expressed in two frames whose
z axes are both aligned with gravity, find yaw ``theta`` and ``p_G2inG1`` such that
``x_G1 = p_G2inG1 + R_z(theta) x_G2`` (eq 26). The yaw comes from the least-squares
problem with a unit-norm constraint on ``w = [cos theta, sin theta]`` (eqs 27-29), solved
in closed form through the quartic of Appendix A (eqs 45-48); the translation from the
mean residual (eq 30). RANSAC (minimal sample: two points) rejects wrong matches.

Both the agent's fusion and the hub's merge use this module; it is the only copy.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def yaw_matrix(theta: float) -> np.ndarray:
    """(3, 3) rotation about z by ``theta`` rad (eq 25)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def solve_unit_norm_lsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin ||A w - b||^2 s.t. ||w|| = 1 for w in R^2 (eq 29) via the quartic (48).

    A (n, 2), b (n,). Returns w (2,). KKT (45)-(46): (AᵀA + λI) w = Aᵀb, wᵀw = 1.
    With S = AᵀA = [[a11, a12], [a12, a22]], c = Aᵀb and adj(λ) the adjugate of S + λI,
    (47) becomes ||adj(λ) c||² = det(S + λI)² (48): a quartic in λ. Every real root gives
    a KKT point; the one with the least cost is the minimum.
    """
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    S = A.T @ A
    c = A.T @ b
    a11, a12, a22 = S[0, 0], S[0, 1], S[1, 1]
    c1, c2 = c
    # adj(λ) c = u λ + v  (component-wise), det(λ) = λ² + tr λ + dt
    u = np.array([c1, c2])
    v = np.array([a22 * c1 - a12 * c2, a11 * c2 - a12 * c1])
    tr = a11 + a22
    dt = a11 * a22 - a12 * a12
    det_poly = np.array([1.0, tr, dt])                       # highest power first
    lhs = np.array([u @ u, 2.0 * (u @ v), v @ v])             # ||uλ + v||²
    quartic = np.polymul(det_poly, det_poly)
    quartic[2:] -= lhs
    roots = np.roots(quartic)
    scale = max(1.0, abs(tr))
    real = roots[np.abs(roots.imag) <= 1e-6 * scale].real
    best_w, best_cost = None, np.inf
    for lam in real:
        M = S + lam * np.eye(2)
        if abs(np.linalg.det(M)) < 1e-12 * scale * scale:
            continue
        w = np.linalg.solve(M, c)
        n = np.linalg.norm(w)
        if n == 0.0:
            continue
        w = w / n  # the root satisfies |w| = 1 up to round-off; renormalize
        cost = float(np.sum((A @ w - b) ** 2))
        if cost < best_cost:
            best_w, best_cost = w, cost
    if best_w is None:
        # c lies in a degenerate direction (e.g. c = 0): every unit w is as good as any
        # other along the smallest-eigenvalue eigenvector of S.
        evals, evecs = np.linalg.eigh(S)
        best_w = evecs[:, 0]
    return best_w


def _yaw_system(x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (2(M-1), 2), b (2(M-1),) of eq 28 from point differences to point 1 (eq 27).

    The z rows of (28) do not involve w (rotation about z), so only x and y rows remain.
    """
    d1 = x1[1:] - x1[0]
    d2 = x2[1:] - x2[0]
    A = np.empty((2 * len(d1), 2))
    A[0::2, 0] = d2[:, 0]
    A[0::2, 1] = -d2[:, 1]
    A[1::2, 0] = d2[:, 1]
    A[1::2, 1] = d2[:, 0]
    b = np.empty(2 * len(d1))
    b[0::2] = d1[:, 0]
    b[1::2] = d1[:, 1]
    return A, b


def align_4dof_lsq(x_inG1: np.ndarray, x_inG2: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares 4-dof alignment of M >= 2 matched points (eqs 27-30).

    x_inG1, x_inG2: (M, 3) the same points in G1 and G2. Returns (theta rad, p_G2inG1 (3,)).
    Differences are taken to the centroid rather than to point 1: the same constraint
    set (27) up to an invertible linear combination, but better balanced under noise.
    """
    x1 = np.asarray(x_inG1, float)
    x2 = np.asarray(x_inG2, float)
    if len(x1) < 2 or x1.shape != x2.shape:
        raise ValueError("align_4dof_lsq needs >= 2 matched 3-D points in both frames")
    x1c = np.vstack([x1.mean(axis=0), x1])
    x2c = np.vstack([x2.mean(axis=0), x2])
    A, b = _yaw_system(x1c, x2c)
    w = solve_unit_norm_lsq(A, b)
    theta = float(np.arctan2(w[1], w[0]))
    R = yaw_matrix(theta)
    p = np.mean(x1 - x2 @ R.T, axis=0)  # eq 30
    return theta, p


@dataclass(frozen=True)
class Align4DofOptions:
    """RANSAC and degeneracy settings for ``ransac_align_4dof``.

    inlier_threshold_m: point distance after alignment that counts as an inlier.
    min_inliers: fewer inliers than this is reported as degenerate ("too_few_points").
    min_horizontal_extent_m: the inliers' horizontal spread (RMS distance to their
    centroid in x-y); below it yaw is unobservable ("no_horizontal_extent").
    collinear_ratio: second/first principal std of the inliers below this flags the
    geometry as collinear (a warning: a non-vertical line still fixes yaw).
    """

    inlier_threshold_m: float = 0.3
    max_iterations: int = 500
    confidence: float = 0.999
    min_inliers: int = 3
    min_horizontal_extent_m: float = 0.2
    collinear_ratio: float = 0.02

    def __post_init__(self) -> None:
        if not self.inlier_threshold_m > 0:
            raise ValueError("Align4DofOptions.inlier_threshold_m: expected > 0")
        if self.max_iterations < 1:
            raise ValueError("Align4DofOptions.max_iterations: expected >= 1")
        if not 0 < self.confidence < 1:
            raise ValueError("Align4DofOptions.confidence: expected in (0, 1)")
        if self.min_inliers < 2:
            raise ValueError("Align4DofOptions.min_inliers: expected >= 2")


@dataclass
class Alignment4Dof:
    """Result of ``ransac_align_4dof``: x_G1 = p_G2inG1 + R_z(theta) x_G2.

    inliers (M,) bool; degenerate: None, "too_few_points" or "no_horizontal_extent";
    warnings: e.g. ["collinear"]; yaw_sigma_rad: first-order yaw std for a 1-sigma
    point noise of rms_m (inf when degenerate).
    """

    theta: float
    p_G2inG1: np.ndarray
    inliers: np.ndarray
    rms_m: float
    degenerate: str | None = None
    warnings: list[str] = field(default_factory=list)
    yaw_sigma_rad: float = float("inf")

    @property
    def ok(self) -> bool:
        return self.degenerate is None

    @property
    def R_G2toG1(self) -> np.ndarray:
        return yaw_matrix(self.theta)

    def apply(self, x_inG2: np.ndarray) -> np.ndarray:
        """(M, 3) points from G2 into G1."""
        return np.asarray(x_inG2) @ self.R_G2toG1.T + self.p_G2inG1


def _geometry_checks(x: np.ndarray, opts: Align4DofOptions) -> tuple[str | None, list[str], float]:
    """Degeneracy of the inlier set x (M, 3): (degenerate reason, warnings, yaw lever m²)."""
    if len(x) < opts.min_inliers:
        return "too_few_points", [], 0.0
    xy = x[:, :2] - x[:, :2].mean(axis=0)
    lever = float(np.sum(xy * xy))
    warnings: list[str] = []
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False) / np.sqrt(len(x))
    if sv[0] > 0 and sv[1] < opts.collinear_ratio * sv[0]:
        warnings.append("collinear")
    if np.sqrt(lever / len(x)) < opts.min_horizontal_extent_m:
        return "no_horizontal_extent", warnings, lever
    return None, warnings, lever


def ransac_align_4dof(
    x_inG1: np.ndarray,
    x_inG2: np.ndarray,
    rng: np.random.Generator,
    options: Align4DofOptions | None = None,
) -> Alignment4Dof:
    """Robust 4-dof alignment: 2-point minimal solver (29-30, M=2) in RANSAC, then LS.

    x_inG1, x_inG2: (M, 3) matched points (some matches wrong). Never raises on bad
    geometry: the result's ``degenerate`` says why it cannot be trusted.
    """
    opts = options or Align4DofOptions()
    x1 = np.asarray(x_inG1, float).reshape(-1, 3)
    x2 = np.asarray(x_inG2, float).reshape(-1, 3)
    if x1.shape != x2.shape:
        raise ValueError(f"ransac_align_4dof: shapes differ {x1.shape} vs {x2.shape}")
    M = len(x1)
    none = np.zeros(M, bool)
    if M < 2:
        return Alignment4Dof(0.0, np.zeros(3), none, float("inf"), "too_few_points")
    thr2 = opts.inlier_threshold_m**2
    best = none
    best_count = 0
    n_iter = opts.max_iterations
    it = 0
    while it < n_iter:
        it += 1
        i, j = rng.choice(M, size=2, replace=False)
        if np.sum((x2[i, :2] - x2[j, :2]) ** 2) < 1e-8:
            continue  # a vertical pair carries no yaw
        theta, p = align_4dof_lsq(x1[[i, j]], x2[[i, j]])
        err = np.sum((x1 - (x2 @ yaw_matrix(theta).T + p)) ** 2, axis=1)
        inl = err < thr2
        count = int(inl.sum())
        if count > best_count:
            best, best_count = inl, count
            frac = count / M
            if frac >= 1.0:
                break
            # standard adaptive stopping for a 2-point sample
            n_needed = np.log(1 - opts.confidence) / np.log(max(1e-12, 1 - frac**2))
            n_iter = min(opts.max_iterations, int(np.ceil(n_needed)))
    if best_count < 2:
        return Alignment4Dof(0.0, np.zeros(3), none, float("inf"), "too_few_points")
    # refine on the inliers, then re-collect inliers once and refine again (29-30)
    inl = best
    for _ in range(2):
        theta, p = align_4dof_lsq(x1[inl], x2[inl])
        err = np.sum((x1 - (x2 @ yaw_matrix(theta).T + p)) ** 2, axis=1)
        new = err < thr2
        if new.sum() < 2:
            break
        inl = new
    theta, p = align_4dof_lsq(x1[inl], x2[inl])
    err = np.sum((x1 - (x2 @ yaw_matrix(theta).T + p)) ** 2, axis=1)
    rms = float(np.sqrt(np.mean(err[inl])))
    degenerate, warnings, lever = _geometry_checks(x1[inl], opts)
    yaw_sigma = rms / np.sqrt(lever) if lever > 0 else float("inf")
    if degenerate is not None:
        yaw_sigma = float("inf")
    return Alignment4Dof(theta, p, inl, rms, degenerate, warnings, float(yaw_sigma))


# --------------------------------------------------------------------------- weighted LS + covariance
# Added for the agent's own-frame fusion (agent/fusion/peer_frames.py). Parameters
# theta4 = [theta, p_G2inG1 (3)]; residual of one matched pair (eq 26 moved to one side):
#   r_k = x1_k - (R_z(theta) x2_k + p)        (3,)
# with covariance C_k = C1_k + R_z C2_k R_z^T (the two points' independent errors).


def residuals_4dof(theta: float, p: np.ndarray, x_inG1: np.ndarray, x_inG2: np.ndarray) -> np.ndarray:
    """(M, 3) residuals x1 - (R_z(theta) x2 + p) of matched points (eq 26)."""
    return np.asarray(x_inG1, float) - (np.asarray(x_inG2, float) @ yaw_matrix(theta).T + np.asarray(p, float))


def jacobian_4dof(theta: float, x_inG2: np.ndarray) -> np.ndarray:
    """(M, 3, 4) d r_k / d [theta, p] of ``residuals_4dof``.

    d(R_z x2)/d theta = e_z x (R_z x2) = [-y, x, 0] of R_z x2; d r / d p = -I.
    """
    y = np.asarray(x_inG2, float) @ yaw_matrix(theta).T
    J = np.zeros((len(y), 3, 4))
    J[:, 0, 0] = y[:, 1]
    J[:, 1, 0] = -y[:, 0]
    J[:, :, 1:] = -np.eye(3)
    return J


@dataclass
class Wls4Dof:
    """Result of ``align_4dof_wls``: x_G1 = p_G2inG1 + R_z(theta) x_G2.

    covariance (4, 4) over [theta, p_G2inG1] = the independent point errors' part
    (noise_covariance) + a covariance-intersection bound of the correlated ("common")
    parts; nees_per_dof: weighted residual sum / (3M - 4) (about 1 when the point
    covariances are right and there are no common parts); gain (M, 4, 3): G_k, the
    estimate's first-order change is -sum G_k e_k for residual errors e_k (for callers
    that know more about the correlations than the per-point bound assumes).
    """

    theta: float
    p_G2inG1: np.ndarray
    covariance: np.ndarray
    noise_covariance: np.ndarray
    nees_per_dof: float
    gain: np.ndarray | None = None


def align_4dof_wls(x_inG1: np.ndarray, x_inG2: np.ndarray, C1: np.ndarray, C2: np.ndarray,
                   theta0: float, p0: np.ndarray, common1: np.ndarray | None = None,
                   common2: np.ndarray | None = None, iters: int = 5) -> Wls4Dof:
    """Weighted least-squares 4-dof alignment (Gauss-Newton from a RANSAC / eqs 29-30 start).

    x_inG1, x_inG2 (M, 3) matched points (inliers only); C1, C2 (M, 3, 3) their independent
    error covariances (m²), common1 / common2 (M, 3, 3) optional parts of their errors
    that are correlated between points in an unknown way (e.g. the observing poses' drift,
    shared by every point seen from one window). Weights W_k = (C_k + c_k)^-1 (the pair's
    whole residual covariance, c_k its common part), so that points whose pose part is
    large count less. The estimate moves by -sum G_k e_k, G_k = I^-1 J_k^T W_k,
    I = sum J_k^T W_k J_k: the independent parts give sum G_k C_k G_k^T exactly, the common
    parts the covariance-intersection bound sum G_k c_k G_k^T / w_k, w_k proportional to
    sqrt(tr(G_k c_k G_k^T)) (valid for any correlation between them, tightest in trace).
    """
    x1 = np.asarray(x_inG1, float).reshape(-1, 3)
    x2 = np.asarray(x_inG2, float).reshape(-1, 3)
    M = len(x1)
    if M < 2:
        raise ValueError("align_4dof_wls needs >= 2 matched points")
    C1 = np.asarray(C1, float).reshape(M, 3, 3)
    C2 = np.asarray(C2, float).reshape(M, 3, 3)
    c1 = np.zeros((M, 3, 3)) if common1 is None else np.asarray(common1, float).reshape(M, 3, 3)
    c2 = np.zeros((M, 3, 3)) if common2 is None else np.asarray(common2, float).reshape(M, 3, 3)

    def system(theta, p):
        R = yaw_matrix(theta)
        C = C1 + R @ C2 @ R.T
        c = c1 + R @ c2 @ R.T
        Wk = np.linalg.inv(C + c)
        J = jacobian_4dof(theta, x2)
        r = residuals_4dof(theta, p, x1, x2)
        JtW = np.einsum("mji,mjk->mik", J, Wk)              # (M, 4, 3)
        info = np.einsum("mij,mjk->ik", JtW, J)
        return C, c, Wk, r, JtW, info

    theta, p = float(theta0), np.asarray(p0, float).copy()
    for _ in range(max(1, iters)):
        _, _, _, r, JtW, info = system(theta, p)
        step = -np.linalg.solve(info, np.einsum("mij,mj->i", JtW, r))
        theta += step[0]
        p = p + step[1:]
        if np.max(np.abs(step)) < 1e-12:
            break
    C, c, Wk, r, JtW, info = system(theta, p)
    G = np.einsum("ij,mjk->mik", np.linalg.inv(info), JtW)   # (M, 4, 3)
    noise = np.einsum("mij,mjk,mlk->il", G, C, G)
    cov = noise.copy()
    A = G @ c @ np.transpose(G, (0, 2, 1))                    # (M, 4, 4)
    tr = np.sqrt(np.maximum(np.trace(A, axis1=1, axis2=2), 0.0))
    if tr.sum() > 0:
        keep = tr > 0
        w = tr[keep] / tr.sum()
        cov = cov + np.sum(A[keep] / w[:, None, None], axis=0)
    cost = float(np.einsum("mi,mij,mj->", r, Wk, r))
    return Wls4Dof(float(np.arctan2(np.sin(theta), np.cos(theta))), p, 0.5 * (cov + cov.T),
                   0.5 * (noise + noise.T), cost / max(3 * M - 4, 1), G)
