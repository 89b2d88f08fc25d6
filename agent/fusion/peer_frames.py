"""Own-frame fusion (``frames = "own"``): the 4-dof transform to each peer, and its use.

Every agent estimates in its own gravity-aligned frame G_i (ARCHITECTURE.md "Frames, time and ground truth"), so a
peer j's shared clone poses, SLAM features and covariance are in G_j. Before fusing them
the agent estimates T_GjtoGi — yaw psi and translation t, x_Gi = R_z(psi) x_Gj + t (CM
paper §V-B, eq 26; the solver is geometry/align4dof, shared with the hub) — from the
features both have seen:

- pairs: for every consumed own track that keyframe association linked to a track of
  peer j still in j's shared window, the point triangulated from the own observations
  and clones only (x in G_i) and from the peer's observations and clone poses only
  (x in G_j). Each point carries two 3x3 covariances from the triangulation's
  Gauss-Newton system: the pixel-noise part (H_f^T H_f)^-1 (independent between points)
  and the observing poses' part A H_x P_cc H_x^T A^T (A = (H_f^T H_f)^-1 H_f^T; P_cc the
  clone covariance of the owner). The pose part is shared drift: the pairs of one frame
  (same own clones, same peer window) have the exact joint covariance B_k P_cc B_l^T
  (B = A H_x), pairs of different frames an unknown correlation, so Σ_T takes the exact
  group terms and a covariance-intersection bound across groups (grouped_common_bound;
  without group data, a per-point bound in zenvio.geometry.align4dof.align_4dof_wls) — the
  drift is never divided by the number of points. Assumed: the two agents' pose errors
  within one pair are uncorrelated (true before they fuse each other; later estimates are
  only taken when tighter, see PeerFrame.update).
- ``PeerFrame`` keeps a bounded window of recent pairs, re-estimates every
  ``align_every`` new pairs with RANSAC (2-point minimal solver, wrong links are
  outliers) and a weighted least-squares refinement (weights (C + c)^-1, noise and pose
  part) whose error covariance is Σ_T (4x4 over [psi, t]). The peer is *aligned* once
  the inliers and Σ_T pass the thresholds (yaw σ, translation σ); a later estimate
  replaces T only if it passes too and is tighter (T between the frames is constant:
  the drift is the agents', in their own covariances).
- At use time the peer's data are mapped into G_i with the current T:
  R' = R_z R, p' = R_z p + t, v' = R_z v, biases unchanged, SLAM features like p, and
  P' = J_x P J_x^T + J_T Σ_T J_T^T (left/global perturbation R = Exp(dθ) R_hat of
  core/sensors.py: dθ' = R_z dθ + e_z dpsi, dp' = R_z dp + e_z x (R_z p) dpsi + dt).
  One J_T Σ_T J_T^T spans the whole transformed block: every clone and feature moves with
  the same T, so their T errors are fully correlated. The result enters the CI update
  unchanged as the "other robot" component, which is conservative about the unknown
  correlation between the own state and T (estimated from own data).
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np

from zenvio.agent.fusion.views import View, pad_cols, robust_triangulate_views, view_system
from zenvio.geometry.align4dof import Align4DofOptions, align_4dof_wls, ransac_align_4dof, yaw_matrix
from zenvio.geometry.so3 import quat_to_rot, rot_to_quat

_EZ = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class PeerFrameOptions:
    """max_pairs: pairs kept per peer (the newest); every: re-estimate after this many new
    pairs; min_inliers: RANSAC inliers needed; inlier_threshold_m: RANSAC point distance;
    max_yaw_sigma_deg / max_pos_sigma_m: Σ_T thresholds of "well determined" (yaw σ, and the
    largest translation σ); max_point_sigma_m: pairs whose triangulation noise σ (largest
    axis, either side) exceeds this are not kept; ransac_iterations: RANSAC budget."""

    max_pairs: int = 300
    every: int = 10
    min_inliers: int = 15
    inlier_threshold_m: float = 0.15
    max_yaw_sigma_deg: float = 2.0
    max_pos_sigma_m: float = 0.10
    max_point_sigma_m: float = 0.15
    ransac_iterations: int = 300


@dataclass(frozen=True)
class FrameTransform:
    """T_GjtoGi: x_Gi = R_z(psi) x_Gj + t; cov (4, 4) over [psi rad, t m]."""

    psi: float
    t: np.ndarray
    cov: np.ndarray

    @staticmethod
    def identity() -> "FrameTransform":
        return FrameTransform(0.0, np.zeros(3), np.zeros((4, 4)))

    @property
    def R(self) -> np.ndarray:
        return yaw_matrix(self.psi)


# --------------------------------------------------------------------------- transforms

# Block kinds of an error-state layout, 3 columns each:
#   "rot" dθ (left/global): J_x = R_z, J_T = [e_z | 0]
#   "pos" a point or position p: J_x = R_z, J_T = [e_z x (R_z p) | I]
#   "vel" a velocity v: J_x = R_z, J_T = [e_z x (R_z v) | 0]
#   "body" a body-frame quantity (biases): J_x = I, J_T = 0


def layout_jacobians(kinds: list[str], vecs: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-block Jacobians of the transform of an error state.

    kinds (nb,) block kinds (above); vecs (nb, 3) the block's frame-j value where the kind
    needs one ("pos", "vel"; ignored otherwise). Returns M (nb, 3, 3) (J_x = blockdiag M)
    and J_T (3 nb, 4).
    """
    Rz = yaw_matrix(psi)
    nb = len(kinds)
    M = np.empty((nb, 3, 3))
    J_T = np.zeros((nb, 3, 4))
    vecs = np.asarray(vecs, float).reshape(nb, 3)
    for b, kind in enumerate(kinds):
        if kind == "body":
            M[b] = np.eye(3)
            continue
        M[b] = Rz
        if kind == "rot":
            J_T[b, :, 0] = _EZ
        elif kind in ("pos", "vel"):
            J_T[b, :, 0] = np.cross(_EZ, Rz @ vecs[b])
            if kind == "pos":
                J_T[b, :, 1:] = np.eye(3)
        else:
            raise ValueError(f"layout_jacobians: unknown block kind {kind!r}")
    return M, J_T.reshape(3 * nb, 4)


