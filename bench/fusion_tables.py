"""Cooperative fusion tables: CI-VIO Table II/III-like accuracy and Table V/VI-like timing.

Accuracy (frames = "shared", 3 agents), on ``ar_table`` (users around a table, Table II)
and on ``room`` driven by the three EuRoC Machine Hall trajectories (Table III): indp,
indp-slam, dc-cmsckf, dc-cmsckf-cslam, dc-full-window, dc-full-history (and the same at
a network-like share rate, share_every = 5 / 10 frames), measured side by side on the
same seeds: ATE (deg / m) per robot and averaged, the ratio of the average position ATE
to indp-slam's on the same seeds, raw 3-dof NEES, path length, the false-accept rate of
the fused inter-agent links (all, and the historical loop-closure links alone; scored
with the simulator's truth, here in bench/ only) and frame time.
Timing: the split projection (eqs 23-24) + CI-EKF against the combined projection on the
stacked Jacobian (Table V), and the SLAM-feature constraint update (eqs 27-29) against
grabbing the other robot's measurements (Table VI), on systems of the run's sizes.

Run: OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables [--scenarios ar_table,room]
     [--seeds 0-9] [--duration 40] [--features 150] [--jobs 2]
Each finished (scenario, row, seed) is cached in bench/cache/fusion_*.json, so a long
table resumes; --jobs runs seeds in that many processes (single-threaded BLAS each).

--frames own: the same rows with every agent in its own frame (frames = "own": the 4-dof
transforms to the peers estimated first, agent/fusion/peer_frames.py), each judged in its
own frame, beside the frames = "shared" rows of the same seeds, and the time each agent
needed to align to each peer; written to bench/results/fusion_own_frames.md.
  OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables --frames own --scenarios ar_table
     --seeds 0-4 --duration 40 --rows indp-slam,dc-full-history
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.fusion.ci import (
    OtherRobot,
    ci_ekf_update,
    combined_projection,
    feature_constraint,
    fixed_weights,
    split_projection,
)
from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.agent.pipeline import run_agent
from zenvio.cli.run import parse_seeds
from zenvio.eval.metrics import ate, nees, path_length
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

ROOT = Path(__file__).resolve().parent
CACHE = ROOT / "cache"
RESULTS = ROOT / "results" / "fusion_tables.md"
RESULTS_OWN = ROOT / "results" / "fusion_own_frames.md"
EUROC = ROOT.parent.parent / "shared" / "data" / "euroc"
MH = ("MH_03_medium.txt", "MH_04_difficult.csv", "MH_05_difficult.csv")
# row -> (variant, FusionOptions overrides); None: single-agent pipeline.
ROW_SPECS = {
    "indp": ("indp", None),
    "indp-slam": ("indp-slam", None),
    "dc-cmsckf": ("dc-cmsckf", {}),
    "dc-cmsckf-cslam": ("dc-cmsckf-cslam", {}),
    "dc-full-window": ("dc-full-window", {}),
    "dc-full-history": ("dc-full-history", {}),
    "dc-full-window@share5": ("dc-full-window", {"share_every": 5}),
    "dc-full-history@share5": ("dc-full-history", {"share_every": 5}),
    # w_o = 0.003 instead of the paper's 0.001: chosen on room seeds 100-102 (not the
    # tables' seeds), where it beat 0.001 on every seed (and 0.01 on average)
    "dc-full-history@w3": ("dc-full-history", {"w_other": 0.003}),
    "dc-full-history@share10": ("dc-full-history", {"share_every": 10}),
    "dc-cmsckf-trace": ("dc-cmsckf", {"weights": "trace"}),
    # CI weights minimizing the trace / log-determinant of each update's posterior (§IV-C.1)
    "dc-full-history@trace": ("dc-full-history", {"weights": "trace"}),
    "dc-full-history@det": ("dc-full-history", {"weights": "det"}),
    "naive-ekf": ("dc-cmsckf", {"weights": "naive"}),
}
ROWS = ("indp", "indp-slam", "dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window", "dc-full-history")
LONG_ROWS = ROWS
SHARE_ROWS = ("indp-slam", "dc-full-window", "dc-full-history", "dc-full-window@share5", "dc-full-history@share5",
              "dc-full-history@share10")


def scenario(name: str, duration: float, features: int, frames: str = "shared"):
    """The ScenarioConfig of one table: ar_table, or room around the Machine Hall paths."""

    kw = {}
    if name == "room":
        kw = {"trajectory__kind": "file", "trajectory__files": [str(EUROC / f) for f in MH]}
    if frames != "shared":
        kw["frames"] = frames
    return load_scenario(name, duration_s=duration, camera__max_features=features, **kw)


def _cache_key(scen: str, row: str, seed: int, duration: float, features: int, frames: str = "shared") -> Path:
    # (shared-frame keys as they always were: the lead's cached tables stay valid)
    tag = "" if frames == "shared" else f"_{frames}"
    return CACHE / f"fusion_{scen}_{row}_s{seed}_{duration:g}s_{features}f{tag}.json"


def agent_row(run, truth) -> dict:
    """One agent's accuracy row of the tables: ATE, NEES, path length, common features."""
    a, n = ate(run.estimates, truth), nees(run.estimates, truth)
    return {"ate_rot_deg": a["ate_rot_deg"], "ate_pos_m": a["ate_pos_m"], "nees_pos": n["nees_pos"],
            "nees_ori": n["nees_ori"], "path_m": path_length(truth),
            "common_features": run.counters.get("common_features", 0.0)}


