"""The hub's CM refinement on stored history (CM paper §V-C): the merged map.

The stored windows carry the agents' clone poses, observations and the IMU between clones,
so each agent becomes a single-map problem (zenvio.hub.solver.problem.AgentMap: keyframes =
every n-th clone, IMU preintegrated between them, features anchored in inverse depth from
the triangulated tracks); the RANSAC-inlier common tracks of the initialization
(zenvio.hub.service.consolidate) become the CM constraints (one representative per physical
point), sparsified on a grid when exact CM would not fit the memory budget (§V-D), and
zenvio.hub.solver.cm.solve_cm (§V-C, eqs 34-42, Theorem 2) solves every agent's keyframes,
landmarks and 4-dof transform together.

What comes out (``Refinement``): the merged map (every agent's keyframes and landmarks in the
root frame, zenvio.hub.solver.merged_map), the transforms with their covariance (App. C:
Cov(tau) = (T22 T22ᵀ)⁻¹) and, per agent, its *session anchor*: the transform that takes the
agent's own estimate at its newest merged keyframe onto the merged map's pose there
(T_AtoSession = T_kf,merged · T_kf,own⁻¹), with the App. C marginal covariance of that merged
pose -- what an agent applies to its live pose to place it in the session frame.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.geometry.align4dof import yaw_matrix
from zenvio.hub.service.consolidate import AgentHistory, ConsolidateOptions, Consolidation, triangulate_tracks
from zenvio.hub.solver.bls import GaussNewtonOptions
from zenvio.hub.solver.cm import cm_covariance, solve_cm
from zenvio.hub.solver.imu_preint import preintegrate
from zenvio.hub.solver.merged_map import MergedMap, merged_map
from zenvio.hub.solver.problem import KF_DIM, TAU_DIM, AgentMap, CommonFeatures, Transforms, tau_columns
from zenvio.hub.solver.sparsify import sparsify
from zenvio.sensors import ImuNoise


@dataclass(frozen=True)
class RefineOptions:
    """CM refinement on stored windows. max_keyframes: per agent (every n-th clone is a
    keyframe, n chosen to fit); min_observations: keyframe observations a track needs;
    max_iterations: Gauss-Newton iterations of the CM solve; prior_sigma_*: the prior of
    an agent's first keyframe beyond its pose (the windows carry no velocity or biases:
    velocity from finite differences, biases 0); min_constraints: common points needed."""

    max_keyframes: int = 60
    imu_rate_hz: float = 100.0
    min_observations: int = 3
    max_iterations: int = 6
    prior_sigma_v: float = 0.5
    prior_sigma_bg: float = 0.02
    prior_sigma_ba: float = 0.2
    min_constraints: int = 8
    # sparsification cells tried, finest first, when exact CM does not fit the budget (§V-D)
    grids_m: tuple = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def _contiguous_newest(windows) -> list:
    """The newest run of windows with consecutive ids (IMU between them is complete)."""
    ws = sorted(windows, key=lambda w: w.window_id)
    start = len(ws) - 1
    while start > 0 and ws[start - 1].window_id == ws[start].window_id - 1:
        start -= 1
    return ws[start:] if ws else []


def agent_map_from_windows(h: AgentHistory, options: RefineOptions | None = None):
    """One agent's single-map problem from its stored windows -> (AgentMap, tracks (F,)
    the track id of each feature), or (None, reason). Keyframes: every n-th clone of the
    newest contiguous windows inside the IMU coverage; features: tracks triangulated
    (``triangulate_tracks``) with >= min_observations keyframe observations, anchored at
    their first keyframe in inverse depth (alpha, beta, rho) as zenvio.hub.solver.problem expects."""

    o = options or RefineOptions()
    ws = _contiguous_newest(h.windows)
    if len(ws) < 2:
        return None, "too_few_windows"
    cal = h.calibration
    t = np.concatenate([w.clone_t for w in ws])
    q = np.concatenate([w.clone_q_ItoG for w in ws])
    p = np.concatenate([w.clone_p_IinG for w in ws])
    cov6 = [np.asarray(w.clone_covariance)[6 * k:6 * k + 6, 6 * k:6 * k + 6] for w in ws for k in range(len(w.clone_t))]
    offs = np.cumsum([0] + [len(w.clone_t) for w in ws])
    o_clone = np.concatenate([w.obs_clone + offs[i] for i, w in enumerate(ws)]).astype(np.int64)
    o_track = np.concatenate([w.obs_track_ids for w in ws]).astype(np.int64)
    o_uv = np.concatenate([w.obs_uv for w in ws])
    ti, idx = np.unique(np.concatenate([w.imu_t for w in ws]), return_index=True)
    gyro = np.concatenate([w.imu_gyro for w in ws])[idx]
    accel = np.concatenate([w.imu_accel for w in ws])[idx]
    if len(ti) < 2:
        return None, "no_imu"
    n_block = int(max(1, np.floor(1.0 / (o.imu_rate_hz * np.median(np.diff(ti))))))
    if n_block > 1:
        n = (len(ti) // n_block) * n_block
        tail = slice(n, None)

        def block(x):
            return np.concatenate([x[:n].reshape(-1, n_block, *x.shape[1:]).mean(axis=1), x[tail]])

        ti, gyro, accel = block(ti), block(gyro), block(accel)
    inside = np.flatnonzero((t >= ti[0]) & (t <= ti[-1]))
    if len(inside) < 2:
        return None, "no_imu"
    every = max(1, int(np.ceil(len(inside) / o.max_keyframes)))
    sel = inside[::every]
    kf_of = -np.ones(len(t), np.int64)
    kf_of[sel] = np.arange(len(sel))
    keep = kf_of[o_clone] >= 0
    obs_kf, obs_track, obs_z = kf_of[o_clone[keep]], o_track[keep], o_uv[keep]
    R_CtoI = np.asarray(h.R_CtoI, float)
    p_CinI = np.asarray(h.p_CinI, float)
    tri = triangulate_tracks([SimpleNamespace(clone_t=t[sel], clone_q_ItoG=q[sel], clone_p_IinG=p[sel],
                                              obs_clone=obs_kf, obs_track_ids=obs_track, obs_uv=obs_z)],
                             R_CtoI, p_CinI, ConsolidateOptions(min_observations=o.min_observations))
    if not tri:
        return None, "no_features"
    tracks = np.array(sorted(tri), np.int64)
    feat_of = {int(tk): f for f, tk in enumerate(tracks)}
    obs_feat = np.array([feat_of.get(int(tk), -1) for tk in obs_track], np.int64)
    good = obs_feat >= 0
    obs_feat, obs_kf, obs_z = obs_feat[good], obs_kf[good], obs_z[good]
    R_ItoG = Rotation.from_quat(q[sel]).as_matrix()
    p_kf, t_kf = p[sel], t[sel]
    # anchor: the first keyframe that observes each feature
    order = np.lexsort((obs_kf, obs_feat))
    first = np.r_[0, np.flatnonzero(np.diff(obs_feat[order])) + 1]
    anchor = np.zeros(len(tracks), np.int64)
    anchor[obs_feat[order][first]] = obs_kf[order][first]
    R_CtoG = R_ItoG[anchor] @ R_CtoI
    p_CinG = p_kf[anchor] + np.einsum("nij,j->ni", R_ItoG[anchor], p_CinI)
    pts = np.array([tri[int(tk)] for tk in tracks])
    pc = np.einsum("nji,nj->ni", R_CtoG, pts - p_CinG)
    if np.any(pc[:, 2] <= 0):
        keepf = pc[:, 2] > 0
        return None, f"{int((~keepf).sum())} features behind their anchor"
    param = np.column_stack([pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2], 1.0 / pc[:, 2]])
    v = np.gradient(p_kf, t_kf, axis=0) if len(t_kf) > 1 else np.zeros_like(p_kf)
    z3 = np.zeros((len(t_kf), 3))
    noise = cal.imu_noise if cal is not None else ImuNoise()
    pre = preintegrate(ti, gyro, accel, t_kf, z3[:-1], z3[:-1], noise)
    prior = np.zeros((15, 15))
    c0 = cov6[sel[0]]
    prior[:6, :6] = 0.5 * (c0 + c0.T) + 1e-10 * np.eye(6)
    prior[6:9, 6:9] = o.prior_sigma_v ** 2 * np.eye(3)
    prior[9:12, 9:12] = o.prior_sigma_bg ** 2 * np.eye(3)
    prior[12:15, 12:15] = o.prior_sigma_ba ** 2 * np.eye(3)
    sigma_z = (cal.pixel_sigma / cal.camera.fx) if cal is not None else 1e-3
    m = AgentMap(agent_id=int(h.num), t_kf=t_kf, R_ItoG=R_ItoG, p_IinG=p_kf.copy(), v_IinG=v, bg=z3.copy(),
                 ba=z3.copy(), feat_anchor=anchor, feat_param=param, obs_feat=obs_feat, obs_kf=obs_kf, obs_z=obs_z,
                 sigma_z=float(sigma_z), R_CtoI=R_CtoI, p_CinI=p_CinI, pre=pre,
                 prior_mean=(R_ItoG[0].copy(), p_kf[0].copy(), v[0].copy(), z3[0].copy(), z3[0].copy()),
                 prior_cov=prior, gravity=float(cal.gravity_mps2) if cal is not None else 9.81)
    return m, tracks


def common_constraints(order: list[str], feat_of: list[dict], inlier_tracks: dict):
    """CommonFeatures (component-local agent indices) from the RANSAC-inlier common
    tracks: points linked across agents are grouped (union-find); a group holding two
    features of one agent is dropped (a wrong match); the lowest agent's feature is the
    representative of the others, so every duplicate appears once and no representative
    is a duplicate (full row rank, Theorem 2)."""

    idx = {a: i for i, a in enumerate(order)}
    parent: dict = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (a, b), pairs in inlier_tracks.items():
        if a not in idx or b not in idx:
            continue
        ia, ib = idx[a], idx[b]
        for ta, tb in pairs:
            fa, fb = feat_of[ia].get(int(ta)), feat_of[ib].get(int(tb))
            if fa is None or fb is None:
                continue
            ra, rb = find((ia, fa)), find((ib, fb))
            if ra != rb:
                parent[ra] = rb
    groups: dict = {}
    for x in list(parent):
        groups.setdefault(find(x), []).append(x)
    rows = []
    for members in groups.values():
        agents_in = [m[0] for m in members]
        if len(members) < 2 or len(set(agents_in)) != len(agents_in):
            continue
        members.sort()
        rep = members[0]
        rows += [(rep[0], rep[1], m[0], m[1]) for m in members[1:]]
    if not rows:
        return CommonFeatures.empty()
    r = np.array(rows, np.int64)
    return CommonFeatures(r[:, 0], r[:, 1], r[:, 2], r[:, 3])


def refine_memory_bytes(n_constraints: int, n_kf: int, n_feat: int) -> float:
    """Predicted peak bytes of the CM refinement: the dense m x m systems (K^T K, T11..)
    for m = 3 constraints and the sparse factors / Jacobians of the agents' problems."""
    m = 3 * n_constraints
    return 4 * 8.0 * m * m + 2000.0 * (15 * n_kf + 3 * n_feat)