def transform_covariance(P: np.ndarray, kinds: list[str], vecs: np.ndarray, T: FrameTransform) -> np.ndarray:
    """P' = J_x P J_x^T + J_T Σ_T J_T^T for an error-state covariance P (3 nb, 3 nb)."""
    M, J_T = layout_jacobians(kinds, vecs, T.psi)
    nb = len(kinds)
    Pb = np.asarray(P, float).reshape(nb, 3, nb, 3)
    out = np.einsum("aij,ajbl,bkl->aibk", M, Pb, M, optimize=True).reshape(3 * nb, 3 * nb)
    out += J_T @ T.cov @ J_T.T
    return 0.5 * (out + out.T)


def _summary_layout(summary) -> tuple[list[str], np.ndarray]:
    imu = np.asarray(summary.imu_state, float)
    K, S = len(summary.clone_t), len(summary.slam_ids)
    kinds = ["rot", "pos", "vel", "body", "body"] + ["rot", "pos"] * K + ["pos"] * S
    vecs = np.zeros((len(kinds), 3))
    vecs[1], vecs[2] = imu[4:7], imu[7:10]
    vecs[6:5 + 2 * K:2] = np.asarray(summary.clone_p_IinG, float).reshape(K, 3)
    vecs[5 + 2 * K:] = np.asarray(summary.slam_p_FinG, float).reshape(S, 3)
    return kinds, vecs


