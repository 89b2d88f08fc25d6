"""ATE, RPE and NEES of an estimated trajectory against ground truth (ARCHITECTURE.md "Metrics").

Pure functions on numpy arrays, evo style. Conventions:

- Association: each estimated pose is paired with the ground-truth sample *nearest in
  time*, if it is within ``max_dt`` seconds (default 1 ms), exactly as evo's
  ``sync.associate_trajectories`` with ``SyncMethod.nearest_time`` (ties go to the
  earlier sample). Estimates with no truth within ``max_dt`` are left out and
  counted (``n_unmatched``). Truth is not interpolated: the simulator's truth
  is at IMU rate, which holds every camera time, so nearest matching is exact there, and
  for files it gives the same numbers as evo.
- Orientation error is a LEFT (global) perturbation (zenvio.sensors, core/sensors.py):
  ``e_theta = Log(R_true R_est^T)``, position error ``e_p = p_true - p_est``; the pose
  covariance (N, 6, 6) is ordered [dtheta, dp].
- ATE (per run): RMSE over all associated poses of ||e_p|| (m) and of the rotation angle
  ||e_theta|| (deg), after the requested alignment (none / se3 / 4dof).
- RPE (CI-VIO paper Tables VII–VIII, OpenVINS ov_eval style): for every associated pose
  k and segment length d, the first later pose j whose distance travelled along the
  *true* path is >= d; error of the relative pose T_k^-1 T_j of the estimate against the
  truth's; mean over all such pairs of the rotation angle (deg) and position norm (m).
  RPE is invariant to any rigid transform of either trajectory, so it needs no alignment.
  Default segment lengths: 10 %, 20 %, 30 %, 40 %, 50 % of the true path length, each
  snapped to a "nice" length 1, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k m (a 147 m path gives
  15, 30, 40, 60, 80 m). The paper uses fixed lengths for its ~140 m and ~500 m paths
  (Tables VII-VIII); scaling keeps every segment populated by many pairs on paths of
  any length, and snapping makes agents of similar path length share keys.
- NEES: raw 3-dof e^T P^-1 e for position (P = cov[3:6, 3:6]) and for orientation
  (P = cov[0:3, 0:3]), averaged over time; 3 is consistent.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.eval.align import align_4dof, align_se3, align_sim3, yaw_matrix

DEFAULT_MAX_DT = 1e-3  # s
RPE_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5)
ALIGN_MODES = ("none", "se3", "sim3", "4dof")


# --------------------------------------------------------------------------- association
def associate(est_t: np.ndarray, gt_t: np.ndarray, max_dt: float = DEFAULT_MAX_DT
              ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-time association (evo ``matching_time_indices`` semantics, vectorized).

    est_t (N,) s, gt_t (M,) s sorted ascending -> (i_est (K,), i_gt (K,)) int arrays,
    i_est increasing, with |est_t[i_est] - gt_t[i_gt]| <= max_dt.
    """
    est_t = np.asarray(est_t, dtype=float).reshape(-1)
    gt_t = np.asarray(gt_t, dtype=float).reshape(-1)
    empty = np.zeros(0, dtype=np.int64)
    if len(est_t) == 0 or len(gt_t) == 0:
        return empty, empty.copy()
    if np.any(np.diff(gt_t) < 0):
        raise ValueError("associate: ground-truth times must be sorted ascending")
    in_range = (est_t >= gt_t[0] - max_dt) & (est_t <= gt_t[-1] + max_dt)
    idx = np.minimum(np.searchsorted(gt_t, est_t, side="right"), len(gt_t) - 1)
    diff_ub = gt_t[idx] - est_t
    diff_lb = np.where(idx > 0, est_t - gt_t[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_dt) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_dt) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    i_gt = np.where(take_ub, idx, idx - 1)
    i_est = np.nonzero(ok)[0].astype(np.int64)
    return i_est, i_gt[ok].astype(np.int64)


