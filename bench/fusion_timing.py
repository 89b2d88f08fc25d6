"""CI-VIO Table IV: distributed against centralized cost as the fleet grows, plus the
accuracy of the centralized references beside the distributed variants.

Timing: for 2..9 agents on ar_table (frames = shared, 150 tracked features per frame, the
same simulated sensors for both), the per-frame propagate + update time averaged over
agents and frames (Table IV's quantity) of the distributed fleet (dc-cmsckf,
CooperativeFleet: each agent's own estimator plus its CI common update) and of the
centralized one (ce-cmsckf, CentralizedFleet: each agent's estimator acting on the ONE
joint covariance, common features in joint EKF updates). Keyframe association (places/
queries and verification, the same code in both) and share building are outside this
quantity and reported separately ("frame" = everything an agent does per frame). Both
fleets run in the same process, one after the other, single-threaded BLAS.

Accuracy: ATE / NEES of indp-slam, dc-cmsckf, ce-cmsckf, dc-cmsckf-cslam, ce-cmsckf-cslam
on 3-agent ar_table runs, the same seeds and sensors; each (variant, seed) is cached in
bench/cache/fusion_timing_*.json so a long table resumes.

Run: OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_timing [--agents 2-9] [--duration 10]
     [--seeds 0-2] [--accuracy-duration 20] [--no-accuracy]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench.fusion_tables import agent_row
from zenvio.agent.estimator import state as sh
from zenvio.agent.fusion.centralized import CentralizedFleet
from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.pipeline import run_agent
from zenvio.cli.run import parse_seeds
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

ROOT = Path(__file__).resolve().parent
CACHE = ROOT / "cache"
RESULTS = ROOT / "results" / "fusion_timing.md"
FEATURES = 150


def _instrument(agent) -> list[float]:
    """Per-frame propagate + update seconds of one agent: its estimator's feed_frame (own
    propagation and updates; with the joint covariance also the common updates) plus its
    CI common update (distributed). Wraps instance attributes only. Thread CPU time, not
    wall time: the machine is shared, and CPU time does not count other processes' turns."""
    acc = [0.0]
    out: list[float] = []
    feed, common, process = agent.est.feed_frame, agent._common_update, agent.process_frame

    def feed_frame(frame):
        t0 = time.thread_time()
        try:
            return feed(frame)
        finally:
            acc[0] += time.thread_time() - t0

    def common_update(before, consumed):
        t0 = time.thread_time()
        try:
            return common(before, consumed)
        finally:
            acc[0] += time.thread_time() - t0

    def process_frame(imu, frame):
        acc[0] = 0.0
        t0 = time.thread_time()
        res = process(imu, frame)
        out.append((acc[0], time.thread_time() - t0))
        return res

    agent.est.feed_frame = feed_frame
    agent._common_update = common_update
    agent.process_frame = process_frame
    return out


class _Timer:
    """Accumulated thread CPU time of the outermost of nested wrapped calls."""

    def __init__(self):
        self.acc = 0.0
        self.depth = 0

    def wrap(self, fn):
        def timed(*args, **kwargs):
            if self.depth:
                return fn(*args, **kwargs)
            self.depth += 1
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.acc += time.thread_time() - t0
                self.depth -= 1
        return timed


_COV_FUNCS = ("propagate_covariance_inplace", "ekf_update_inplace", "augment_clone_inplace",
              "marginalize_inplace", "initialize_invertible_inplace")


