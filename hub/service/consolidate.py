"""The hub's periodic consolidation on stored history: the CM paper's "Initialization"
level merge (Guo et al. §V-B), from what agents publish (keyframes and windows).

1. Per agent, the features of its stored windows are triangulated in the agent's own
   frame from the agent's clone poses (linear least-squares ray intersection; the poses
   are the agent's estimates, not re-optimized: no single-map BLS here).
2. Inter-agent common features: every stored keyframe of agent a is queried against the
   keyframes of the agents b > a in a KeyframeDatabase (places/, the same index the
   agents' fusion uses); a verified match gives pairs (track of a, track of b).
3. Per agent pair, the matched features triangulated in both frames give 3-D/3-D
   correspondences; geometry/align4dof's RANSAC (2-point minimal solver, eqs 26-30 with
   the quartic of App. A) estimates x_a = R_z(theta) x_b + p (4-dof, gravity-aligned
   frames).
4. The maximum spanning tree of the agent graph (weights = RANSAC inliers, scipy
   csgraph) chains the pairwise transforms to the root (§V-B2); covariances are
   propagated to first order along the chain.

Why triangulated features rather than the pose estimates of matched keyframes: a
keyframe match fixes the relative camera pose only up to scale (essential matrix), and
two matched keyframes are not at the same place, so their poses alone do not give the
transform between frames; the features' 3-D positions in each frame do, and are what
the paper's 4-dof initialization uses.

5. Refinement: the CM solve on the stored windows (zenvio.hub.service.cm_refine), whose
   merged map is the hub's product.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial.transform import Rotation

from zenvio.geometry.align4dof import Align4DofOptions, ransac_align_4dof, yaw_matrix
from zenvio.geometry.so3 import skew
from zenvio.geometry.triangulation import intersect_rays, rays_in_G
from zenvio.places import KeyframeDatabase, PlaceKeyframe
from zenvio.protocol import messages


@dataclass
class AgentHistory:
    """What consolidation reads of one agent: agent_id (wire id), num (the integer id the
    store and the keyframe database use), windows and keyframes (decoded messages), and
    the camera-to-IMU extrinsics R_CtoI (3, 3), p_CinI (3,) (identity if unknown)."""

    agent_id: str
    num: int
    windows: list = field(default_factory=list)
    keyframes: list = field(default_factory=list)
    R_CtoI: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_CinI: np.ndarray = field(default_factory=lambda: np.zeros(3))
    calibration: object = None  # zenvio.sensors.Calibration from AgentInfo (IMU noise, pixel sigma)


@dataclass(frozen=True)
class ConsolidateOptions:
    """min_observations / min_parallax_deg / max_reproj: triangulation gates (reprojection
    error in normalized image units); min_depth_m: in front of every observing camera;
    min_common_features: matched triangulated features a pair needs before RANSAC;
    roll_pitch_sigma_rad: the (gravity-fixed) roll/pitch std reported in covariances."""

    min_observations: int = 3
    min_parallax_deg: float = 2.0
    max_reproj: float = 0.01
    min_depth_m: float = 0.1
    min_common_features: int = 8
    roll_pitch_sigma_rad: float = 1e-4
    align: Align4DofOptions = field(default_factory=Align4DofOptions)


@dataclass
class Consolidation:
    """root: wire id of the root agent; transforms: {agent_id: (q_AtoRoot (4,) xyzw,
    p_AinRoot (3,), covariance (6, 6) [dtheta, dp])} for the root's component;
    pairs: [{"agents", "matches", "inliers", "ok", "reason"}]; stats: floats."""

    root: str
    transforms: dict
    common_features: int
    pairs: list
    components: list
    stats: dict
    inlier_tracks: dict = field(default_factory=dict)  # {(agent_id a, agent_id b): (K, 2) tracks}
    initialization: dict | None = None  # the 4-dof transforms, when ``transforms`` were refined
    anchors: list = field(default_factory=list)  # messages.SessionAnchor per agent, after a CM refinement


def triangulate_tracks(windows, R_CtoI, p_CinI, options: ConsolidateOptions | None = None) -> dict[int, np.ndarray]:
    """{track id: p_FinG (3,)} from the windows' observations and clone poses.

    Each observation (normalized uv) of clone k is a ray from the camera centre
    p_CinG = p_IinG + R_ItoG p_CinI along R_CtoG [u, v, 1], R_CtoG = R_ItoG R_CtoI,
    intersected per track by zenvio.geometry.triangulation. Gates: observations, parallax,
    depth, reprojection.
    """
    o = options or ConsolidateOptions()
    R_CtoI = np.asarray(R_CtoI, float)
    p_CinI = np.asarray(p_CinI, float)
    tids, uvs, cents, Rcg = [], [], [], []
    for w in windows:
        if len(w.obs_clone) == 0 or len(w.clone_t) == 0:
            continue
        R_ItoG = Rotation.from_quat(w.clone_q_ItoG).as_matrix()
        k = w.obs_clone
        tids.append(w.obs_track_ids)
        uvs.append(w.obs_uv)
        cents.append((w.clone_p_IinG + R_ItoG @ p_CinI)[k])
        Rcg.append((R_ItoG @ R_CtoI)[k])
    if not tids:
        return {}
    tid = np.concatenate(tids)
    order = np.argsort(tid, kind="stable")
    tid, uv, Rc = tid[order], np.concatenate(uvs)[order], np.concatenate(Rcg)[order]
    d, c = rays_in_G(Rc, np.concatenate(cents)[order], uv)
    starts = np.r_[0, np.flatnonzero(np.diff(tid)) + 1]
    counts = np.diff(np.r_[starts, len(tid)])
    group = np.repeat(np.arange(len(starts)), counts)
    x, ok, min_cos = intersect_rays(d, c, starts)
    ok &= (counts >= o.min_observations) & (min_cos < np.cos(np.deg2rad(o.min_parallax_deg)))
    # depth and reprojection of every observation
    pc = np.einsum("nji,nj->ni", Rc, x[group] - c)
    front = pc[:, 2] > o.min_depth_m
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(pc[:, :2] / pc[:, 2:3] - uv, axis=1)
    good_obs = front & (err < o.max_reproj)
    ok &= np.logical_and.reduceat(good_obs, starts)
    return {int(t): x[i] for i, t in zip(np.flatnonzero(ok), tid[starts][ok])}


def pose_variance(windows) -> tuple[float, float]:
    """(mean yaw variance rad², mean per-axis position variance m²) of the windows' clones
    (their 6x6 diagonal blocks, [dtheta, dp] with dtheta in the agent's frame)."""
    yaw, pos = [], []
    for w in windows:
        K = len(w.clone_t)
        if K == 0:
            continue
        d = np.diag(w.clone_covariance).reshape(K, 6)
        yaw.append(d[:, 2])
        pos.append(d[:, 3:].mean(axis=1))
    if not yaw:
        return 0.0, 0.0
    return float(np.mean(np.concatenate(yaw))), float(np.mean(np.concatenate(pos)))


def places_keyframe(kf: messages.Keyframe, num: int) -> PlaceKeyframe:
    """A wire keyframe as an entry of the keyframe database, under the store's agent number."""
    return PlaceKeyframe(num, int(kf.frame_id), float(kf.t), kf.keypoints, kf.descriptors, kf.track_ids,
                         kf.q_ItoG, kf.p_IinG)


def common_tracks(agents: list[AgentHistory], places_options=None) -> tuple[dict, dict]:
    """{(i, j): (K, 2) int64 [track of agents[i], track of agents[j]]} for i < j, from
    verified keyframe matches in a KeyframeDatabase of the agents' keyframes; and stats."""

    db = KeyframeDatabase(places_options)
    num_to_idx = {a.num: i for i, a in enumerate(agents)}
    for a in agents:
        for kf in a.keyframes:
            if len(kf.track_ids):
                db.add(places_keyframe(kf, a.num))
    found: dict = {}
    queried = matched = 0
    for i, a in enumerate(agents):
        later = [b.num for b in agents[i + 1:]]
        if not later:
            break
        for kf in a.keyframes:
            if not len(kf.track_ids):
                continue
            queried += 1
            for m in db.query(kf.keypoints, kf.descriptors, kf.track_ids, agents=later, max_per_agent=1):
                matched += 1
                found.setdefault((i, num_to_idx[m.agent_id]), []).append(m.pairs)
    pairs = {k: np.unique(np.concatenate(v), axis=0) for k, v in found.items()}
    return pairs, {"keyframes_indexed": float(len(db)), "keyframes_queried": float(queried),
                   "place_matches": float(matched)}


def compose_jacobians(R_p: np.ndarray, t_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J_p, J_e) (6, 6) of T_c = T_p ∘ T_e (R_c = R_p R_e, t_c = R_p t_e + t_p) for
    [dtheta, dp] errors with the left perturbation R = Exp(dtheta) R_hat, t = t_hat + dp:
    dtheta_c = dtheta_p + R_p dtheta_e; dp_c = dp_p + R_p dt_e - [R_p t_e]x dtheta_p."""
    Jp = np.eye(6)
    Jp[3:, :3] = -skew(R_p @ t_e)
    Je = np.zeros((6, 6))
    Je[:3, :3] = R_p
    Je[3:, 3:] = R_p
    return Jp, Je


def inverse_jacobian(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(6, 6) Jacobian of T^-1 = (R^T, -R^T t) w.r.t. T's [dtheta, dp] (left perturbation):
    dtheta' = -R^T dtheta; dp' = -R^T [t]x dtheta - R^T dp."""
    J = np.zeros((6, 6))
    J[:3, :3] = -R.T
    J[3:, :3] = -R.T @ skew(t)
    J[3:, 3:] = -R.T
    return J


def consolidate(agents: list[AgentHistory], rng: np.random.Generator, options: ConsolidateOptions | None = None,
                places_options=None) -> Consolidation:
    """Initialization-level merge of the agents' stored history (see module doc)."""
    o = options or ConsolidateOptions()
    t0 = time.perf_counter()
    agents = sorted(agents, key=lambda a: a.num)
    N = len(agents)
    tracks = [triangulate_tracks(a.windows, a.R_CtoI, a.p_CinI, o) for a in agents]
    pose_var = [pose_variance(a.windows) for a in agents]
    t_tri = time.perf_counter() - t0
    matches, mstats = common_tracks(agents, places_options) if N > 1 else ({}, {})
    W = np.zeros((N, N))
    edge: dict = {}
    pair_rows = []
    inlier_tracks: dict = {}
    for (i, j), pr in sorted(matches.items()):
        sel = [(tracks[i][ta], tracks[j][tb]) for ta, tb in pr if ta in tracks[i] and tb in tracks[j]]
        row = {"agents": [agents[i].agent_id, agents[j].agent_id], "matches": int(len(pr)),
               "triangulated": len(sel), "inliers": 0, "ok": False, "reason": None}
        pair_rows.append(row)
        if len(sel) < o.min_common_features:
            row["reason"] = "too_few_common_features"
            continue
        x_i = np.array([s[0] for s in sel])
        x_j = np.array([s[1] for s in sel])
        al = ransac_align_4dof(x_i, x_j, rng, o.align)  # x_i = R_z(theta) x_j + p: T_jtoi
        n_in = int(al.inliers.sum())
        row.update(inliers=n_in, rms_m=al.rms_m, theta_rad=al.theta, reason=al.degenerate)
        if not al.ok or n_in < o.min_common_features:
            row["reason"] = row["reason"] or "too_few_inliers"
            continue
        row["ok"] = True
        W[i, j] = W[j, i] = n_in
        pr_sel = np.array([(ta, tb) for ta, tb in pr if ta in tracks[i] and tb in tracks[j]], np.int64)
        inlier_tracks[(agents[i].agent_id, agents[j].agent_id)] = pr_sel[al.inliers]
        # Edge covariance [dtheta, dp] of T_jtoi (first order). Yaw: the solver's std plus
        # the two agents' own (mean) yaw uncertainty, since the features inherit it.
        # Translation (eq 30: p = mean(x_i) - R mean(x_j)): the mean of n_in residuals of
        # spread rms, the agents' own position uncertainty, and the yaw error levered by
        # the features' centroid: dp = [R xbar_j]x e_z dyaw.
        var_yaw = al.yaw_sigma_rad ** 2 + pose_var[i][0] + pose_var[j][0]
        var_t = al.rms_m ** 2 / n_in + pose_var[i][1] + pose_var[j][1]
        lever = skew(yaw_matrix(al.theta) @ x_j[al.inliers].mean(axis=0))[:, 2]
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = o.roll_pitch_sigma_rad ** 2
        cov[2, 2] = var_yaw
        cov[3:, 3:] = var_t * np.eye(3) + var_yaw * np.outer(lever, lever)
        cov[3:, 2] = cov[2, 3:] = var_yaw * lever
        edge[(i, j)] = (al.theta, np.asarray(al.p_G2inG1, float), cov)
    # maximum spanning tree: weights turned positive and decreasing in the inlier count
    Wt = np.where(W > 0, W.max() + 1.0 - W, 0.0) if W.any() else W
    mst = minimum_spanning_tree(sp.csr_matrix(Wt))
    T = ((mst + mst.T) > 0).astype(float)
    n_comp, labels = connected_components(T, directed=False)
    comps = [list(np.flatnonzero(labels == c)) for c in range(n_comp)]
    comps.sort(key=lambda m: (-len(m), min(agents[k].num for k in m)))
    root = comps[0][0] if comps else 0
    order, pred = breadth_first_order(T, root, directed=False) if N else (np.zeros(0, int), None)
    yaw = {root: 0.0}
    trans = {root: np.zeros(3)}
    covs = {root: np.zeros((6, 6))}
    tree_common = 0
    for c in order[1:]:
        p = int(pred[c])
        if (p, c) in edge:  # x_p = R x_c + t
            th, t, ce = edge[(p, c)]
            tree_common += int(W[p, c])
        else:  # stored as x_c = R x_p + t: invert
            th0, t0_, ce = edge[(c, p)]
            tree_common += int(W[p, c])
            th = -th0
            t = -yaw_matrix(th) @ t0_
            J = inverse_jacobian(yaw_matrix(th0), t0_)
            ce = J @ ce @ J.T
        Rp = yaw_matrix(yaw[p])
        yaw[c] = yaw[p] + th
        trans[c] = Rp @ t + trans[p]
        Jp, Je = compose_jacobians(Rp, t)
        covs[c] = Jp @ covs[p] @ Jp.T + Je @ ce @ Je.T
    transforms = {}
    for k in order:
        q = Rotation.from_matrix(yaw_matrix(yaw[k])).as_quat()
        cov = 0.5 * (covs[k] + covs[k].T)
        transforms[agents[k].agent_id] = (q, trans[k], cov)
    stats = {
        "level_initialization": 1.0,
        "agents": float(N),
        "components": float(n_comp),
        "separate_agents": float(sum(len(c) == 1 for c in comps)),
        "merged_agents": float(len(order)),
        "windows_used": float(sum(len(a.windows) for a in agents)),
        "keyframes_used": float(sum(len(a.keyframes) for a in agents)),
        "tracks_triangulated": float(sum(len(t) for t in tracks)),
        "pairs_matched": float(len(matches)),
        "pairs_aligned": float(len(edge)),
        "triangulate_s": t_tri,
        "run_s": time.perf_counter() - t0,
        **mstats,
    }
    return Consolidation(agents[root].agent_id if N else "", transforms, tree_common, pair_rows,
                         [[agents[k].agent_id for k in c] for c in comps], stats, inlier_tracks)


def merge_result(result: Consolidation, hub_id: str, seq: int, t: float) -> messages.MergeResult:
    """The MergeResult message of a consolidation (iterations 0: initialization only;
    after a CM refinement, its iterations and constraint dimension)."""
    trs = [messages.AgentTransform(aid, q, p, cov) for aid, (q, p, cov) in sorted(result.transforms.items())]
    it = int(result.stats.get("refine_iterations", 0))
    dim = int(3 * result.stats.get("refine_constraints", 0)) if it else 0
    return messages.MergeResult(hub_id, int(seq), float(t), result.root, trs, iterations=it, constraint_dim=dim,
                             common_features=int(result.common_features),
                             solve_time_s=float(result.stats.get("run_s", 0.0) + result.stats.get("refine_s", 0.0)),
                             stats={k: float(v) for k, v in result.stats.items()}, anchors=list(result.anchors))
