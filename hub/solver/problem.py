"""The hub's least-squares problems: per-agent maps, variable layouts and Jacobians.

One agent's map (CM paper eq 1, points only): keyframe states [dtheta, dp, dv, dbg, dba]
(15 each, LEFT rotation perturbation as zenvio.sensors fixes), then point features in
inverse depth (alpha, beta, rho) anchored at their first observing keyframe's *camera*:
p_FinC = [alpha, beta, 1] / rho (footnote 4). Costs: IMU preintegration (zenvio.hub.solver.imu_preint),
a prior on the first keyframe (fixes the 4 unobservable dof), reprojection (eq 6) in
normalized image coordinates.

Inter-agent 4-dof transforms x_tau (§V-C1): one [yaw, tx, ty, tz] per non-root agent of a
connected component, mapping that agent's frame into the root's: x_root = R_z(yaw) x + t.
This is the spanning tree's n-1 edges re-expressed against the root (same dof).

Common-feature constraint (eq 14, written in the root frame, an invertible rotation of
the same 3 equations): T_a(p_FinGa) - T_b(p_FinGb) = 0. The merged BLS (eq 33) instead
drops the duplicate and re-expresses its observations through the transforms (eq 31).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from zenvio.geometry.so3 import exp_so3, log_so3, right_jacobian_inv, skew
from zenvio.hub.solver.imu_preint import Preintegrated, imu_residual, whitening

KF_DIM = 15
FEAT_DIM = 3
TAU_DIM = 4


@dataclass
class AgentMap:
    """One agent's single-map state and measurements (all in the agent's own frame).

    t_kf (K,) s; R_ItoG (K,3,3); p_IinG, v_IinG, bg, ba (K,3).
    feat_anchor (F,) keyframe index; feat_param (F,3) inverse depth (alpha, beta, rho).
    obs_feat (N,), obs_kf (N,), obs_z (N,2) normalized undistorted image coordinates;
    sigma_z normalized-coordinate noise std. R_CtoI (3,3), p_CinI (3,).
    pre: IMU factors between consecutive keyframes. prior_mean: (R, p, v, bg, ba) of
    keyframe 0; prior_cov (15,15). feat_desc (F,32) uint8, optional.
    """

    agent_id: int
    t_kf: np.ndarray
    R_ItoG: np.ndarray
    p_IinG: np.ndarray
    v_IinG: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    feat_anchor: np.ndarray
    feat_param: np.ndarray
    obs_feat: np.ndarray
    obs_kf: np.ndarray
    obs_z: np.ndarray
    sigma_z: float
    R_CtoI: np.ndarray
    p_CinI: np.ndarray
    pre: Preintegrated
    prior_mean: tuple
    prior_cov: np.ndarray
    gravity: float = 9.81
    feat_desc: np.ndarray | None = None

    @property
    def n_kf(self) -> int:
        return len(self.t_kf)

    @property
    def n_feat(self) -> int:
        return len(self.feat_anchor)

    @property
    def dim(self) -> int:
        return KF_DIM * self.n_kf + FEAT_DIM * self.n_feat

    def copy(self) -> "AgentMap":
        m = AgentMap(**{k: getattr(self, k) for k in self.__dataclass_fields__})
        for k in ("R_ItoG", "p_IinG", "v_IinG", "bg", "ba", "feat_param"):
            setattr(m, k, getattr(self, k).copy())
        return m

    def feature_counts(self) -> np.ndarray:
        """(F,) number of observations per feature."""
        return np.bincount(self.obs_feat, minlength=self.n_feat)

    def retract_inplace(self, dx: np.ndarray) -> None:
        """Apply an error-state step dx (dim,) laid out [keyframes..., features...]."""
        K = self.n_kf
        d = dx[: KF_DIM * K].reshape(K, KF_DIM)
        self.R_ItoG = exp_so3(d[:, 0:3]) @ self.R_ItoG
        self.p_IinG = self.p_IinG + d[:, 3:6]
        self.v_IinG = self.v_IinG + d[:, 6:9]
        self.bg = self.bg + d[:, 9:12]
        self.ba = self.ba + d[:, 12:15]
        self.feat_param = self.feat_param + dx[KF_DIM * K:].reshape(-1, FEAT_DIM)

    def features_in_G(self) -> np.ndarray:
        """(F,3) feature positions in the agent's frame."""
        pG, _, _ = feature_in_G(self, np.arange(self.n_feat))
        return pG


