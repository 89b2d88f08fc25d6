"""Cooperative fusion tables: CI-VIO Table II-like accuracy and Table V/VI-like timing.

Accuracy (frames = "shared", ar_table, 3 agents): indp, indp-slam, dc-cmsckf and the
naive (no-CI) fusion, measured side by side on the same seeds: ATE (deg / m) per robot
and averaged, raw 3-dof NEES, the false-accept rate of the fused inter-agent links
(scored with the simulator's truth, here in bench/ only), path length, frame time.
Timing: the split projection (eqs 23-24) + CI-EKF against the combined projection on the
stacked Jacobian (Table V), and the SLAM-feature constraint update (eqs 27-29) against
grabbing the other robot's measurements (Table VI), on systems of the run's sizes.

Run: OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables [--seeds 0-2] [--duration 20]
Each finished (variant, seed) is cached in bench/cache/fusion_*.json, so a long table resumes.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from agent.fusion.ci import (OtherRobot, ci_ekf_update, combined_projection, feature_constraint, fixed_weights,
                             split_projection)
from agent.fusion.inprocess import CooperativeFleet
from agent.fusion.options import FusionOptions
from agent.pipeline import run_agent
from eval.harness import parse_seeds
from eval.metrics import ate, nees, path_length

ROOT = Path(__file__).resolve().parent
CACHE = ROOT / "cache"
RESULTS = ROOT / "results" / "fusion_tables.md"
ROWS = ("indp", "indp-slam", "dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window", "dc-cmsckf-trace", "naive-ekf")


def run_one(row: str, seed: int, duration: float, features: int) -> dict:
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    key = CACHE / f"fusion_{row}_s{seed}_{duration:g}s_{features}f.json"
    if key.exists():
        return json.loads(key.read_text())
    res = simulate(load_scenario("ar_table", duration_s=duration, camera__max_features=features), seed)
    fleet = None
    if row in ("indp", "indp-slam"):
        runs = [run_agent(row, s) for s in res.sensors]
    else:
        weights = {"naive-ekf": "naive", "dc-cmsckf-trace": "trace"}.get(row, "fixed")
        variant = "dc-cmsckf" if row in ("naive-ekf", "dc-cmsckf-trace") else row
        fleet = CooperativeFleet(variant, res.sensors, FusionOptions(weights=weights))
        runs = fleet.run()
    agents = []
    for k, r in enumerate(runs):
        a = ate(r.estimates, res.truth[k])
        n = nees(r.estimates, res.truth[k])
        agents.append({"ate_rot_deg": a["ate_rot_deg"], "ate_pos_m": a["ate_pos_m"], "nees_pos": n["nees_pos"],
                       "nees_ori": n["nees_ori"], "path_m": path_length(res.truth[k]),
                       "frame_ms_median": 1e3 * float(np.median(r.frame_time_s)),
                       "common_features": r.counters.get("common_features", 0.0)})
    out = {"agents": agents, "fused": 0, "wrong": 0}
    if fleet is not None:
        lm = res.track_landmarks()
        for k, ag in enumerate(fleet.agents):
            for mine, a, theirs in ag.used_pairs:
                out["fused"] += 1
                out["wrong"] += int(lm[k][mine] != lm[a][theirs])
    CACHE.mkdir(exist_ok=True)
    key.write_text(json.dumps(out))
    return out


def _time(fn, reps: int) -> tuple[float, float]:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts = np.array(ts) * 1e3
    return float(ts.mean()), float(ts.std())


def timing_tables(rng: np.random.Generator, reps: int = 300) -> list[str]:
    """Per-update timing on systems shaped like the run's (11 clones, 100-dim state)."""
    n_i, K = 100, 11
    A = rng.normal(size=(n_i, n_i))
    P_i = A @ A.T / n_i + 1e-3 * np.eye(n_i)
    B = rng.normal(size=(6 * K, 6 * K))
    P_o = B @ B.T / (6 * K) + 1e-3 * np.eye(6 * K)
    lines = ["| update | rows (proposed / naive) | proposed ms | naive ms | naive / proposed |", "|---|---|---|---|---|"]
    for label, M_i, M_o in (("MSCKF common (window), 6+6 obs", 6, 6), ("MSCKF common (window), 11+11 obs", 11, 11),
                            ("MSCKF common (history-like), 11+60 obs", 11, 60)):
        Kb = max(K, M_o)
        Bo = rng.normal(size=(6 * Kb, 6 * Kb))
        P_ob = Bo @ Bo.T / (6 * Kb) + 1e-3 * np.eye(6 * Kb)
        H_x_i = np.zeros((2 * M_i, n_i))
        H_x_i[:, :6 * M_i] = rng.normal(size=(2 * M_i, 6 * M_i))
        H_f_i = rng.normal(size=(2 * M_i, 3))
        r_i = rng.normal(size=2 * M_i)
        H_x_o = rng.normal(size=(2 * M_o, 6 * Kb))
        H_f_o = rng.normal(size=(2 * M_o, 3))
        r_o = rng.normal(size=2 * M_o)
        w = fixed_weights(1)

        def proposed():
            s = split_projection(H_x_i, H_f_i, r_i, [(H_x_o, H_f_o, r_o)])
            ci_ekf_update(P_i, s.joint_H_i, [OtherRobot(s.joint_H_others[0], P_ob)], s.joint_r,
                          np.eye(len(s.joint_r)), w)
            ci_ekf_update(P_i, s.own_H_i, [], s.own_r, np.eye(len(s.own_r)), np.ones(1))  # plain EKF rows

        def combined():
            H_i, H_o, r = combined_projection(H_x_i, H_f_i, r_i, [(H_x_o, H_f_o, r_o)])
            ci_ekf_update(P_i, H_i, [OtherRobot(H_o[0], P_ob)], r, np.eye(len(r)), w)

        pm, ps = _time(proposed, reps)
        cm, cs = _time(combined, reps)
        rows = f"3 + {2 * M_i - 3} / {2 * (M_i + M_o) - 3}"
        lines.append(f"| {label} | {rows} | {pm:.3f} ± {ps:.3f} | {cm:.3f} ± {cs:.3f} | {cm / pm:.2f} |")
    # Table VI: SLAM feature matched to the other's SLAM feature: constraint (3 rows over the
    # two feature positions) vs the other's measurements of it (M_o obs over its clones).
    for label, M_o in (("SLAM common (window), other has 1 new obs", 2), ("SLAM common (history-like), 60 obs", 60)):
        Kb = max(K, M_o)
        Bo = rng.normal(size=(6 * Kb + 3, 6 * Kb + 3))
        P_ob = Bo @ Bo.T / (6 * Kb) + 1e-3 * np.eye(6 * Kb + 3)
        p_fa, p_fb = rng.normal(size=3), rng.normal(size=3)
        H_x_o = rng.normal(size=(2 * M_o, 6 * Kb))
        H_f = rng.normal(size=(2 * M_o, 3))
        r_o = rng.normal(size=2 * M_o)
        w = fixed_weights(1, 0.005)

        def constraint():
            r, H_fa, H_fb = feature_constraint(p_fa, p_fb)
            H_i = np.zeros((3, n_i))
            H_i[:, -3:] = H_fa
            ci_ekf_update(P_i, H_i, [OtherRobot(H_fb, P_ob[-3:, -3:])], r, 0.02 ** 2 * np.eye(3), w)

        def measurements():
            # eq 18 with this robot's SLAM feature: rows over the other's clones and my feature.
            H_i = np.zeros((2 * M_o, n_i))
            H_i[:, -3:] = H_f
            ci_ekf_update(P_i, H_i, [OtherRobot(H_x_o, P_ob[:6 * Kb, :6 * Kb])], r_o, np.eye(2 * M_o), w)

        pm, ps = _time(constraint, reps)
        cm, cs = _time(measurements, reps)
        lines.append(f"| {label} | 3 / {2 * M_o} | {pm:.3f} ± {ps:.3f} | {cm:.3f} ± {cs:.3f} | {cm / pm:.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--features", type=int, default=150)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    lines = ["# Cooperative fusion (dc-cmsckf) on ar_table, frames = shared", "",
             f"Command: `OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables --seeds {args.seeds} "
             f"--duration {args.duration:g} --features {args.features}`", "",
             f"{len(seeds)} seeds x 3 agents, {args.duration:g} s, {args.features} tracked features per frame, "
             "CI weights w_o = 0.001 (paper §V). ATE deg / m, no alignment; NEES raw 3-dof (consistent = 3). "
             "dc-cmsckf-trace = dc-cmsckf with CI weights minimizing trace(P_ii,k|k) ([24]) instead of fixed; "
             "naive-ekf = the same common-feature update as a plain EKF ignoring cross-correlations. "
             "Fused links: inter-agent feature links used in updates, the wrong ones scored with the simulator's "
             "landmark ids (bench only). frame ms: median per-frame compute of one agent (propagation, own "
             "update, association, CI) from the cached runs, which may come from different loads of the shared "
             "machine: compare loosely.", "",
             "| variant | robot 0 | robot 1 | robot 2 | average | NEES pos / ori | frame ms (median) | fused links (wrong) |",
             "|---|---|---|---|---|---|---|---|"]
    with threadpool_limits(1):
        table = {}
        for row in ROWS:
            table[row] = [run_one(row, s, args.duration, args.features) for s in seeds]
            per = np.array([[[a["ate_rot_deg"], a["ate_pos_m"], a["nees_pos"], a["nees_ori"], a["frame_ms_median"],
                              a["path_m"]] for a in r["agents"]] for r in table[row]])  # (seeds, agents, 6)
            m = per.mean(axis=0)
            cells = [f"{m[k, 0]:.3f} / {m[k, 1]:.4f}" for k in range(m.shape[0])]
            avg = m.mean(axis=0)
            fused = sum(r["fused"] for r in table[row])
            wrong = sum(r["wrong"] for r in table[row])
            links = f"{fused} ({wrong}, {100 * wrong / fused:.2f} %)" if fused else "-"
            lines.append(f"| {row} | " + " | ".join(cells) + f" | {avg[0]:.3f} / {avg[1]:.4f} | "
                         f"{avg[2]:.2f} / {avg[3]:.2f} | {avg[4]:.1f} | {links} |")
            print(lines[-1], flush=True)
        path = np.array([[a["path_m"] for a in r["agents"]] for r in table["indp"]]).mean(axis=0)
        lines += ["", "Path length per robot (m): " + ", ".join(f"{p:.1f}" for p in path), ""]
        lines += ["## Update timing (Tables V / VI)", "",
                  "Per common feature, single-threaded BLAS, 100-dim own state, 11 clones; proposed = split "
                  "projection + CI on the joint rows + plain EKF on the own rows; naive = CI on the combined "
                  "projection of the stacked Jacobian. SLAM rows: proposed = constraint update (eqs 27-29, "
                  "2 cm, w_o = 0.005), naive = the other robot's measurements of the feature.", ""]
        lines += timing_tables(np.random.default_rng(0))
    for line in lines[-6:]:
        print(line)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