def time_fleet(kind: str, sensors) -> dict:
    """Run one fleet; per agent-frame means of propagate + update ms, the part of it spent
    in covariance operations (the state module's functions, the CI-EKF update of the
    distributed agent, the joint updates of the centralized one), and the whole frame."""

    fleet = CentralizedFleet("ce-cmsckf", sensors) if kind == "ce" else CooperativeFleet("dc-cmsckf", sensors)
    filt = [_instrument(a) for a in fleet.agents]
    cov = _Timer()
    saved = {name: getattr(sh, name) for name in _COV_FUNCS}
    for name, fn in saved.items():
        setattr(sh, name, cov.wrap(fn))
    if kind == "ce":
        fleet.joint.update_inplace = cov.wrap(fleet.joint.update_inplace)
    else:
        for a in fleet.agents:
            a._ci_update_inplace = cov.wrap(a._ci_update_inplace)
    t0 = time.perf_counter()
    try:
        runs = fleet.run()
    finally:
        for name, fn in saved.items():
            setattr(sh, name, fn)
    wall = time.perf_counter() - t0
    per = np.concatenate([np.asarray(x).reshape(-1, 2) for x in filt]) * 1e3   # every agent's frames
    common = sum(r.counters.get("common_features", 0.0) for r in runs)
    out = {"filter_ms": float(per[:, 0].mean()), "filter_std_ms": float(per[:, 0].std()),
           "frame_ms": float(per[:, 1].mean()), "cov_ms": 1e3 * cov.acc / len(per), "wall_s": wall,
           "common_features": float(common)}
    if kind == "ce":
        out["joint_dim"] = float(fleet.joint.dim)
    return out