def run_one(scen: str, row: str, seed: int, duration: float, features: int, frames: str = "shared") -> dict:
    key = _cache_key(scen, row, seed, duration, features, frames)
    if key.exists():
        return json.loads(key.read_text())
    variant, over = ROW_SPECS[row]
    with threadpool_limits(1):
        res = simulate(scenario(scen, duration, features, frames), seed)
        fleet = None
        if over is None:
            runs = [run_agent(variant, s) for s in res.sensors]
        else:
            fo = FusionOptions(**over) if frames == "shared" else FusionOptions(**over, frames=frames)
            fleet = CooperativeFleet(variant, res.sensors, fo)
            runs = fleet.run()
    agents = [agent_row(r, res.truth[k]) | {"frame_ms_median": 1e3 * float(np.median(r.frame_time_s)),
                                             "history_features": r.counters.get("history_features", 0.0)}
              for k, r in enumerate(runs)]
    out = {"agents": agents, "fused": 0, "wrong": 0, "fused_history": 0, "wrong_history": 0}
    if fleet is not None and frames != "shared":
        # Own time (s) at which each agent first aligned to each peer (None: never).
        out["aligned_at"] = [[ag.peer_frames[b].aligned_at if b in ag.peer_frames else None
                              for b in (x.agent_id for x in fleet.agents) if b != ag.agent_id]
                             for ag in fleet.agents]
    if fleet is not None:
        lm = res.track_landmarks()
        for k, ag in enumerate(fleet.agents):
            for mine, a, theirs in ag.used_pairs:
                out["fused"] += 1
                out["wrong"] += int(lm[k][mine] != lm[a][theirs])
            for mine, a, theirs in ag.used_history_pairs:
                out["fused_history"] += 1
                out["wrong_history"] += int(lm[k][mine] != lm[a][theirs])
    CACHE.mkdir(exist_ok=True)
    key.write_text(json.dumps(out))
    return out


def _run_job(job):
    """(job, result), or (job, None) when the run raised (reported, not cached)."""
    try:
        return job, run_one(*job[:5], frames=job[6] if len(job) > 6 else "shared")
    except Exception as exc:  # a failing run must not cost the rest of a long table
        print(f"  FAILED {job[0]} {job[1]} seed {job[2]} {job[3]:g} s: {type(exc).__name__}: {exc}", flush=True)
        return job, None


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
    rng.normal(size=(6 * K, 6 * K))  # (a draw kept so the later systems stay as they were)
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


def _rate(fused: int, wrong: int) -> str:
    return f"{fused} ({wrong}, {100 * wrong / fused:.2f} %)" if fused else "-"