@dataclass
class Refinement:
    """One CM refinement: transforms {agent_id: (q_AtoRoot (4,), p_AinRoot (3,), covariance (6, 6)
    [dtheta, dp])} of the refined component, or None (``stats["reason"]`` says why); the
    merged map (agent ids: the wire ids); anchors {agent_id: (t s, q_AtoSession (4,),
    p_AinSession (3,), covariance (6, 6))}; solution: the refined (yaw, t) per agent, in the
    form ``refine``'s ``warm`` takes; stats: floats and the reason."""

    transforms: dict | None
    stats: dict
    merged: MergedMap | None = None
    anchors: dict = field(default_factory=dict)
    solution: dict = field(default_factory=dict)  # {agent_id: (yaw, t (3,))}: the next refine's ``warm``


def transform_covariance6(cov4: np.ndarray | None, roll_pitch_sigma: float) -> np.ndarray:
    """[yaw, t] covariance (4, 4) -> AgentTransform's (6, 6) over [dtheta, dp] (dtheta_z =
    dyaw; roll and pitch fixed by gravity, roll_pitch_sigma² each)."""
    out = np.zeros((6, 6))
    out[0, 0] = out[1, 1] = roll_pitch_sigma ** 2
    if cov4 is not None:
        idx = [2, 3, 4, 5]
        out[np.ix_(idx, idx)] = 0.5 * (cov4 + cov4.T)
    return out