def _clones_layout(clone_p: np.ndarray) -> tuple[list[str], np.ndarray]:
    K = len(clone_p)
    vecs = np.zeros((2 * K, 3))
    vecs[1::2] = np.asarray(clone_p, float).reshape(K, 3)
    return ["rot", "pos"] * K, vecs


def _map_poses(q: np.ndarray, p: np.ndarray, T: FrameTransform) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(q, float).reshape(-1, 4)
    R = quat_to_rot(q).reshape(-1, 3, 3)
    Rz = T.R
    q_new = np.array([rot_to_quat(Rz @ r) for r in R]).reshape(-1, 4)
    return q_new, np.asarray(p, float).reshape(-1, 3) @ Rz.T + T.t


def _map_points(x: np.ndarray, T: FrameTransform) -> np.ndarray:
    return np.asarray(x, float).reshape(-1, 3) @ T.R.T + T.t


def transform_window(w, T: FrameTransform):
    """A HistoryWindow (zenvio.protocol.messages) with clones, their covariance and SLAM features in G_i."""
    q, p = _map_poses(w.clone_q_ItoG, w.clone_p_IinG, T)
    kinds, vecs = _clones_layout(w.clone_p_IinG)
    cov = transform_covariance(w.clone_covariance, kinds, vecs, T) if len(kinds) else np.asarray(w.clone_covariance)
    return dataclasses.replace(w, clone_q_ItoG=q, clone_p_IinG=p, clone_covariance=cov,
                               slam_p_FinG=_map_points(w.slam_p_FinG, T))


def transform_summary(s, T: FrameTransform):
    """A StateSummary (zenvio.protocol.messages) in G_i: IMU pose and velocity, clones, SLAM features,
    covariance (15 + 6K + 3S) with Σ_T."""
    kinds, vecs = _summary_layout(s)
    imu = np.asarray(s.imu_state, float).copy()
    qi, pi = _map_poses(imu[:4], imu[4:7], T)
    imu[:4], imu[4:7], imu[7:10] = qi[0], pi[0], T.R @ imu[7:10]
    q, p = _map_poses(s.clone_q_ItoG, s.clone_p_IinG, T)
    return dataclasses.replace(s, imu_state=imu, clone_q_ItoG=q, clone_p_IinG=p,
                               slam_p_FinG=_map_points(s.slam_p_FinG, T),
                               covariance=transform_covariance(s.covariance, kinds, vecs, T))


def transform_share(share, T: FrameTransform):
    """An AgentShare with its summary and window in G_i (the keyframe is used for its
    descriptors only and stays as sent)."""
    return dataclasses.replace(share, summary=transform_summary(share.summary, T),
                               window=transform_window(share.window, T))


# --------------------------------------------------------------------------- points


def view_point(view: View, P_clones: np.ndarray, gate: float, **tri_kwargs):
    """One robot's own estimate of a feature from its view alone, with covariance parts.

    view: observations at that robot's clones (clone_index into P_clones' clone order);
    P_clones (6K, 6K) its clone covariance. Returns (x (3,), C_noise (3, 3), C_pose (3, 3),
    B (3, n)) or None (degenerate, behind a camera, or an outlier that cannot be dropped).
    First order: the Gauss-Newton solution moves by -A (H_x dx + n), A = (H_f^T H_f)^-1 H_f^T
    over the whitened system (unit pixel noise n).
    """
    pf, views, _ = robust_triangulate_views([view], gate, None, 2, **tri_kwargs)
    if pf is None:
        return None
    v = views[0]
    H_x, H_f, _, depth = view_system(v, pf)
    if np.any(depth <= 0):
        return None
    info = H_f.T @ H_f
    try:
        C_noise = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(C_noise)):
        return None
    A = C_noise @ H_f.T
    n = H_x.shape[1]
    B = A @ H_x
    C_pose = B @ np.asarray(P_clones)[:n, :n] @ B.T
    # B: the point's first-order map from the clone errors (first n of P_clones' columns):
    # points seen from the same window have the joint pose part B_k P B_l^T.
    return pf, 0.5 * (C_noise + C_noise.T), 0.5 * (C_pose + C_pose.T), B


