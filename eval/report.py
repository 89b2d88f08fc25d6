"""Run reports (ARCHITECTURE.md "Reports"): one agent's metrics, averages over agents and seeds.

Fixed keys, per agent and averaged: ``ate_pos_m``, ``ate_rot_deg``, ``rpe`` (by segment
length, see ``eval.metrics``), ``nees_pos``, ``nees_ori``, ``frame_time_ms``
{median, p95}, ``realtime_factor``, ``bandwidth`` {sent_Bps, received_Bps, by_type};
plus ``path_length_m`` beside every ATE. Top level: ``variant``, ``seeds`` (the simulator's
seeds; a recording's from its scenario record), ``agents`` [{"id", ..., "per_seed": [...]}],
``average``, and what the numbers mean: ``frames`` (the frame mode, "shared" or "own"),
``align`` ("none": no alignment, ARCHITECTURE.md "Metrics"), ``rpe_segments_m`` and
``rpe_convention``.

RPE segments are fixed per report and shared by every agent and seed (``shared_segments``:
10..50 % of the shortest true path among them, snapped as eval.metrics.default_segments),
so ``average.rpe`` averages like with like. The convention is OpenVINS' ov_eval one
(RPE_CONVENTION), not evo's: evo_rpe's default pairs poses a fixed number of frames apart
and reports the RMSE.

Missing values (no covariance, no timing, a segment longer than the path) are NaN in the
returned dicts, so callers can format them, and averages skip them (NaN-safe means);
counts (``n``, ``n_*``) are summed, not averaged. The
JSON file written by ``write_json`` holds ``null`` for them (strict JSON has no NaN).
"""
from __future__ import annotations

import json
import math
from numbers import Integral, Real
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.eval import metrics
from zenvio.eval.datasets import read_asl_truth, truth_in_own_frame
from zenvio.eval.metrics import ate
from zenvio.sensors import PoseEstimates
from zenvio.sim.simulation_file import read_scenario, read_truth
from zenvio.sim.types import AgentTruth

NAN = float("nan")
RPE_CONVENTION = ("ov_eval: from every associated pose k to the first pose j whose distance along the true "
                  "path is >= d; mean over the pairs of the angle (deg) and translation norm (m) of "
                  "(T_true_k^-1 T_true_j)^-1 (T_est_k^-1 T_est_j); no alignment")


def shared_segments(pairs, max_dt: float = metrics.DEFAULT_MAX_DT) -> list[float]:
    """RPE segment lengths (m) for a whole report: eval.metrics.default_segments of the
    shortest true path (over each estimate's time span) among ``pairs`` [(PoseEstimates,
    AgentTruth | None)]; [] when nothing is judged."""
    lengths = []
    for est, truth in pairs:
        if truth is None or not len(est.t):
            continue
        t_truth = np.asarray(truth.t, dtype=float)
        span = (t_truth >= est.t[0] - max_dt) & (t_truth <= est.t[-1] + max_dt)
        length = metrics.path_length(np.asarray(truth.p_IinG)[span])
        if length > 0:
            lengths.append(length)
    return metrics.default_segments(min(lengths)) if lengths else []


def _frame_time_ms(frame_times_s) -> dict:
    if frame_times_s is None or len(frame_times_s) == 0:
        return {"median": NAN, "p95": NAN, "mean": NAN, "n": 0}
    ms = 1e3 * np.asarray(frame_times_s, dtype=float).reshape(-1)
    ms = ms[np.isfinite(ms)]
    if len(ms) == 0:
        return {"median": NAN, "p95": NAN, "mean": NAN, "n": 0}
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
            "mean": float(np.mean(ms)), "n": int(len(ms))}


def _bandwidth(bandwidth) -> dict:
    out = {"sent_Bps": NAN, "received_Bps": NAN, "by_type": {}}
    if bandwidth:
        out.update(to_plain(dict(bandwidth), nan_to_none=False))
    return out