def accuracy_table(scen: str, rows, seeds, table: dict) -> list[str]:
    """One scenario's rows: per robot ATE, average, ratio to indp-slam, NEES, links."""
    lines = ["| variant | robot 0 | robot 1 | robot 2 | average | / indp-slam | NEES pos / ori | frame ms | "
             "fused links (wrong, rate) | history links (wrong, rate) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def avg_pos(row, s):
        return float(np.mean([a["ate_pos_m"] for a in table[(scen, row, s)]["agents"]]))

    incomplete = []
    for row in rows:
        have = [s for s in seeds if table.get((scen, row, s)) is not None]
        if not have:
            continue
        if len(have) < len(seeds):
            incomplete.append(f"{row}: seeds {','.join(map(str, have))}")
        got = [table[(scen, row, s)] for s in have]
        per = np.array([[[a["ate_rot_deg"], a["ate_pos_m"], a["nees_pos"], a["nees_ori"], a["frame_ms_median"],
                          a["path_m"]] for a in r["agents"]] for r in got])  # (seeds, agents, 6)
        m = per.mean(axis=0)
        cells = [f"{m[k, 0]:.3f} / {m[k, 1]:.4f}" for k in range(m.shape[0])]
        avg = m.mean(axis=0)
        ratio = "-"
        both = [s for s in have if table.get((scen, "indp-slam", s)) is not None]
        if both:   # on the same seeds
            ratio = f"{np.mean([avg_pos(row, s) for s in both]) / np.mean([avg_pos('indp-slam', s) for s in both]):.2f}"
        fused = sum(r["fused"] for r in got)
        wrong = sum(r["wrong"] for r in got)
        hf = sum(r.get("fused_history", 0) for r in got)
        hw = sum(r.get("wrong_history", 0) for r in got)
        lines.append(f"| {row} | " + " | ".join(cells) + f" | {avg[0]:.3f} / {avg[1]:.4f} | {ratio} | "
                     f"{avg[2]:.2f} / {avg[3]:.2f} | {avg[4]:.1f} | {_rate(fused, wrong)} | {_rate(hf, hw)} |")
    full = [r for r in rows if all(table.get((scen, r, s)) is not None for s in seeds)]
    if full:
        path = np.array([[a["path_m"] for a in table[(scen, full[0], s)]["agents"]] for s in seeds]).mean(axis=0)
        lines += ["", "Path length per robot (m): " + ", ".join(f"{p:.1f}" for p in path)]
    if incomplete:
        lines += ["", "Rows over fewer seeds (runs not finished, or raised: listed below; their ratio is on "
                  "the same seeds): " + "; ".join(incomplete)]
    return lines


def _durations(text: str, scens: list[str]) -> dict[str, float]:
    try:
        if "=" not in text:
            return {sc: float(text) for sc in scens}
        got = {k.strip(): float(v) for k, v in (part.split("=", 1) for part in text.split(","))}
    except ValueError:
        raise ValueError(f"--duration: expected S or SCENARIO=S,..., got {text!r}") from None
    missing = [sc for sc in scens if sc not in got]
    if missing:
        raise ValueError(f"--duration: no duration for {', '.join(missing)}")
    return got


def run_jobs(jobs: list, n_jobs: int, tables: dict, label=lambda job: "") -> None:
    """Run (or read from the cache) every job, n_jobs processes at a time, with progress;
    tables[job[5]][(scenario, row, seed)] = its result (None if it raised)."""
    t0 = time.perf_counter()

    def done_(k: int, job) -> None:
        print(f"  [{k}/{len(jobs)}] {label(job)}{job[0]} {job[1]} seed {job[2]} ({time.perf_counter() - t0:.0f} s)",
              flush=True)

    if n_jobs > 1:
        with mp.get_context("spawn").Pool(n_jobs) as pool:
            for k, (job, out) in enumerate(pool.imap_unordered(_run_job, jobs), start=1):
                tables[job[5]][job[:3]] = out
                done_(k, job)
    else:
        for k, job in enumerate(jobs, start=1):
            tables[job[5]][job[:3]] = _run_job(job)[1]
            done_(k, job)


def parse_rows(text: str, flag: str) -> list[str]:
    """Comma-separated row names of ROW_SPECS; an unknown one raises naming the flag."""
    rows = [r.strip() for r in text.split(",") if r.strip()]
    for r in rows:
        if r not in ROW_SPECS:
            raise ValueError(f"{flag}: unknown row {r!r}; valid: {', '.join(ROW_SPECS)}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="ar_table,room")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--duration", default="40",
                    help="seconds, for every scenario or per scenario: ar_table=40,room=30")
    ap.add_argument("--features", type=int, default=150)
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {', '.join(ROW_SPECS)}")
    ap.add_argument("--share-seeds", default="",
                    help="also a share-rate table on ar_table over these seeds (e.g. 0-2)")
    ap.add_argument("--share-duration", type=float, default=20.0)
    ap.add_argument("--long-room", default="", metavar="SEEDS:SECONDS",
                    help="also room over fewer seeds and a longer duration (e.g. 0-2:60)")
    ap.add_argument("--long-rows", default=",".join(LONG_ROWS),
                    help="rows of the --long-room table (comma-separated, as --rows)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cached-only", action="store_true", help="tabulate the cached runs only, run nothing")
    ap.add_argument("--frames", choices=("shared", "own"), default="shared",
                    help="own: the rows with every agent in its own frame, beside the shared ones "
                         f"(default --out {RESULTS_OWN.relative_to(ROOT.parent)})")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.frames == "own":
        return main_own(args)
    args.out = args.out or str(RESULTS)
    seeds = parse_seeds(args.seeds)
    scens = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    rows = parse_rows(args.rows, "--rows")
    long_rows = parse_rows(args.long_rows, "--long-rows")
    durations = _durations(args.duration, scens)
    jobs = [(sc, r, s, durations[sc], args.features, "main") for sc in scens for s in seeds for r in rows]
    share_seeds = parse_seeds(args.share_seeds) if args.share_seeds else []
    jobs += [("ar_table", r, s, args.share_duration, args.features, "share") for s in share_seeds for r in SHARE_ROWS]
    long_seeds, long_dur = [], 0.0
    if args.long_room:
        try:
            a, b = args.long_room.split(":")
            long_seeds, long_dur = parse_seeds(a), float(b)
        except ValueError:
            raise ValueError(f"--long-room: expected SEEDS:SECONDS, got {args.long_room!r}") from None
        jobs += [("room", r, s, long_dur, args.features, "long") for s in long_seeds for r in long_rows]
    tables = {"main": {}, "share": {}, "long": {}}
    if args.cached_only:
        jobs = [j for j in jobs if _cache_key(*j[:5]).exists()]
    run_jobs(jobs, args.jobs, tables)
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables --scenarios {args.scenarios} "
           f"--seeds {args.seeds} --duration {args.duration} --features {args.features}"
           + ("" if args.rows == ",".join(ROWS) else f" --rows {args.rows}")
           + (f" --share-seeds {args.share_seeds} --share-duration {args.share_duration:g}" if share_seeds else "")
           + (f" --long-room {args.long_room}" if long_seeds else "")
           + ("" if not long_seeds or long_rows == list(LONG_ROWS) else f" --long-rows {','.join(long_rows)}"))
    lines = ["# Cooperative fusion on ar_table and room (Machine Hall paths), frames = shared", "",
             f"Command: `{cmd}` (add `--jobs 2` to run two seeds at a time; results are the same)", "",
             f"{len(seeds)} seeds x 3 agents, " + ", ".join(f"{sc} {durations[sc]:g} s" for sc in scens) +
             f", {args.features} tracked features per frame "
             "(a frontend-like count: with ~25, too few landmarks are shared for two-view verification, see "
             "tests/sim/test_places_ar_table.py), CI weights w_o = 0.001 (paper §V), every historical window its "
             "own CI component. ATE deg / m, no alignment, mean over seeds; `/ indp-slam`: mean average position "
             "ATE over that of indp-slam on the same seeds (goal for dc-full-history: <= 0.45). NEES raw 3-dof "
             "(consistent = 3). `@shareN`: agents share every N-th frame (10 Hz camera: 2 Hz / 1 Hz), not per "
             "frame. Fused links: inter-agent feature links used in updates (live window, SLAM and history); "
             "history links: those to the others' stored windows alone (loop closures, §IV-F); the wrong ones "
             "are scored with the simulator's landmark ids (bench only). frame ms: median per-frame compute of "
             "one agent from the cached runs, which may come from different loads of the shared machine: "
             "compare loosely.", ""]
    for sc in scens:
        title = {"ar_table": "ar_table (Table II-like: users around a table)",
                 "room": "room around the EuRoC Machine Hall trajectories MH_03/04/05 (Table III-like)"}.get(sc, sc)
        lines += [f"## {title}", ""] + accuracy_table(sc, rows, seeds, tables["main"]) + [""]
    if long_seeds:
        lines += [f"## room, {long_dur:g} s, {len(long_seeds)} seeds (longer paths: the Machine Hall flights barely "
                  "leave the ground in the first 20 s)", ""]
        lines += accuracy_table("room", long_rows, long_seeds, tables["long"]) + [""]
    if share_seeds:
        lines += [f"## Share rate (ar_table, {len(share_seeds)} seeds, {args.share_duration:g} s)", "",
                  "The in-process fleet shares after every frame by default; over a network agents share at a "
                  "few Hz. `@shareN`: every N-th frame (camera 10 Hz), keyframes and windows included; history "
                  "windows stay gap-free (agent/fusion/history.py).", ""]
        lines += accuracy_table("ar_table", list(SHARE_ROWS), share_seeds, tables["share"]) + [""]
    failed = [f"{sc} {r} seed {sd}" for t in tables.values() for (sc, r, sd), out in sorted(t.items()) if out is None]
    if failed:
        lines += ["Runs that raised (left out of their rows; see the bench log for the error): "
                  + "; ".join(failed), ""]
    lines += ["## Update timing (Tables V / VI)", "",
              "Per common feature, single-threaded BLAS, 100-dim own state, 11 clones; proposed = split "
              "projection + CI on the joint rows + plain EKF on the own rows; naive = CI on the combined "
              "projection of the stacked Jacobian. SLAM rows: proposed = constraint update (eqs 27-29, "
              "2 cm, w_o = 0.005), naive = the other robot's measurements of the feature.", ""]
    with threadpool_limits(1):
        lines += timing_tables(np.random.default_rng(0))
    print("\n".join(lines))
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