def _pairs(est, truth, max_dt: float):
    """Associated arrays: (i_est, i_gt, R_est Rotation, p_est, R_gt Rotation, p_gt)."""
    if len(est.t) == 0:
        raise ValueError("no estimated poses to evaluate")
    if np.any(np.diff(np.asarray(est.t, dtype=float)) < 0):
        raise ValueError("estimated pose times must be sorted ascending")
    i_est, i_gt = associate(est.t, truth.t, max_dt)
    if len(i_est) == 0:
        raise ValueError(
            f"no estimated pose is within {max_dt} s of a ground-truth time "
            f"(estimate spans {est.t[0]:.3f}..{est.t[-1]:.3f} s, truth "
            f"{truth.t[0]:.3f}..{truth.t[-1]:.3f} s)")
    R_est = Rotation.from_quat(np.asarray(est.q_ItoG, dtype=float)[i_est])
    R_gt = Rotation.from_quat(np.asarray(truth.q_ItoG, dtype=float)[i_gt])
    p_est = np.asarray(est.p_IinG, dtype=float)[i_est]
    p_gt = np.asarray(truth.p_IinG, dtype=float)[i_gt]
    return i_est, i_gt, R_est, p_est, R_gt, p_gt


def alignment(p_est: np.ndarray, p_gt: np.ndarray, align: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t (3,), scale) mapping the estimate onto the truth for ``align`` mode:
    p_gt ≈ scale R p_est + t (scale 1 but for sim3)."""
    if align == "none":
        return np.eye(3), np.zeros(3), 1.0
    if align == "se3":
        return (*align_se3(p_est, p_gt), 1.0)
    if align == "sim3":
        return align_sim3(p_est, p_gt)
    if align == "4dof":
        yaw, t = align_4dof(p_est, p_gt)
        return yaw_matrix(yaw), t, 1.0
    raise ValueError(f"align must be one of {', '.join(ALIGN_MODES)}, got {align!r}")


def pose_errors(est, truth, align: str = "none", max_dt: float = DEFAULT_MAX_DT) -> dict:
    """Per-pose errors after alignment.

    -> dict(t (K,) s, pos_err_m (K,), rot_err_deg (K,), e_p (K, 3) = p_true - p_est,
    e_theta (K, 3) rad = Log(R_true R_est^T), i_est, i_gt, R_align (3, 3), t_align (3,),
    scale_align, n_unmatched).
    """
    i_est, i_gt, R_est, p_est, R_gt, p_gt = _pairs(est, truth, max_dt)
    R_a, t_a, s_a = alignment(p_est, p_gt, align)
    p_est_a = s_a * p_est @ R_a.T + t_a
    R_est_a = Rotation.from_matrix(R_a) * R_est
    e_p = p_gt - p_est_a
    e_theta = (R_gt * R_est_a.inv()).as_rotvec()
    return {
        "t": np.asarray(est.t, dtype=float)[i_est],
        "pos_err_m": np.linalg.norm(e_p, axis=1),
        "rot_err_deg": np.degrees(np.linalg.norm(e_theta, axis=1)),
        "e_p": e_p,
        "e_theta": e_theta,
        "i_est": i_est,
        "i_gt": i_gt,
        "R_align": R_a,
        "t_align": t_a,
        "scale_align": s_a,
        "n_unmatched": int(len(est.t) - len(i_est)),
    }


# --------------------------------------------------------------------------- ATE
def ate(est, truth, align: str = "none", max_dt: float = DEFAULT_MAX_DT) -> dict:
    """Absolute trajectory error of one run.

    est: PoseEstimates, truth: AgentTruth, align "none" | "se3" | "sim3" | "4dof" ->
    dict(ate_pos_m, ate_rot_deg (RMSE over associated poses), n, n_unmatched, align,
    and for alignment: align_R (3x3 list), align_t (3 list), for sim3 align_scale).
    """
    e = pose_errors(est, truth, align, max_dt)
    out = {
        "ate_pos_m": float(np.sqrt(np.mean(e["pos_err_m"] ** 2))),
        "ate_rot_deg": float(np.sqrt(np.mean(e["rot_err_deg"] ** 2))),
        "n": int(len(e["t"])),
        "n_unmatched": e["n_unmatched"],
        "align": align,
    }
    if align != "none":
        out["align_R"] = e["R_align"].tolist()
        out["align_t"] = e["t_align"].tolist()
    if align == "sim3":
        out["align_scale"] = float(e["scale_align"])
    return out


# --------------------------------------------------------------------------- path length
def _positions(x) -> np.ndarray:
    p = getattr(x, "p_IinG", x)
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"path_length needs (N, 3) positions, got shape {p.shape}")
    return p


def cumulative_distance(x) -> np.ndarray:
    """(N,) distance travelled (m) from the first position to each position."""
    p = _positions(x)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def path_length(x) -> float:
    """Distance travelled (m) along an AgentTruth / PoseEstimates or (N, 3) positions."""
    p = _positions(x)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


# --------------------------------------------------------------------------- RPE
# Nice segment lengths (m): mantissas x 10^k. Snapping the scaled lengths to this ladder
# keeps the keys of agents with similar path lengths equal, so they average together.
_LADDER_MANTISSAS = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0)


def _snap_nice(x: float) -> float:
    """The ladder value nearest to x on a log scale (x > 0)."""
    k = int(np.floor(np.log10(x)))
    cands = np.array([m * 10.0 ** e for e in (k - 1, k, k + 1) for m in _LADDER_MANTISSAS])
    best = cands[np.argmin(np.abs(np.log(cands) - np.log(x)))]
    return float(f"{best:.6g}")


def default_segments(length_m: float) -> list[float]:
    """RPE segment lengths (m): RPE_FRACTIONS of the path length, each snapped to the
    nearest of 1, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k (a 147 m path gives 15, 30, 40, 60,
    80 m; the CI-VIO paper's Table VII uses 40..120 m on ~140 m paths)."""
    if not length_m > 0:
        return []
    return sorted({_snap_nice(f * length_m) for f in RPE_FRACTIONS})


def segment_key(seg: float) -> str:
    """JSON key for a segment length: '15', '2.5', '0.35' (no trailing zeros)."""
    return f"{float(seg):g}"


def relative_pose_errors(R_est, p_est, R_gt, p_gt, k: np.ndarray, j: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Errors of the relative poses T_k^-1 T_j for pose pairs (k, j).

    R_* scipy Rotation (N,), p_* (N, 3) associated poses; k, j (P,) indices ->
    (rot_deg (P,), pos_m (P,)): angle and translation norm of
    E = (T_gt_k^-1 T_gt_j)^-1 (T_est_k^-1 T_est_j) (TUM RGB-D / evo convention).
    """
    Rg_rel = R_gt[k].inv() * R_gt[j]
    Re_rel = R_est[k].inv() * R_est[j]
    dpg = R_gt[k].inv().apply(p_gt[j] - p_gt[k])
    dpe = R_est[k].inv().apply(p_est[j] - p_est[k])
    rot = np.degrees((Rg_rel.inv() * Re_rel).magnitude())
    pos = np.linalg.norm(Rg_rel.inv().apply(dpe - dpg), axis=1)
    return rot, pos


def rpe(est, truth, segments_m: list[float] | None = None,
        max_dt: float = DEFAULT_MAX_DT) -> dict:
    """Relative pose error by segment length (see module docstring).

    -> {segment_key(d): {"rot_deg": mean angle, "pos_m": mean position error,
    "n": number of pairs}}; a segment longer than the evaluated path gets n = 0 and
    NaN values.
    """
    i_est, i_gt, R_est, p_est, R_gt, p_gt = _pairs(est, truth, max_dt)
    # Distance along the full true path (not only at associated samples), so a sparse
    # estimate does not shorten the segments.
    dist = cumulative_distance(truth.p_IinG)[i_gt]
    if segments_m is None:
        segments_m = default_segments(float(dist[-1] - dist[0]))
    out: dict[str, dict] = {}
    for seg in segments_m:
        seg = float(seg)
        if not seg > 0:
            raise ValueError(f"RPE segment lengths must be > 0 m, got {seg}")
        k = np.arange(len(dist))
        j = np.searchsorted(dist, dist + seg, side="left")
        ok = j < len(dist)
        k, j = k[ok], j[ok]
        if len(k) == 0:
            out[segment_key(seg)] = {"rot_deg": float("nan"), "pos_m": float("nan"), "n": 0}
            continue
        rot, pos = relative_pose_errors(R_est, p_est, R_gt, p_gt, k, j)
        out[segment_key(seg)] = {"rot_deg": float(np.mean(rot)), "pos_m": float(np.mean(pos)),
                                 "n": int(len(k))}
    return out


# --------------------------------------------------------------------------- NEES
def _quad(P: np.ndarray, e: np.ndarray) -> np.ndarray:
    """e_k^T P_k^-1 e_k for P (K, 3, 3), e (K, 3); NaN where P is missing or singular."""
    out = np.full(len(e), np.nan)
    good = np.all(np.isfinite(P), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
    idx = np.nonzero(good)[0]
    if len(idx) == 0:
        return out
    try:
        x = np.linalg.solve(P[idx], e[idx][..., None])[..., 0]
        out[idx] = np.einsum("ki,ki->k", e[idx], x)
    except np.linalg.LinAlgError:
        # One singular block spoils the batched solve; redo pose by pose.
        for k in idx:
            try:
                out[k] = float(e[k] @ np.linalg.solve(P[k], e[k]))
            except np.linalg.LinAlgError:
                pass
    return out


def nees(est, truth, max_dt: float = DEFAULT_MAX_DT) -> dict:
    """Normalized estimation error squared (raw 3-dof), no alignment.

    -> dict(nees_pos, nees_ori: time averages (NaN if no covariance), n,
    t (K,) s, nees_pos_t (K,), nees_ori_t (K,): per associated pose, NaN where the
    covariance is missing/singular).
    """
    e = pose_errors(est, truth, "none", max_dt)
    cov = np.asarray(est.covariance, dtype=float)
    if cov.shape != (len(est.t), 6, 6):
        raise ValueError(f"covariance must be (N, 6, 6) = ({len(est.t)}, 6, 6), got {cov.shape}")
    cov = cov[e["i_est"]]
    n_ori = _quad(cov[:, 0:3, 0:3], e["e_theta"])
    n_pos = _quad(cov[:, 3:6, 3:6], e["e_p"])

    def avg(v: np.ndarray):
        v = v[np.isfinite(v)]
        return float(np.mean(v)) if len(v) else float("nan")

    return {
        "nees_pos": avg(n_pos),
        "nees_ori": avg(n_ori),
        "n": int(np.sum(np.isfinite(n_pos))),
        "t": e["t"],
        "nees_pos_t": n_pos,
        "nees_ori_t": n_ori,
    }


# --------------------------------------------------------------------------- Monte Carlo
def over_runs(runs: list, max_dt: float = DEFAULT_MAX_DT) -> dict:
    """Per-time statistics over Monte-Carlo runs of one agent (CI-VIO paper Fig. 3).

    runs: list of (PoseEstimates, AgentTruth) sharing one truth time grid (same
    scenario, different seeds). Poses are matched across runs by their truth sample.
    -> dict(t (T,) s, n_runs (T,) runs present at each time, rmse_pos_m (T,),
    rmse_rot_deg (T,): RMSE over runs; nees_pos (T,), nees_ori (T,): mean over runs,
    NaN where no run has a covariance).
    """
    if not runs:
        raise ValueError("over_runs needs at least one (estimate, truth) run")
    per = []
    for est, truth in runs:
        n = nees(est, truth, max_dt)
        e = pose_errors(est, truth, "none", max_dt)
        per.append((np.asarray(truth.t, dtype=float)[e["i_gt"]], e["i_gt"], e["pos_err_m"],
                    e["rot_err_deg"], n["nees_pos_t"], n["nees_ori_t"]))
    keys = np.unique(np.concatenate([p[1] for p in per]))
    T = len(keys)
    acc = {k: np.zeros(T) for k in ("n", "p2", "r2", "np", "no", "nn")}
    t = np.zeros(T)
    for tt, ig, pe, re, npos, nori in per:
        # one value per truth sample per run (a duplicate match keeps the last)
        slot = np.searchsorted(keys, ig)
        t[slot] = tt
        u_slot, last = np.unique(slot[::-1], return_index=True)
        idx = len(slot) - 1 - last
        acc["n"][u_slot] += 1
        acc["p2"][u_slot] += pe[idx] ** 2
        acc["r2"][u_slot] += re[idx] ** 2
        ok = np.isfinite(npos[idx]) & np.isfinite(nori[idx])
        acc["nn"][u_slot[ok]] += 1
        acc["np"][u_slot[ok]] += npos[idx][ok]
        acc["no"][u_slot[ok]] += nori[idx][ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "t": t,
            "n_runs": acc["n"].astype(int),
            "rmse_pos_m": np.sqrt(acc["p2"] / acc["n"]),
            "rmse_rot_deg": np.sqrt(acc["r2"] / acc["n"]),
            "nees_pos": np.where(acc["nn"] > 0, acc["np"] / acc["nn"], np.nan),
            "nees_ori": np.where(acc["nn"] > 0, acc["no"] / acc["nn"], np.nan),
        }