@dataclass
class CommonFeatures:
    """Constraints between agents' copies of one physical point.

    Rows: (agent_a, feat_a) is the representative, (agent_b, feat_b) a duplicate; each
    duplicate appears once, no representative is a duplicate, so [A_1 ... A_N] has full
    row rank (Theorem 2's requirement). Agent ids here are indices into the maps list.
    """

    agent_a: np.ndarray
    feat_a: np.ndarray
    agent_b: np.ndarray
    feat_b: np.ndarray

    def __len__(self) -> int:
        return len(self.agent_a)

    def subset(self, keep: np.ndarray) -> "CommonFeatures":
        return CommonFeatures(self.agent_a[keep], self.feat_a[keep], self.agent_b[keep], self.feat_b[keep])

    @staticmethod
    def empty() -> "CommonFeatures":
        z = np.zeros(0, int)
        return CommonFeatures(z, z, z, z)


@dataclass
class Transforms:
    """4-dof transforms of each agent's frame into the root's: x_root = R_z(yaw) x + t.

    yaw (N,), t (N,3); has (N,) bool: False for the root (identity, not estimated).
    """

    yaw: np.ndarray
    t: np.ndarray
    has: np.ndarray

    def copy(self) -> "Transforms":
        return Transforms(self.yaw.copy(), self.t.copy(), self.has.copy())

    def to_root(self, j: int, x: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw[j]), np.sin(self.yaw[j])
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        return np.asarray(x) @ Rz.T + self.t[j]


# ----------------------------------------------------------------------------- chains

def feature_in_G(m: AgentMap, f: np.ndarray):
    """Features f (n,) in G with Jacobians: pG (n,3), J_pose (n,3,6) [dtheta,dp], J_f (n,3,3)."""
    a = m.feat_anchor[f]
    abr = m.feat_param[f]
    rho = abr[:, 2]
    inv = 1.0 / rho
    pc = np.column_stack([abr[:, 0] * inv, abr[:, 1] * inv, inv])
    Jpc = np.zeros((len(f), 3, 3))
    Jpc[:, 0, 0] = inv
    Jpc[:, 1, 1] = inv
    Jpc[:, 0, 2] = -abr[:, 0] * inv * inv
    Jpc[:, 1, 2] = -abr[:, 1] * inv * inv
    Jpc[:, 2, 2] = -inv * inv
    pI = pc @ m.R_CtoI.T + m.p_CinI
    Ra = m.R_ItoG[a]
    RpI = np.einsum("nij,nj->ni", Ra, pI)
    pG = RpI + m.p_IinG[a]
    Jpose = np.concatenate([-skew(RpI), np.broadcast_to(np.eye(3), (len(f), 3, 3))], axis=2)
    Jf = Ra @ m.R_CtoI @ Jpc
    return pG, Jpose, Jf


def _rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0] = c
    R[:, 0, 1] = -s
    R[:, 1, 0] = s
    R[:, 1, 1] = c
    R[:, 2, 2] = 1.0
    return R


def yaw_apply(yaw, t, x):
    """y = R_z(yaw) x + t batched; returns y, J_T (n,3,4) [yaw, t], J_x (n,3,3)."""
    Rz = _rz(yaw)
    Rx = np.einsum("nij,nj->ni", Rz, x)
    JT = np.zeros((len(yaw), 3, 4))
    JT[:, 0, 0] = -Rx[:, 1]
    JT[:, 1, 0] = Rx[:, 0]
    JT[:, :, 1:] = np.eye(3)
    return Rx + t, JT, Rz


def yaw_apply_inv(yaw, t, y):
    """x = R_z(yaw)ᵀ (y - t) batched; returns x, J_T (n,3,4), J_y (n,3,3)."""
    RzT = np.swapaxes(_rz(yaw), 1, 2)
    u = y - t
    x = np.einsum("nij,nj->ni", RzT, u)
    JT = np.zeros((len(yaw), 3, 4))
    # d/dyaw R_zᵀ u = -R_zᵀ [e3]x u = -R_zᵀ [-u_y, u_x, 0]
    w = np.column_stack([-u[:, 1], u[:, 0], np.zeros(len(u))])
    JT[:, :, 0] = -np.einsum("nij,nj->ni", RzT, w)
    JT[:, :, 1:] = -RzT
    return x, JT, RzT