def evaluate_agent(est, truth, *, frame_times_s=None, sim_duration_s=None, wall_s=None,
                   bandwidth=None, align: str = "none", segments_m=None,
                   max_dt: float = metrics.DEFAULT_MAX_DT, agent_id: int | None = None) -> dict:
    """One agent's report entry.

    est: PoseEstimates; truth: AgentTruth; frame_times_s (F,) compute time per frame, s;
    sim_duration_s: sensor time covered, s; wall_s: wall time, s; bandwidth: dict
    {"sent_Bps", "received_Bps", "by_type": {...}} measured by the caller.
    -> dict with "id" (truth.agent_id), the fixed metric keys, "path_length_m" (true path
    over the estimated time span), "duration_s", "n_poses", "n_unmatched", "align".
    No alignment by default (ARCHITECTURE.md "Metrics"). An empty estimate, or truth None
    (a dataset without ground truth; give ``agent_id``), gives NaN accuracy metrics.
    """
    row: dict = {"id": int(truth.agent_id if truth is not None else agent_id), "align": align}
    n = len(est.t) if truth is not None else 0
    t_truth = np.asarray(truth.t if truth is not None else [], dtype=float)
    if n:
        span = (t_truth >= est.t[0] - max_dt) & (t_truth <= est.t[-1] + max_dt)
        row["path_length_m"] = metrics.path_length(np.asarray(truth.p_IinG)[span])
        row["duration_s"] = float(est.t[-1] - est.t[0])
    else:
        row["path_length_m"] = NAN
        row["duration_s"] = float(est.t[-1] - est.t[0]) if len(est.t) else 0.0
    if n:
        a = metrics.ate(est, truth, align=align, max_dt=max_dt)
        e = metrics.nees(est, truth, max_dt=max_dt)
        row.update(ate_pos_m=a["ate_pos_m"], ate_rot_deg=a["ate_rot_deg"],
                   rpe=metrics.rpe(est, truth, segments_m, max_dt=max_dt),
                   nees_pos=e["nees_pos"], nees_ori=e["nees_ori"],
                   n_poses=a["n"], n_unmatched=a["n_unmatched"])
        if "align_scale" in a:
            row["align_scale"] = a["align_scale"]
    else:
        row.update(ate_pos_m=NAN, ate_rot_deg=NAN, rpe={}, nees_pos=NAN, nees_ori=NAN,
                   n_poses=len(est.t) if truth is None else 0, n_unmatched=0)
    row["frame_time_ms"] = _frame_time_ms(frame_times_s)
    if sim_duration_s is not None and wall_s is not None and wall_s > 0:
        row["realtime_factor"] = float(sim_duration_s) / float(wall_s)
    else:
        row["realtime_factor"] = NAN
    row["wall_s"] = NAN if wall_s is None else float(wall_s)
    row["bandwidth"] = _bandwidth(bandwidth)
    return row