def timing_table(agent_counts, duration: float, seed: int, features: int = FEATURES) -> list[str]:
    lines = ["| agents | dc-cmsckf ms | ce-cmsckf ms | ce / dc | covariance ms dc / ce | cov ce / dc | "
             "frame ms dc / ce | joint dim | common features dc / ce |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n in agent_counts:
        res = simulate(load_scenario("ar_table", duration_s=duration, camera__max_features=features,
                                     agents__count=n), seed)
        dc = time_fleet("dc", res.sensors)
        ce = time_fleet("ce", res.sensors)
        lines.append(f"| {n} | {dc['filter_ms']:.2f} ± {dc['filter_std_ms']:.2f} | {ce['filter_ms']:.2f} ± "
                     f"{ce['filter_std_ms']:.2f} | {ce['filter_ms'] / dc['filter_ms']:.2f} | "
                     f"{dc['cov_ms']:.2f} / {ce['cov_ms']:.2f} | {ce['cov_ms'] / dc['cov_ms']:.2f} | "
                     f"{dc['frame_ms']:.2f} / {ce['frame_ms']:.2f} | {ce['joint_dim']:.0f} | "
                     f"{dc['common_features']:.0f} / {ce['common_features']:.0f} |")
        print(lines[-1], flush=True)
    return lines


ACCURACY_ROWS = ("indp-slam", "dc-cmsckf", "ce-cmsckf", "dc-cmsckf-cslam", "ce-cmsckf-cslam")


def run_row(row: str, seed: int, duration: float) -> dict:
    """One (variant, seed) on the 3-agent ar_table, cached in bench/cache (resumable)."""

    key = CACHE / f"fusion_timing_{row}_s{seed}_{duration:g}s_{FEATURES}f.json"
    if key.exists():
        return json.loads(key.read_text())
    res = simulate(load_scenario("ar_table", duration_s=duration, camera__max_features=FEATURES), seed)
    pairs = []
    if row == "indp-slam":
        runs = [run_agent(row, s) for s in res.sensors]
    elif row.startswith("ce-"):
        fleet = CentralizedFleet(row, res.sensors)
        runs = fleet.run()
        pairs = [(i, t, o, u) for i, t, o, u in fleet.used_pairs]
    else:
        fleet = CooperativeFleet(row, res.sensors)
        runs = fleet.run()
        pairs = [(k, mine, a, theirs) for k, ag in enumerate(fleet.agents) for mine, a, theirs in ag.used_pairs]
    agents = [agent_row(r, res.truth[k]) for k, r in enumerate(runs)]
    lm = res.track_landmarks()   # truth, to score the fused links (bench only)
    wrong = sum(int(lm[i][t] != lm[o][u]) for i, t, o, u in pairs)
    out = {"agents": agents, "fused": len(pairs), "wrong": wrong}
    CACHE.mkdir(exist_ok=True)
    key.write_text(json.dumps(out))
    return out


def accuracy_table(seeds, duration: float) -> list[str]:
    lines = ["| variant | robot 0 | robot 1 | robot 2 | average | NEES pos / ori | fused links (wrong) |",
             "|---|---|---|---|---|---|---|"]
    path = None
    for row in ACCURACY_ROWS:
        table = [run_row(row, s, duration) for s in seeds]
        per = np.array([[[a["ate_rot_deg"], a["ate_pos_m"], a["nees_pos"], a["nees_ori"], a["path_m"]]
                         for a in r["agents"]] for r in table])
        m = per.mean(axis=0)
        avg = m.mean(axis=0)
        path = m[:, 4]
        fused = sum(r["fused"] for r in table)
        wrong = sum(r["wrong"] for r in table)
        links = f"{fused} ({wrong}, {100 * wrong / fused:.2f} %)" if fused else "-"
        lines.append(f"| {row} | " + " | ".join(f"{m[k, 0]:.3f} / {m[k, 1]:.4f}" for k in range(m.shape[0]))
                     + f" | {avg[0]:.3f} / {avg[1]:.4f} | {avg[2]:.2f} / {avg[3]:.2f} | {links} |")
        print(lines[-1], flush=True)
    lines += ["", "Path length per robot (m): " + ", ".join(f"{p:.1f}" for p in path)]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="2-9", help="agent counts, e.g. 2-9 or 2,5,9")
    ap.add_argument("--duration", type=float, default=10.0, help="timing runs (s)")
    ap.add_argument("--seed", type=int, default=0, help="timing runs' seed")
    ap.add_argument("--features", default=str(FEATURES),
                    help="tracked features per frame of the timing runs; several give one table each, e.g. 150,25")
    ap.add_argument("--seeds", default="0-2", help="accuracy seeds")
    ap.add_argument("--accuracy-duration", type=float, default=20.0)
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    counts = parse_seeds(args.agents)
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_timing --agents {args.agents} "
           f"--duration {args.duration:g} --seed {args.seed} --features {args.features} --seeds {args.seeds} "
           f"--accuracy-duration {args.accuracy_duration:g}" + (" --no-accuracy" if args.no_accuracy else ""))
    lines = ["# Distributed vs centralized (CI-VIO Table IV) and ce-* accuracy, ar_table, frames = shared", "",
             f"Command: `{cmd}`", "",
             "## Per-frame propagate + update time (Table IV)", "",
             f"ar_table, seed {args.seed}, {args.duration:g} s, single-threaded BLAS, both fleets in the same "
             "process on the same sensors, thread CPU time (the "
             "machine is shared with other jobs). ms = mean ± std over every agent's frames of the per-frame "
             "propagation + own updates + common-feature updates "
             "(distributed: own estimator + CI-EKF on the own state; centralized: every agent's estimator "
             "on the one joint covariance, common features in joint EKF updates). covariance ms: the part "
             "of it inside covariance operations (propagation eq 9, EKF / CI-EKF updates, cloning, "
             "marginalization, feature initialization) — where the centralized cost grows with the "
             "fleet; the rest (triangulation, Jacobians, projections, gating) is alike in both. frame ms adds what both "
             "do alike: keyframe association (places/ query + verification). joint dim: live joint "
             "error-state size at the end. Paper (9 robots, dc-full-window vs ce-cmsckf-cslam): 9.15 vs "
             "24.6 ms.", ""]
    with threadpool_limits(1):
        for features in parse_seeds(args.features):
            lines += ["", f"### {features} tracked features per frame" + (
                " (the paper's AR density, Table I: few inter-agent matches)" if features <= 30 else ""), ""]
            lines += timing_table(counts, args.duration, args.seed, features)
        if not args.no_accuracy:
            seeds = parse_seeds(args.seeds)
            lines += ["", "## Accuracy beside the distributed variants (Tables II-like)", "",
                      f"3 agents, seeds {args.seeds}, {args.accuracy_duration:g} s, {FEATURES} features; ATE "
                      "deg / m per robot (mean over seeds), no alignment; NEES raw 3-dof (consistent = 3). "
                      "Fused links: inter-agent feature links used, the wrong ones scored with the simulator's landmark "
                      "ids (bench only); the centralized fleet counts each joint feature once, the distributed "
                      "agents each count their own CI updates.", ""]
            lines += accuracy_table(seeds, args.accuracy_duration)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