# --------------------------------------------------------------------------- estimator


def grouped_common_bound(G: np.ndarray, joints: list, R: np.ndarray) -> np.ndarray:
    """CI bound of the pose parts when pairs come in groups of known joint covariance.

    G (M, 4, 3) the estimate's gains (align_4dof_wls), joints (M,) (key, B_own, Pc_own,
    B_peer, Pc_peer) per pair (PeerFrame.add_pair), R the estimated R_z (peer points enter
    the residual rotated). Within a group the pose parts' joint covariance is exact:
    A_g = G_g (B_o Pc_o B_o^T + R B_p Pc_p B_p^T R^T) G_g^T over the group's stacked points;
    between groups the correlation is unknown: sum A_g / w_g, w_g ~ sqrt(tr A_g).
    Returns (4, 4)."""
    groups: dict = {}
    for k, j in enumerate(joints):
        groups.setdefault(j[0], []).append(k)
    A = []
    for idx in groups.values():
        Gg = np.concatenate([G[k] for k in idx], axis=1)                    # (4, 3n)
        j0 = joints[idx[0]]
        Po, Pp = np.asarray(j0[2]), np.asarray(j0[4])
        Bo = np.concatenate([pad_cols(joints[k][1], len(Po)) for k in idx])      # (3n, 6K own)
        Bp = np.concatenate([R @ pad_cols(joints[k][3], len(Pp)) for k in idx])  # (3n, 6K peer)
        Co = Bo @ Po @ Bo.T
        Cp = Bp @ Pp @ Bp.T
        A.append(Gg @ (Co + Cp) @ Gg.T)
    A = np.array(A)
    tr = np.sqrt(np.maximum(np.trace(A, axis1=1, axis2=2), 0.0))
    if not tr.sum() > 0:
        return np.zeros((4, 4))
    keep = tr > 0
    out = np.sum(A[keep] / (tr[keep] / tr.sum())[:, None, None], axis=0)
    return 0.5 * (out + out.T)


def score(T: FrameTransform, lever_m: float = 1.0) -> float:
    """Scalar uncertainty of an estimate: trace of Σ_T with the yaw as the displacement
    (m) it makes at ``lever_m`` — yaw and translation on one scale."""
    return float(T.cov[0, 0] * lever_m ** 2 + np.trace(T.cov[1:, 1:]))