def project(m: AgentMap, k: np.ndarray, pG: np.ndarray):
    """Normalized projection of pG (n,3) at keyframes k (n,): z (n,2), J_pose (n,2,6), J_pG (n,2,3), depth (n,)."""
    Rk = m.R_ItoG[k]
    RkT = np.swapaxes(Rk, 1, 2)
    u = pG - m.p_IinG[k]
    pI = np.einsum("nij,nj->ni", RkT, u)
    pC = (pI - m.p_CinI) @ m.R_CtoI  # R_CtoIᵀ (pI - p_CinI)
    z = pC[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = pC[:, :2] / zs[:, None]
    Dpi = np.zeros((len(k), 2, 3))
    Dpi[:, 0, 0] = 1 / zs
    Dpi[:, 1, 1] = 1 / zs
    Dpi[:, 0, 2] = -pC[:, 0] / zs**2
    Dpi[:, 1, 2] = -pC[:, 1] / zs**2
    D = Dpi @ m.R_CtoI.T  # ∂z/∂pI
    J_theta = D @ RkT @ skew(u)
    J_p = -D @ RkT
    J_pG = D @ RkT
    return uv, np.concatenate([J_theta, J_p], axis=2), J_pG, z


# ----------------------------------------------------------------------------- layout

@dataclass
class Layout:
    """Column offsets of one least-squares problem.

    kf_col[j]: first column of agent j's keyframes (or -1 if absent); feat_col[j] (F_j,)
    column of each feature (-1: not a variable here, e.g. a merged duplicate);
    tau_col[j]: first column of agent j's transform (-1: root or not estimated).
    """

    kf_col: list
    feat_col: list
    tau_col: list
    n: int

    @staticmethod
    def single(m: AgentMap) -> "Layout":
        return Layout([0], [KF_DIM * m.n_kf + FEAT_DIM * np.arange(m.n_feat)], [-1], m.dim)

    @staticmethod
    def merged(maps: list[AgentMap], dup_removed: list[np.ndarray], has_tau: np.ndarray) -> "Layout":
        """Concatenate agents (dropping features flagged in dup_removed), then transforms."""
        col = 0
        kf_col, feat_col = [], []
        for m, rem in zip(maps, dup_removed):
            kf_col.append(col)
            col += KF_DIM * m.n_kf
            fc = -np.ones(m.n_feat, int)
            keep = np.flatnonzero(~rem)
            fc[keep] = col + FEAT_DIM * np.arange(len(keep))
            col += FEAT_DIM * len(keep)
            feat_col.append(fc)
        tau_col = []
        for h in has_tau:
            tau_col.append(col if h else -1)
            col += TAU_DIM if h else 0
        return Layout(kf_col, feat_col, tau_col, col)


class Triplets:
    """Accumulates a sparse Jacobian from batched dense blocks."""

    def __init__(self) -> None:
        self.r: list = []
        self.c: list = []
        self.v: list = []
        self.n_rows = 0

    def new_rows(self, n: int, d: int) -> np.ndarray:
        rows = self.n_rows + np.arange(n * d).reshape(n, d)
        self.n_rows += n * d
        return rows

    def add(self, rows: np.ndarray, col0: np.ndarray, block: np.ndarray, mask=None) -> None:
        """rows (n,d), col0 (n,) first column, block (n,d,c); rows with col0 < 0 skipped."""
        ok = col0 >= 0
        if mask is not None:
            ok &= mask
        if not ok.any():
            return
        rows, col0, block = rows[ok], col0[ok], block[ok]
        c = block.shape[2]
        R = np.broadcast_to(rows[:, :, None], block.shape)
        C = np.broadcast_to(col0[:, None, None] + np.arange(c)[None, None, :], block.shape)
        # int32 indices: half the memory of the triplets (scipy keeps int32 anyway)
        self.r.append(R.astype(np.int32).ravel())
        self.c.append(C.astype(np.int32).ravel())
        self.v.append(block.ravel())

    def matrix(self, n_cols: int) -> sp.csr_matrix:
        if not self.r:
            return sp.csr_matrix((self.n_rows, n_cols))
        return sp.csr_matrix(
            (np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))),
            shape=(self.n_rows, n_cols),
        )


# ----------------------------------------------------------------------------- costs