def anchor_of(own_R: np.ndarray, own_p: np.ndarray, R_root: np.ndarray, p_root: np.ndarray):
    """T_AtoSession (R (3, 3), p (3,)) with T_AtoSession · T_own = T_merged at one keyframe."""
    R = R_root @ own_R.T
    return R, p_root - R @ own_p


def pose_in_root_jacobian(yaw: float, p_kf: np.ndarray) -> np.ndarray:
    """d[dtheta_root, dp_root] / d[dtheta_kf, dp_kf, dyaw, dt] (6, 10) for R_root = R_z(yaw) R,
    p_root = R_z(yaw) p + t (global error states, as the maps' retraction)."""
    Rz = yaw_matrix(yaw)
    ez = np.array([0.0, 0.0, 1.0])
    J = np.zeros((6, 10))
    J[:3, :3] = Rz
    J[:3, 6] = ez
    J[3:, 3:6] = Rz
    J[3:, 6] = np.cross(ez, Rz @ p_kf)
    J[3:, 7:10] = np.eye(3)
    return J


def choose_constraints(maps, common: CommonFeatures, tau: Transforms, n_kf: int, n_feat: int,
                       limit_bytes: float | None, grids_m, rng) -> tuple[CommonFeatures | None, object, float]:
    """The finest constraint set whose predicted memory fits: exact CM, else the sparsified
    sets on ``grids_m`` (finest first). -> (kept or None, grid "exact" | metres | None,
    predicted bytes of the last candidate tried)."""
    need = refine_memory_bytes(len(common), n_kf, n_feat)
    if limit_bytes is None or need <= limit_bytes:
        return common, "exact", need
    for g in grids_m:
        kept, _ = sparsify(maps, common, tau, float(g), rng)
        need = refine_memory_bytes(len(kept), n_kf, n_feat)
        if need <= limit_bytes:
            return kept, float(g), need
    return None, None, need