def _alignment_line(table: dict, scen: str, rows, seeds) -> list[str]:
    """Time to alignment (own time, s) over every (seed, agent, peer) of the cooperative rows."""
    out = []
    for row in rows:
        got = [table.get((scen, row, s)) for s in seeds]
        times = [t for r in got if r is not None and "aligned_at" in r for per in r["aligned_at"] for t in per]
        if not times:
            continue
        ok = np.array([t for t in times if t is not None])
        miss = len(times) - len(ok)
        out.append(f"- {row}: {len(ok)} of {len(times)} (seed, agent, peer) pairs aligned; time to alignment "
                   + (f"median {np.median(ok):.1f} s, max {ok.max():.1f} s" if len(ok) else "-")
                   + (f"; {miss} never aligned" if miss else ""))
    return out


def main_own(args) -> int:
    """--frames own: own-frame rows and the shared rows of the same seeds, one table each."""
    seeds = parse_seeds(args.seeds)
    scens = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    rows = parse_rows(args.rows, "--rows")
    durations = _durations(args.duration, scens)
    jobs = [(sc, r, s, durations[sc], args.features, fr, fr) for fr in ("own", "shared")
            for sc in scens for s in seeds for r in rows]
    if args.cached_only:
        jobs = [j for j in jobs if _cache_key(*j[:5], frames=j[6]).exists()]
    tables = {"own": {}, "shared": {}}
    run_jobs(jobs, args.jobs, tables, label=lambda job: f"{job[6]} ")
    cmd = (f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.fusion_tables --frames own --scenarios {args.scenarios} "
           f"--seeds {args.seeds} --duration {args.duration} --features {args.features} --rows {args.rows}")
    lines = ["# Cooperative fusion with every agent in its own frame (frames = own), beside frames = shared", "",
             f"Command: `{cmd}` (add `--jobs 2` to run two at a time; results are the same)", "",
             f"{len(seeds)} seeds x 3 agents, " + ", ".join(f"{sc} {durations[sc]:g} s" for sc in scens) +
             f", {args.features} tracked features per frame, CI weights w_o = 0.001 (paper §V). frames = own: "
             "each agent starts in its first ground-truth pose with yaw and position zeroed and is judged "
             "against the ground truth mapped into that frame (no fitting); before fusing a peer it estimates "
             "the 4-dof transform to it from common features (agent/fusion/peer_frames.py: RANSAC + weighted "
             "least squares, Σ_T carried into the CI update) and fuses once Σ_T is below the thresholds "
             "(yaw σ 2 deg, translation σ 0.1 m). frames = shared: every agent starts at its true pose in one "
             "world frame (the papers' setting; same seeds, same world and noise). ATE deg / m, mean over "
             "seeds; `/ indp-slam`: average position ATE over indp-slam's in the same frame mode on the same "
             "seeds. NEES raw 3-dof (consistent = 3). Links scored with the simulator's landmark ids.", ""]
    for sc in scens:
        for fr in ("own", "shared"):
            lines += [f"## {sc}, frames = {fr}", ""] + accuracy_table(sc, rows, seeds, tables[fr]) + [""]
            if fr == "own":
                al = _alignment_line(tables[fr], sc, rows, seeds)
                if al:
                    lines += ["Alignment to the peers (agent's own time since its start):", ""] + al + [""]
    failed = [f"{fr} {sc} {r} seed {sd}" for fr, t in tables.items() for (sc, r, sd), out in sorted(t.items())
              if out is None]
    if failed:
        lines += ["Runs that raised (left out of their rows; see the bench log): " + "; ".join(failed), ""]
    out = args.out or str(RESULTS_OWN)
    print("\n".join(lines))
    Path(out).write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