def _prior_and_imu(m: AgentMap, kf_col: int, tri: Triplets, res: list) -> None:
    """Whitened IMU factors (5) and the first-keyframe prior into tri/res."""
    K = m.n_kf
    i = np.arange(K - 1)
    j = i + 1
    r, Ji, Jj = imu_residual(m.pre, m.R_ItoG[i], m.p_IinG[i], m.v_IinG[i], m.bg[i], m.ba[i],
                             m.R_ItoG[j], m.p_IinG[j], m.v_IinG[j], m.bg[j], m.ba[j], m.gravity)
    W = whitening(m.pre.cov)
    rows = tri.new_rows(K - 1, KF_DIM)
    tri.add(rows, kf_col + KF_DIM * i, W @ Ji)
    tri.add(rows, kf_col + KF_DIM * j, W @ Jj)
    res.append(np.einsum("mij,mj->mi", W, r).ravel())
    # prior on keyframe 0 (gauge): [Log(R R0ᵀ), p - p0, v - v0, bg - bg0, ba - ba0]
    R0, p0, v0, bg0, ba0 = m.prior_mean
    phi = log_so3(m.R_ItoG[0] @ R0.T)
    rp = np.concatenate([phi, m.p_IinG[0] - p0, m.v_IinG[0] - v0, m.bg[0] - bg0, m.ba[0] - ba0])
    Jp = np.eye(KF_DIM)
    Jp[0:3, 0:3] = right_jacobian_inv(-phi)  # inverse left Jacobian of phi
    Wp = whitening(m.prior_cov[None])[0]
    rows = tri.new_rows(1, KF_DIM)
    tri.add(rows, np.array([kf_col]), (Wp @ Jp)[None])
    res.append(Wp @ rp)


def _reprojection(
    maps: list[AgentMap], lay: Layout, tau: Transforms | None,
    obs_agent: np.ndarray, obs_kf: np.ndarray, z: np.ndarray,
    own_agent: np.ndarray, own_feat: np.ndarray, tri: Triplets, res: list,
) -> None:
    """Reprojection rows (eq 6; eq 31 when the feature belongs to another agent)."""
    n = len(obs_kf)
    if n == 0:
        return
    pG = np.zeros((n, 3))
    Jpose_a = np.zeros((n, 3, 6))
    Jf = np.zeros((n, 3, 3))
    anchor = np.zeros(n, int)
    for a in np.unique(own_agent):
        sel = own_agent == a
        pG[sel], Jpose_a[sel], Jf[sel] = feature_in_G(maps[a], own_feat[sel])
        anchor[sel] = maps[a].feat_anchor[own_feat[sel]]
    cross = own_agent != obs_agent
    # into the root frame and out to the observer's frame (identity for same agent)
    yaw_a = np.zeros(n)
    t_a = np.zeros((n, 3))
    yaw_b = np.zeros(n)
    t_b = np.zeros((n, 3))
    if tau is not None:
        yaw_a, t_a = tau.yaw[own_agent].copy(), tau.t[own_agent].copy()
        yaw_b, t_b = tau.yaw[obs_agent].copy(), tau.t[obs_agent].copy()
        for arr in (yaw_a, yaw_b):
            arr[~cross] = 0.0
        t_a[~cross] = 0.0
        t_b[~cross] = 0.0
    pW, JTa, JWa = yaw_apply(yaw_a, t_a, pG)
    pGb, JTb, JWb = yaw_apply_inv(yaw_b, t_b, pW)
    uv = np.zeros((n, 2))
    Jk = np.zeros((n, 2, 6))
    JpG = np.zeros((n, 2, 3))
    for b in np.unique(obs_agent):
        sel = obs_agent == b
        uv[sel], Jk[sel], JpG[sel], _ = project(maps[b], obs_kf[sel], pGb[sel])
        sig = maps[b].sigma_z
        uv[sel] /= sig
        Jk[sel] /= sig
        JpG[sel] /= sig
    zw = z / np.array([maps[b].sigma_z for b in obs_agent])[:, None]
    D = JpG @ JWb  # ∂z/∂pW
    rows = tri.new_rows(n, 2)
    kf_col = np.array(lay.kf_col)
    tri.add(rows, kf_col[obs_agent] + KF_DIM * obs_kf, Jk)
    tri.add(rows, kf_col[own_agent] + KF_DIM * anchor, D @ JWa @ Jpose_a)
    fcol = np.zeros(n, int)
    for a in np.unique(own_agent):
        sel = own_agent == a
        fcol[sel] = lay.feat_col[a][own_feat[sel]]
    tri.add(rows, fcol, D @ JWa @ Jf)
    if tau is not None:
        tcol = np.array(lay.tau_col)
        tri.add(rows, tcol[own_agent], D @ JTa, mask=cross & tau.has[own_agent])
        tri.add(rows, tcol[obs_agent], JpG @ JTb, mask=cross & tau.has[obs_agent])
    res.append((uv - zw).ravel())