# --------------------------------------------------------------------------- averaging
def _is_num(v) -> bool:
    return isinstance(v, (Real, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_count(key) -> bool:
    return isinstance(key, str) and (key == "n" or key.startswith("n_"))


def mean_dicts(rows: list[dict]) -> dict:
    """NaN-safe average of report dicts, key by key over the union of keys.

    Numbers -> mean of the finite values (NaN if none), except counts (keys "n" and
    "n_*"), which are summed into totals, and integers equal in every row, kept as they are; nested dicts -> recursively
    (so rpe segments and bandwidth types missing in some rows average over the rows that
    have them); strings -> kept if all rows agree; anything else is dropped.
    """
    out: dict = {}
    keys: list = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    for k in keys:
        vals = [r[k] for r in rows if k in r]
        if all(isinstance(v, dict) for v in vals):
            out[k] = mean_dicts(vals)
        elif _is_count(k) and all(isinstance(v, (Integral, np.integer)) for v in vals):
            out[k] = int(sum(int(v) for v in vals))
        elif all(isinstance(v, (Integral, np.integer)) and not isinstance(v, bool) for v in vals) \
                and len(set(vals)) == 1:
            out[k] = int(vals[0])  # the same count in every row (frames of a dataset) stays a count
        elif all(_is_num(v) or v is None for v in vals):
            finite = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
            out[k] = float(np.mean(finite)) if finite else NAN
        elif all(isinstance(v, str) for v in vals) and len(set(vals)) == 1:
            out[k] = vals[0]
    return out


def run_report(variant: str, per_seed_agents: dict[int, list[dict]], *, frames: str | None = None,
               segments_m: list[float] | None = None) -> dict:
    """The whole run report from {seed: [evaluate_agent(...) rows]}.

    -> {"variant", "seeds" [sorted], "n_runs", "agents": [one per id, sorted: the mean over
    seeds of that agent's rows, with "id", "n_seeds" and "per_seed": [{"seed", ...row}]],
    "average": mean over all (agent, seed) rows, i.e. over agents and seeds, "frames" (given),
    "align" (the rows' alignment), "rpe_segments_m" (given, else the rows' segment keys),
    "rpe_convention"}.
    Values are plain Python (no numpy types); missing ones are NaN (see module doc).
    """
    seeds = sorted(int(s) for s in per_seed_agents)
    by_id: dict = {}
    all_rows: list[dict] = []
    for seed in seeds:
        rows = per_seed_agents[seed] if seed in per_seed_agents else per_seed_agents[str(seed)]
        for i, row in enumerate(rows):
            row = to_plain(row, nan_to_none=False)
            aid = row.get("id", i)
            by_id.setdefault(aid, []).append(dict(row, seed=seed))
            all_rows.append(row)
    agents = []
    for aid in sorted(by_id, key=lambda a: (str(type(a)), a)):
        rows = by_id[aid]
        avg = mean_dicts([{k: v for k, v in r.items() if k not in ("id", "seed")} for r in rows])
        agents.append({"id": aid, **avg, "n_seeds": len(rows), "per_seed": rows})
    average = mean_dicts([{k: v for k, v in r.items() if k != "id"} for r in all_rows])
    average["n_runs"] = len(all_rows)
    average["n_agents"] = len(agents)
    if segments_m is None:
        segments_m = sorted({float(k) for r in all_rows for k in (r.get("rpe") or {})})
    aligns = sorted({r.get("align", "none") for r in all_rows}) or ["none"]
    return {"variant": variant, "seeds": seeds, "n_runs": len(all_rows), "frames": frames,
            "align": aligns[0] if len(aligns) == 1 else aligns, "rpe_segments_m": [float(x) for x in segments_m],
            "rpe_convention": RPE_CONVENTION, "agents": agents, "average": average}


# --------------------------------------------------------------------------- JSON
def to_plain(obj, nan_to_none: bool = True):
    """Recursively convert numpy scalars/arrays to Python, dict keys to str, tuples to
    lists; non-finite floats to None when ``nan_to_none``."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v, nan_to_none) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v, nan_to_none) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist(), nan_to_none)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (Integral, np.integer)):
        return int(obj)
    if isinstance(obj, (Real, np.floating)):
        f = float(obj)
        return None if (nan_to_none and not math.isfinite(f)) else f
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path, report: dict) -> None:
    """Write ``report`` as strict JSON (NaN/inf -> null), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_plain(report), indent=2, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")


def evaluate_recording(recording, variant: str, results: dict[int, dict]) -> dict:
    """The run report for estimates produced outside this process (``zenvio fleet``).

    recording: the MCAP the agents ran on (its ground truth is read here, in eval);
    results: {agent id: {"estimates": PoseEstimates, "frame_time_s", "sim_duration_s",
    "wall_s", "bandwidth"}}. Agents missing from the recording's truth raise ValueError.
    """

    by_id = truths_of_recording(recording)
    for agent_id in results:
        if int(agent_id) not in by_id:
            raise ValueError(f"{recording}: no ground truth for agent {agent_id}")
    items = sorted((int(a), r, by_id[int(a)]) for a, r in results.items())
    segments = shared_segments([(r["estimates"], truth) for _, r, truth in items])
    rows = []
    for agent_id, r, truth in items:
        row = evaluate_agent(
            r["estimates"],
            truth,
            frame_times_s=r.get("frame_time_s"),
            sim_duration_s=r.get("sim_duration_s"),
            wall_s=r.get("wall_s"),
            bandwidth=r.get("bandwidth"),
            segments_m=segments,
        )
        row["id"] = agent_id
        rows.append(row)
    scenario = read_scenario(recording)
    return run_report(variant, {int(scenario["seed"]): rows}, frames=scenario["config"].get("frames"),
                      segments_m=segments)


def truths_of_recording(recording) -> dict[int, AgentTruth]:
    """{agent id: AgentTruth} of a simulator recording (the truth ``evaluate_recording`` judges by)."""
    truths, _ = read_truth(recording)
    return {int(t.agent_id): t for t in truths}


def truths_of_datasets(paths: list, results: dict[int, dict]) -> dict[int, AgentTruth | None]:
    """{agent id: AgentTruth in the agent's own frame, or None} for agents run on dataset folders
    (agent i on ``paths[i]``; results as in ``evaluate_datasets``): the truth it judges by."""
    out = {}
    for aid, r in sorted(results.items()):
        est = r["estimates"]
        gt = read_asl_truth(paths[int(aid)])
        out[int(aid)] = truth_in_own_frame(gt, int(r.get("t0_ns", 0)), float(est.t[0]), int(aid)) \
            if gt is not None and len(est) else None
    return out


def evaluate_datasets(paths: list, variant: str, results: dict[int, dict]) -> dict:
    """The run report for estimates made from dataset folders (``zenvio fleet --dataset``):
    agent i ran on ``paths[i]``; its ground truth, where the dataset has one, is read here
    and mapped into the agent's own frame at its first estimate (zenvio.eval.datasets).
    results as in ``evaluate_recording``, each with "t0_ns" (the dataset clock at t = 0)."""
    truths = truths_of_datasets(paths, results)
    segments = shared_segments([(results[a]["estimates"], truths[int(a)]) for a in sorted(results)])
    rows = []
    for aid, r in sorted(results.items()):
        rows.append(evaluate_agent(r["estimates"], truths[int(aid)], frame_times_s=r.get("frame_time_s"),
                                   sim_duration_s=r.get("sim_duration_s"), wall_s=r.get("wall_s"),
                                   bandwidth=r.get("bandwidth"), agent_id=int(aid), segments_m=segments))
    return run_report(variant, {0: rows}, frames="own", segments_m=segments)


def merged_frame_metrics(recording, results: dict[int, dict], merge: dict) -> dict[int, dict]:
    """Per agent: ATE in the merge's root frame, with no per-agent alignment (ARCHITECTURE.md).

    merge: the hub's last merge summary ({"root": id, "transforms": {id: {"q_AtoRoot",
    "p_AinRoot"}}}); results as in ``evaluate_recording``. The estimate is carried into the
    root frame by the merge's transform; the truth by the simulator's frame transforms
    (agent frame -> world -> root agent's frame). Agents the merge did not place get
    {"merged": False}.
    """

    truths, _ = read_truth(recording)
    return merged_frame_metrics_from_truth(truths, results, merge, where=str(recording))


def merged_frame_metrics_from_truth(truths: list, results: dict[int, dict], merge: dict,
                                    where: str = "truth") -> dict[int, dict]:
    """``merged_frame_metrics`` on truths already loaded (list[AgentTruth])."""

    by_id = {int(t.agent_id): t for t in truths}
    root = int(merge["root"])
    if root not in by_id:
        raise ValueError(f"{where}: no ground truth for the merge root {root}")
    T_worldToRoot = np.linalg.inv(np.asarray(by_id[root].T_ownToWorld, dtype=float))
    out = {}
    for agent_id, r in sorted(results.items()):
        tr = merge.get("transforms", {}).get(str(agent_id))
        truth = by_id.get(int(agent_id))
        if tr is None or truth is None:
            out[int(agent_id)] = {"merged": False}
            continue
        R_AtoRoot = Rotation.from_quat(tr["q_AtoRoot"])
        p_AinRoot = np.asarray(tr["p_AinRoot"], dtype=float)
        est = r["estimates"]
        est_root = PoseEstimates(
            est.t,
            (R_AtoRoot * Rotation.from_quat(est.q_ItoG)).as_quat(),
            R_AtoRoot.apply(est.p_IinG) + p_AinRoot,
            est.covariance,
        )
        T = T_worldToRoot @ np.asarray(truth.T_ownToWorld, dtype=float)
        R_T = Rotation.from_matrix(T[:3, :3])
        truth_root = AgentTruth(
            truth.agent_id, truth.t, (R_T * Rotation.from_quat(truth.q_ItoG)).as_quat(),
            R_T.apply(truth.p_IinG) + T[:3, 3], R_T.apply(truth.v_IinG), truth.bg, truth.ba, np.eye(4),
        )
        m = ate(est_root, truth_root, align="none")
        out[int(agent_id)] = {"merged": True, "root": root, "ate_pos_m": m["ate_pos_m"],
                              "ate_rot_deg": m["ate_rot_deg"]}
    return out


def merged_map_metrics(recording, results: dict[int, dict], map_dir) -> dict[int, dict]:
    """The hub's merged map (a `merged_map/` or `zenvio merge --out` folder: merge.json and
    agent_<id>.tum in the root frame) judged against the recording's truth, with no fitting
    (ARCHITECTURE.md "The merged map"), beside the agents' own estimates at the same keyframe
    times carried into the root frame by the same merge's transforms.

    -> {agent id: {"keyframes", "map_ate_pos_m", "own_ate_pos_m", "root"}} for the agents of
    the map's first component; {} without a merge.json.
    """
    from zenvio.trajectory_files import read_tum

    d = Path(map_dir)
    if not (d / "merge.json").is_file():
        return {}
    doc = json.loads((d / "merge.json").read_text(encoding="utf-8"))
    truths, _ = read_truth(recording)
    by_id = {int(t.agent_id): t for t in truths}
    out = {}
    for comp in doc.get("components", [])[:1]:
        root = int(comp["root"])
        if root not in by_id:
            continue
        T_worldToRoot = np.linalg.inv(np.asarray(by_id[root].T_ownToWorld, dtype=float))
        for tr in comp["transforms"]:
            aid = int(tr["agent"])
            truth = by_id.get(aid)
            path = d / comp["trajectories"][str(tr["agent"])]
            if truth is None or not path.is_file():
                continue
            t, p_map, _ = read_tum(path)
            t = t - float(doc.get("t0_s", 0.0))
            T = T_worldToRoot @ np.asarray(truth.T_ownToWorld, dtype=float)
            idx = np.clip(np.searchsorted(truth.t, t - 1e-9), 0, len(truth.t) - 1)
            p_true = truth.p_IinG[idx] @ T[:3, :3].T + T[:3, 3]
            row = {"root": root, "keyframes": int(len(t)),
                   "map_ate_pos_m": float(np.sqrt(np.mean(np.sum((p_map - p_true) ** 2, axis=1))))}
            r = results.get(aid)
            if r is not None and len(r["estimates"].t):
                est = r["estimates"]
                k = np.clip(np.searchsorted(est.t, t - 1e-9), 0, len(est.t) - 1)
                Rz = Rotation.from_euler("z", float(tr["yaw_rad"]))
                p_own = Rz.apply(est.p_IinG[k]) + np.asarray(tr["t_AinRoot_m"], float)
                row["own_ate_pos_m"] = float(np.sqrt(np.mean(np.sum((p_own - p_true) ** 2, axis=1))))
            out[aid] = row
    return out
