"""Monte Carlo accuracy/consistency tables for the single-agent variants (CI-VIO Tables II/III).

Cases (each seed cached in bench/cache/estimator/<case>/<variant>/seed<k>.json, so a long
table resumes where it stopped):
  ar       ar_table, 3 agents, 60 s, Table I AR config (25 feats, 3 SLAM)
  room     room world around the three Machine Hall trajectories (simulated IMU, 400 Hz,
           10 Hz camera, ~50 feats, 5 SLAM), frames shared
  realimu  the same room runs with the real EuRoC IMU recordings (200 Hz, 20 Hz camera)
  udel     udel_gore, OpenVINS-style landmark mode (250 feats, up to 50 SLAM), vs OpenVINS

    nice -n 10 .venv/bin/python -m bench.estimator_tables [--cases ar,room,realimu,udel]
        [--seeds 0-19] [--variants indp,indp-slam]
Writes bench/results/estimator_tables.md (and prints the tables).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.pipeline import run_agent
from zenvio.cli.run import parse_seeds
from zenvio.eval.metrics import ate, nees, path_length
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
CACHE = REPO / "bench" / "cache" / "estimator"
MH = [DATA / "euroc" / "MH_03_medium.txt", DATA / "euroc" / "MH_04_difficult.csv",
      DATA / "euroc" / "MH_05_difficult.csv"]
MH_IMU = [DATA / "euroc" / f"{n}_imu0.csv" for n in ("MH_03_medium", "MH_04_difficult", "MH_05_difficult")]


def case_config(case: str):
    """(scenario config, estimator options) of a case."""
    if case == "ar":
        return load_scenario("ar_table"), EstimatorOptions(max_slam=3)
    if case == "room":
        return (load_scenario("room", duration_s=1e4, trajectory__kind="file",
                              trajectory__files=[str(p) for p in MH]),
                EstimatorOptions(max_slam=5))
    if case == "realimu":
        return (load_scenario("room", duration_s=1e4, trajectory__kind="file",
                              trajectory__files=[str(p) for p in MH],
                              imu__files=[str(p) for p in MH_IMU]),
                EstimatorOptions(max_slam=5))
    if case == "udel":
        return (load_scenario("room", duration_s=1e4, agents__count=1, trajectory__kind="file",
                              trajectory__files=[str(DATA / "trajectories" / "udel_gore.txt")],
                              world__landmarks="openvins", camera__max_features=250,
                              camera__track_life_s=1e3),
                EstimatorOptions(max_slam=50, max_msckf_per_update=40))
    raise ValueError(f"unknown case {case!r}")


def _cache_path(case: str, variant: str, seed: int) -> Path:
    return CACHE / case / variant / f"seed{seed}.json"


def run_seed(case: str, variants: list[str], seed: int) -> dict:
    """{variant: result} for one seed; simulates once for all variants not yet cached."""
    out = {}
    todo = []
    for v in variants:
        path = _cache_path(case, v, seed)
        if path.is_file():
            out[v] = json.loads(path.read_text())
        else:
            todo.append(v)
    if not todo:
        return out
    cfg, opts = case_config(case)
    sim = simulate(cfg, seed)
    for variant in todo:
        agents = []
        for s, tr in zip(sim.sensors, sim.truth):
            run = run_agent(variant, s, opts)
            a = ate(run.estimates, tr)
            n = nees(run.estimates, tr)
            ft = run.frame_time_s * 1e3
            agents.append({"id": s.agent_id, "ate_pos_m": a["ate_pos_m"], "ate_rot_deg": a["ate_rot_deg"],
                           "nees_pos": n["nees_pos"], "nees_ori": n["nees_ori"],
                           "path_m": path_length(tr), "frame_ms_median": float(np.median(ft)),
                           "frame_ms_p95": float(np.percentile(ft, 95)),
                           "realtime_factor": run.sim_duration_s / max(run.wall_s, 1e-9),
                           "feats_per_frame": float(np.mean([len(f.track_ids) for f in s.frames])),
                           "counters": {k: float(v) for k, v in run.counters.items()}})
        res = {"case": case, "variant": variant, "seed": seed, "agents": agents}
        path = _cache_path(case, variant, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=1))
        out[variant] = res
    return out


def table(case: str, variant_runs: dict) -> list[str]:
    lines = []
    any_runs = next(iter(variant_runs.values()))
    n_agents = len(any_runs[0]["agents"])
    hdr = ["variant"] + [f"agent {k}" for k in range(n_agents)] + ["average", "NEES pos / ori",
                                                                 "ms/frame (median, p95)", "seeds"]
    lines.append("| " + " | ".join(hdr) + " |")
    lines.append("|" + "---|" * len(hdr))
    for variant, runs in variant_runs.items():
        cells = [variant]
        A = np.array([[[a["ate_rot_deg"], a["ate_pos_m"]] for a in r["agents"]] for r in runs])
        for k in range(n_agents):
            cells.append(f"{A[:, k, 0].mean():.3f}° / {A[:, k, 1].mean():.3f} m")
        cells.append(f"{A[:, :, 0].mean():.3f}° / {A[:, :, 1].mean():.3f} m")
        npos = np.mean([a["nees_pos"] for r in runs for a in r["agents"]])
        nori = np.mean([a["nees_ori"] for r in runs for a in r["agents"]])
        cells.append(f"{npos:.2f} / {nori:.2f}")
        med = np.median([a["frame_ms_median"] for r in runs for a in r["agents"]])
        p95 = np.median([a["frame_ms_p95"] for r in runs for a in r["agents"]])
        cells.append(f"{med:.1f}, {p95:.1f}")
        cells.append(str(len(runs)))
        lines.append("| " + " | ".join(cells) + " |")
    paths = [a["path_m"] for a in any_runs[0]["agents"]]
    feats = np.mean([a["feats_per_frame"] for a in any_runs[0]["agents"]])
    lines.append("")
    lines.append(f"Path lengths: {', '.join(f'{p:.1f} m' for p in paths)}; tracked features/frame ≈ {feats:.0f}.")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="ar,room,realimu,udel")
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--variants", default="indp,indp-slam")
    ap.add_argument("--seeds-per-case", default="", help="e.g. realimu=0-2,udel=0-2")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "estimator_tables.md"))
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    per_case = {}
    for part in filter(None, args.seeds_per_case.split(",")):
        k, v = part.split("=")
        per_case[k] = parse_seeds(v)
    variants = args.variants.split(",")
    results: dict = {}
    with threadpool_limits(1):
        for case in args.cases.split(","):
            results[case] = {v: [] for v in variants}
            for seed in per_case.get(case, seeds):
                t0 = time.perf_counter()
                got = run_seed(case, variants, seed)
                for variant in variants:
                    results[case][variant].append(got[variant])
                    print(f"{case} {variant} seed {seed}: "
                          + ", ".join(f"{a['ate_pos_m']:.3f} m/{a['ate_rot_deg']:.2f}°" for a in got[variant]["agents"])
                          + f" ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
            write_tables(args, results)
    lines = write_tables(args, results)
    print("\n".join(lines))
    return 0


def write_tables(args, results) -> list[str]:
    titles = {"ar": "ar_table (AR-like, 3 agents, 60 s; paper Table II)",
              "room": "room around EuRoC MH_03/04/05 (simulated IMU; paper Table III analogue)",
              "realimu": "room around MH_03/04/05 with the real EuRoC IMU recordings (200 Hz, 20 Hz camera)",
              "udel": "udel_gore, OpenVINS-style landmarks (250 feats, up to 50 SLAM)"}
    lines = ["# Estimator accuracy and consistency (ATE deg / m, mean over seeds; NEES raw 3-dof)", "",
             f"Command: `nice -n 10 .venv/bin/python -m bench.estimator_tables --cases {args.cases} "
             f"--seeds {args.seeds} --variants {args.variants}"
             + (f" --seeds-per-case {args.seeds_per_case}" if args.seeds_per_case else "") + "`", "",
             "Frames shared, no alignment (paper convention). Per-seed results cached in bench/cache/estimator/.", ""]
    for case, vr in results.items():
        lines += [f"## {titles.get(case, case)}", ""] + table(case, vr) + [""]
        if case == "ar":
            lines += ["Paper Table II (AR, paths 147/93/100 m): indp 1.170° / 0.051 m, indp-slam 0.852° / 0.032 m.", ""]
        if case == "room":
            lines += ["Paper Table III (ETH, paths 70/58/59 m): indp 0.569° / 0.091 m, indp-slam 0.407° / 0.071 m.", ""]
        if case == "udel":
            lines += ["OpenVINS (C++) reference on udel_gore, default monocular sim: 0.38° / 0.102 m, "
                      "NEES 1.24 / 1.11, 17 ms per frame (5.9x real time).", ""]
    Path(args.out).write_text("\n".join(lines) + "\n")
    return lines


if __name__ == "__main__":
    sys.exit(main())