def refine(agents: list[AgentHistory], result: Consolidation, options: RefineOptions | None = None,
           memory_limit_bytes: float | None = None, warm: dict | None = None,
           roll_pitch_sigma: float = 1e-4) -> Refinement:
    """CM refinement of an initialization (module doc).

    warm: {agent_id: (yaw, t (3,))} of the previous refinement, relative to the same root:
    the solve starts from it for the agents it holds (incremental), from the 4-dof
    initialization for the others. An agent whose windows give no single-map problem (too few,
    no IMU, corrupt) is left out of the solve and keeps its 4-dof transform
    (stats["skipped_agents"]). Returns a Refinement whose transforms are None, with
    stats["reason"], when it cannot run: fewer than two agents (or not the root) left, too few constraints,
    over the memory limit even on the coarsest grid (stats["smallest_budget_bytes"] then
    says what would do), or a failed solve.
    """

    o = options or RefineOptions()
    t0 = time.perf_counter()
    by_id = {a.agent_id: a for a in agents}
    order = [result.root] + sorted(a for a in result.transforms if a != result.root)
    if len(order) < 2:
        return Refinement(None, {"reason": "one_agent"})
    maps, feat_of, skipped, kept_order = [], [], {}, []
    for aid in order:
        m, tracks = agent_map_from_windows(by_id[aid], o)
        if m is None:  # an agent whose windows give no problem stays at its 4-dof placement
            skipped[aid] = tracks
            continue
        kept_order.append(aid)
        maps.append(m)
        feat_of.append({int(tk): f for f, tk in enumerate(tracks)})
    if order[0] in skipped or len(kept_order) < 2:
        why = "; ".join(f"agent {a}: {r}" for a, r in skipped.items()) or "one_agent"
        return Refinement(None, {"reason": why})
    order = kept_order
    common = common_constraints(order, feat_of, result.inlier_tracks)
    n_kf, n_feat = sum(m.n_kf for m in maps), sum(m.n_feat for m in maps)
    stats = {"constraints_available": float(len(common)), "keyframes": float(n_kf), "features": float(n_feat),
             "skipped_agents": float(len(skipped))}
    if len(common) < o.min_constraints:
        return Refinement(None, {**stats, "reason": "too_few_constraints"})
    yaw, tr = np.zeros(len(order)), np.zeros((len(order), 3))
    warm_used = 0
    for i, aid in enumerate(order):
        if i and warm is not None and aid in warm:
            yaw[i], tr[i] = float(warm[aid][0]), np.asarray(warm[aid][1], float)
            warm_used += 1
            continue
        q, p, _ = result.transforms[aid]
        R = Rotation.from_quat(q).as_matrix()
        yaw[i], tr[i] = np.arctan2(R[1, 0], R[0, 0]), p
    has = np.ones(len(order), bool)
    has[0] = False
    tau0 = Transforms(yaw, tr, has)
    kept, grid, need = choose_constraints(maps, common, tau0, n_kf, n_feat, memory_limit_bytes, o.grids_m,
                                          np.random.default_rng(0))
    stats.update(predicted_bytes=need, warm_started_agents=float(warm_used))
    if kept is None:
        return Refinement(None, {**stats, "reason": "memory_budget", "smallest_budget_bytes": need})
    if len(kept) < o.min_constraints:
        return Refinement(None, {**stats, "reason": "too_few_constraints"})
    stats.update(constraints=float(len(kept)), grid_m=0.0 if grid == "exact" else float(grid))
    try:
        om, tau, info, F = solve_cm(maps, kept, tau0, None, GaussNewtonOptions(max_iterations=o.max_iterations),
                                    keep_factors=True)
    except Exception as exc:  # a refinement that fails leaves the initialization standing
        return Refinement(None, {**stats, "reason": f"solve failed: {exc}"})
    if not (np.all(np.isfinite(tau.yaw)) and np.all(np.isfinite(tau.t))):
        return Refinement(None, {**stats, "reason": "solve diverged"})
    col = tau_columns(tau)
    out = {}
    for i, aid in enumerate(order):
        q = Rotation.from_matrix(yaw_matrix(tau.yaw[i])).as_quat()
        c4 = info.tau_cov[col[i]:col[i] + TAU_DIM, col[i]:col[i] + TAU_DIM] if col[i] >= 0 else None
        out[aid] = (q, tau.t[i].copy(), transform_covariance6(c4, roll_pitch_sigma) if i else np.zeros((6, 6)))
    for aid in skipped:  # placed, as before, by the initialization
        out[aid] = result.transforms[aid]
    mm = merged_map(om, tau, kept, info.tau_cov, "cm", grid)
    for a, aid in zip(mm.agents, order):
        a.agent_id = aid
    # session anchors at each agent's newest keyframe, with the App. C marginal of that pose
    anchors = {}
    for i, aid in enumerate(order):
        k = om[i].n_kf - 1
        sel = [(i, KF_DIM * k + np.arange(6))] + ([("tau", col[i] + np.arange(TAU_DIM))] if col[i] >= 0 else [])
        P = cm_covariance(F, [m.dim for m in om], sel)
        J = pose_in_root_jacobian(float(tau.yaw[i]), om[i].p_IinG[k])
        cov = J[:, :6] @ P[:6, :6] @ J[:, :6].T if col[i] < 0 else J @ P @ J.T
        a = mm.agents[i]
        R, p = anchor_of(maps[i].R_ItoG[k], maps[i].p_IinG[k], Rotation.from_quat(a.q_ItoRoot[k]).as_matrix(),
                         a.p_IinRoot[k])
        anchors[aid] = (float(om[i].t_kf[k]), Rotation.from_matrix(R).as_quat(), p, 0.5 * (cov + cov.T))
    del F
    mm.stats = {"iterations": info.iterations, "converged": bool(info.converged), "constraint_dim": 3 * len(kept)}
    stats.update(iterations=float(info.iterations), converged=float(bool(info.converged)),
                 refine_s=time.perf_counter() - t0,
                 max_shift_m=float(np.max(np.linalg.norm(tau.t - tr, axis=1))),
                 max_yaw_change_rad=float(np.max(np.abs(np.angle(np.exp(1j * (tau.yaw - yaw)))))))
    solution = {aid: (float(tau.yaw[i]), tau.t[i].copy()) for i, aid in enumerate(order)}
    return Refinement(out, stats, mm, anchors, solution)