class PeerFrame:
    """Estimator of T_GjtoGi for one peer j (see module docstring).

    add_pair(t, x_own, C_own, P_own, x_peer, C_peer, P_peer): one common feature, x in
    G_i / G_j (3,), C the independent (triangulation noise) and P the correlated (pose)
    covariance parts (3, 3). update(t) re-estimates when enough new pairs came; ``aligned``
    once well determined; ``transform`` the current estimate (None before alignment);
    ``aligned_at`` the own time (s) of the first alignment; ``version`` counts accepted
    estimates (the caller re-maps the peer's data when it changes).
    """

    def __init__(self, peer_id: int, options: PeerFrameOptions | None = None, seed: int = 0):
        self.peer_id = int(peer_id)
        self.opts = options or PeerFrameOptions()
        self.rng = np.random.default_rng(seed)
        self.pairs: deque = deque(maxlen=self.opts.max_pairs)
        self.transform: FrameTransform | None = None
        self.aligned_at: float | None = None
        self.version = 0
        self._new = 0
        self.last: dict = {}      # diagnostics of the latest estimate
        self.accepted: dict = {}  # ... and of the one in use

    @property
    def aligned(self) -> bool:
        return self.transform is not None

    def add_pair(self, t: float, x_own, C_own, P_own, x_peer, C_peer, P_peer, joint=None) -> bool:
        """Keep one pair (False if either point is too poorly triangulated).

        joint: optional (key, B_own, Pc_own, B_peer, Pc_peer): pairs with the same key were
        triangulated from the same own clones (covariance Pc_own) and the same peer window
        (Pc_peer), B the points' maps from those clone errors (view_point); their pose
        parts are then correlated exactly as B_k Pc B_l^T, and only the correlation between
        different keys (windows at different times) is left to the CI bound."""
        lim = self.opts.max_point_sigma_m ** 2
        if np.linalg.eigvalsh(C_own)[-1] > lim or np.linalg.eigvalsh(C_peer)[-1] > lim:
            return False
        self.pairs.append((float(t), np.asarray(x_own, float), np.asarray(C_own, float), np.asarray(P_own, float),
                           np.asarray(x_peer, float), np.asarray(C_peer, float), np.asarray(P_peer, float), joint))
        self._new += 1
        return True

    def update(self, t: float, force: bool = False) -> bool:
        """Re-estimate if ``every`` new pairs came (or force); True if the transform changed.

        A new estimate replaces the current one only if it is well determined and at least
        as certain (``score``): T between the two frames is a constant — what drifts are
        both agents' estimates, and that drift is in the pairs' pose covariance parts (so
        in Σ_T through the common bound) and in the peer's own covariance when its data are
        used. An early estimate from little-drifted poses therefore stays valid, and a
        later one is taken when more pairs make it tighter."""
        o = self.opts
        if not force and self._new < o.every:
            return False
        if len(self.pairs) < o.min_inliers:
            return False
        self._new = 0
        est = self.estimate()
        if est is None:
            return False
        if self.transform is not None and score(est) > score(self.transform):
            self.last["kept_previous"] = True
            return False
        if self.aligned_at is None:
            self.aligned_at = float(t)
        self.accepted = dict(self.last, t=float(t))
        self.transform = est
        self.version += 1
        return True

    def estimate(self) -> FrameTransform | None:
        """RANSAC + WLS over the kept pairs; the transform if well determined, else None
        (the reason in ``last``)."""
        o = self.opts
        cols = list(zip(*self.pairs))
        x1, C1, P1, x2, C2, P2 = (np.array(col) for col in cols[1:7])
        joints = cols[7]
        al = ransac_align_4dof(x1, x2, self.rng, Align4DofOptions(
            inlier_threshold_m=o.inlier_threshold_m, max_iterations=o.ransac_iterations,
            min_inliers=o.min_inliers))
        n_in = int(al.inliers.sum())
        self.last = {"pairs": len(x1), "inliers": n_in, "degenerate": al.degenerate}
        if not al.ok or n_in < o.min_inliers:
            return None
        m = al.inliers
        wls = align_4dof_wls(x1[m], x2[m], C1[m], C2[m], al.theta, al.p_G2inG1, P1[m], P2[m])
        cov = wls.covariance
        sel = [joints[k] for k in np.flatnonzero(m)]
        if all(j is not None for j in sel):
            cov = wls.noise_covariance + grouped_common_bound(wls.gain, sel, yaw_matrix(wls.theta))
        wls.covariance = cov
        sig = np.sqrt(np.diag(wls.covariance))
        sig_noise = np.sqrt(np.diag(wls.noise_covariance))
        self.last.update(yaw_sigma_deg=float(np.degrees(sig[0])), pos_sigma_m=float(sig[1:].max()),
                         noise_yaw_sigma_deg=float(np.degrees(sig_noise[0])),
                         noise_pos_sigma_m=float(sig_noise[1:].max()), nees_per_dof=wls.nees_per_dof)
        if np.degrees(sig[0]) > o.max_yaw_sigma_deg or sig[1:].max() > o.max_pos_sigma_m:
            return None
        return FrameTransform(wls.theta, wls.p_G2inG1, wls.covariance)