def linearize_single(m: AgentMap, obs_mask: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Whitened Jacobian J (rows, dim) and residual r of the agent's own cost C_j (eq 22)."""
    lay = Layout.single(m)
    tri, res = Triplets(), []
    _prior_and_imu(m, 0, tri, res)
    sel = slice(None) if obs_mask is None else obs_mask
    of, ok = m.obs_feat[sel], m.obs_kf[sel]
    zero = np.zeros(len(of), int)
    _reprojection([m], lay, None, zero, ok, m.obs_z[sel], zero, of, tri, res)
    return tri.matrix(lay.n), np.concatenate(res)


OBS_CHUNK = 5000  # reprojection rows per chunk when assembling H = JᵀJ without all of J


def _normal_eq_inplace(acc: list, J: sp.csr_matrix, r: np.ndarray) -> None:
    """acc = [H parts, g, cost] += [JᵀJ, -Jᵀr, rᵀr]. The chunks' JᵀJ are summed like a
    binary counter (two partial sums of equal chunk count are added): adding each chunk
    to the whole H would cost nnz(H) per chunk (quadratic in the problem size), this
    costs nnz log(chunks). H = _summed(acc[0])."""
    Jt = J.T.tocsr()
    parts = acc[0]
    parts.append((sp.csr_matrix(Jt @ J), 1))
    while len(parts) > 1 and parts[-2][1] == parts[-1][1]:
        (b, nb), (a, na) = parts.pop(), parts.pop()
        parts.append((a + b, na + nb))
    acc[1] = acc[1] - Jt @ r
    acc[2] += float(r @ r)


def _summed(parts: list) -> sp.csr_matrix:
    """The sum of _normal_eq_inplace's partial sums, smallest first."""
    H = None
    while parts:
        a, _ = parts.pop()
        H = a if H is None else H + a
    return H


def _as_csc_symmetric(H: sp.csr_matrix) -> sp.csc_matrix:
    """A symmetric CSR matrix's arrays are its CSC arrays (no copy)."""
    H = sp.csr_matrix(H)
    return sp.csc_matrix((H.data, H.indices, H.indptr), shape=H.shape)


def hessian_single(m: AgentMap, chunk: int = OBS_CHUNK) -> tuple[sp.csc_matrix, np.ndarray, float]:
    """(H = JᵀJ, g = -Jᵀr, rᵀr) of the agent's own cost C_j (eq 22), assembled from
    chunks of reprojection rows so that the whole Jacobian is never held (memory: H
    plus one chunk). Same numbers as linearize_single."""
    lay = Layout.single(m)
    acc = [[], np.zeros(lay.n), 0.0]
    tri, res = Triplets(), []
    _prior_and_imu(m, 0, tri, res)
    _normal_eq_inplace(acc, tri.matrix(lay.n), np.concatenate(res))
    n = len(m.obs_feat)
    for s0 in range(0, n, chunk):
        sel = slice(s0, min(n, s0 + chunk))
        of, ok = m.obs_feat[sel], m.obs_kf[sel]
        zero = np.zeros(len(of), int)
        tri, res = Triplets(), []
        _reprojection([m], lay, None, zero, ok, m.obs_z[sel], zero, of, tri, res)
        _normal_eq_inplace(acc, tri.matrix(lay.n), np.concatenate(res))
    return _as_csc_symmetric(_summed(acc[0])), acc[1], acc[2]


def residual_single(m: AgentMap) -> np.ndarray:
    """Whitened residual of the agent's own cost (Jacobians computed and discarded)."""
    return linearize_single(m)[1]


def hessian_merged(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms, chunk: int = OBS_CHUNK,
) -> tuple[sp.csc_matrix, np.ndarray, float, Layout]:
    """(H, g, rᵀr, layout) of the merged BLS (eq 33), assembled from chunks of rows like
    hessian_single (the whole merged Jacobian is never held)."""
    return linearize_merged(maps, common, tau, chunk=chunk)


def linearize_merged(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms, chunk: int | None = None,
):
    """Whitened J and r of the merged BLS (eq 33): duplicates replaced by representatives.
    With chunk: (H, g, rᵀr, layout) from chunks of reprojection rows instead (hessian_merged)."""
    N = len(maps)
    removed = [np.zeros(m.n_feat, bool) for m in maps]
    redirect = [dict() for _ in maps]
    for a, fa, b, fb in zip(common.agent_a, common.feat_a, common.agent_b, common.feat_b):
        removed[b][fb] = True
        redirect[b][fb] = (a, fa)
    lay = Layout.merged(maps, removed, tau.has)
    tri, res = Triplets(), []
    for j, m in enumerate(maps):
        _prior_and_imu(m, lay.kf_col[j], tri, res)
    acc = None
    if chunk is not None:
        acc = [[], np.zeros(lay.n), 0.0]
        _normal_eq_inplace(acc, tri.matrix(lay.n), np.concatenate(res))
        tri, res = Triplets(), []
    oa, ok, zz, wa, wf = [], [], [], [], []
    for j, m in enumerate(maps):
        own_a = np.full(len(m.obs_feat), j)
        own_f = m.obs_feat.copy()
        dup = removed[j][m.obs_feat]
        for idx in np.flatnonzero(dup):
            own_a[idx], own_f[idx] = redirect[j][m.obs_feat[idx]]
        oa.append(np.full(len(m.obs_feat), j))
        ok.append(m.obs_kf)
        zz.append(m.obs_z)
        wa.append(own_a)
        wf.append(own_f)
    oa, ok, zz, wa, wf = (np.concatenate(x) for x in (oa, ok, zz, wa, wf))
    del N
    if acc is None:
        _reprojection(maps, lay, tau, oa, ok, zz, wa, wf, tri, res)
        return tri.matrix(lay.n), np.concatenate(res), lay
    for s0 in range(0, len(oa), chunk):
        sel = slice(s0, min(len(oa), s0 + chunk))
        tri, res = Triplets(), []
        _reprojection(maps, lay, tau, oa[sel], ok[sel], zz[sel], wa[sel], wf[sel], tri, res)
        _normal_eq_inplace(acc, tri.matrix(lay.n), np.concatenate(res))
    return _as_csc_symmetric(_summed(acc[0])), acc[1], acc[2], lay


def linearize_constraints(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms, tau_col: np.ndarray,
) -> tuple[list[sp.csr_matrix], sp.csr_matrix, np.ndarray]:
    """Constraints (eq 14) linearized (eq 35): A_j (m, dim_j) per agent, A_tau (m, n_tau), c (m,).

    A_tau δx_tau + Σ A_j δx_j = -c. tau_col[j] column of agent j's transform in x_tau.
    """
    n = len(common)
    m3 = 3 * n
    n_tau = int(TAU_DIM * np.sum(tau.has))
    c = np.zeros((n, 3))
    trips = [Triplets() for _ in maps]
    for t in trips:
        t.n_rows = m3
    tri_tau = Triplets()
    tri_tau.n_rows = m3
    rows = np.arange(m3).reshape(n, 3)
    for side, sign in (("a", 1.0), ("b", -1.0)):
        agents = getattr(common, "agent_" + side)
        feats = getattr(common, "feat_" + side)
        for j in np.unique(agents):
            sel = agents == j
            m = maps[j]
            pG, Jpose, Jf = feature_in_G(m, feats[sel])
            yaw = np.full(sel.sum(), tau.yaw[j])
            tt = np.tile(tau.t[j], (sel.sum(), 1))
            pW, JT, JW = yaw_apply(yaw, tt, pG)
            c[sel] += sign * pW
            anchor = m.feat_anchor[feats[sel]]
            trips[j].add(rows[sel], KF_DIM * anchor, sign * JW @ Jpose)
            trips[j].add(rows[sel], KF_DIM * m.n_kf + FEAT_DIM * feats[sel], sign * JW @ Jf)
            if tau.has[j]:
                tri_tau.add(rows[sel], np.full(sel.sum(), tau_col[j]), sign * JT)
    A = [t.matrix(m.dim) for t, m in zip(trips, maps)]
    return A, tri_tau.matrix(n_tau), c.ravel()


def tau_columns(tau: Transforms) -> np.ndarray:
    """Column of each agent's transform within x_tau (-1 for the root)."""
    col = -np.ones(len(tau.has), int)
    col[tau.has] = TAU_DIM * np.arange(int(tau.has.sum()))
    return col


def retract_tau_inplace(tau: Transforms, d: np.ndarray) -> None:
    """x_tau += d (yaw and translation are additive)."""
    col = tau_columns(tau)
    for j in np.flatnonzero(tau.has):
        tau.yaw[j] += d[col[j]]
        tau.t[j] += d[col[j] + 1: col[j] + 4]


def positions_in_root(maps: list[AgentMap], tau: Transforms) -> np.ndarray:
    """(sum K_j, 3) keyframe positions of the component, in the root's frame."""
    return np.concatenate([tau.to_root(j, m.p_IinG) for j, m in enumerate(maps)])
