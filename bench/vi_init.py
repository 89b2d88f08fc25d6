"""Visual-inertial initialization in motion (issue #22 item 3): success, time, errors, ATE.

Per scenario, seed and start time t_s: one agent is simulated (frames = "shared") and its
sensor stream cut at t_s, where it is moving; the estimator (indp-slam) gets no initial
state and ``init_mode = "auto"`` (static if still, else the dynamic initialization of
agent/estimator/dynamic_init.py over ``dynamic_window_s``). Measured against the truth:

- success: initialized before the end of the run; time to initialize: seconds of data
  from t_s to the frame it started at; attempts: dynamic solves until then;
- errors at init: roll/pitch (angle between true and estimated gravity direction in the
  body, deg), velocity (|v_est - v_true|, m/s), gyro bias (rad/s); the init NEES over
  [roll/pitch (2), v (3)] (5 for an honest covariance);
- the run after init: ATE (no alignment, in the own frame the estimator started in:
  yaw and position of the true pose at init zeroed) and NEES, against the same seed's run
  started from the ground-truth state at t_s (the simulator's InitialState, as
  ``zenvio run``), judged the same way in its (shared) frame.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.vi_init [--scenarios ar_table,room,building]
        [--seeds 0-7] [--starts 2,6,10] [--run 15] [--window 1.5]

Writes bench/results/vi_init.md and .json.
"""
from __future__ import annotations

import argparse
import dataclasses as dc
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.pipeline import AgentPipeline, imu_slices
from zenvio.cli.run import parse_seeds
from zenvio.eval.datasets import agent_truth_from
from zenvio.eval.metrics import ate, nees
from zenvio.sensors import AgentSensors, ImuData, InitialState
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
VARIANT = "indp-slam"
SHARED = REPO.parent / "shared" / "data"
# Named set-ups beyond the built-in scenarios: the room world around EuRoC MH_05's
# ground truth with its real IMU replayed (200 Hz, a 20 Hz camera; the estimator gets the
# real-IMU noise figures), and OpenVINS' handheld udel_gore trajectory with a synthesized IMU.
SETUPS = {
    "mh05_real_imu": {"base": "room",
                      "trajectory": {"kind": "file", "files": [str(SHARED / "euroc" / "MH_05_difficult.csv")]},
                      "imu": {"files": [str(SHARED / "euroc" / "MH_05_difficult_imu0.csv")]}},
    "udel_gore": {"base": "room", "trajectory": {"kind": "file",
                                                 "files": [str(SHARED / "trajectories" / "udel_gore.txt")]}},
}


def scenario_config(name: str, duration_s: float):
    """A built-in scenario or one of SETUPS, one agent, ``duration_s`` long."""
    if name in SETUPS:
        setup = {k: v for k, v in SETUPS[name].items() if k != "base"}
        return load_scenario(SETUPS[name]["base"], duration_s=duration_s, agents={"count": 1}, **setup)
    cfg = load_scenario(name, duration_s=duration_s)
    return dc.replace(cfg, agents=dc.replace(cfg.agents, count=1, start_times_s=[]))


def cut(sensors: AgentSensors, truth, t_s: float, with_initial: bool) -> AgentSensors:
    """The stream from the first frame at or after t_s; the true state there as the
    InitialState (the simulator's prior sigmas, unperturbed) or none."""
    frames = [f for f in sensors.frames if f.t >= t_s - 1e-9]
    t0 = frames[0].t
    m = sensors.imu.t >= t0 - 1e-9
    imu = ImuData(sensors.imu.t[m], sensors.imu.gyro[m], sensors.imu.accel[m])
    initial = None
    if with_initial:
        i = int(np.argmin(np.abs(truth.t - t0)))
        init = sensors.initial
        initial = InitialState(float(truth.t[i]), truth.q_ItoG[i].copy(), truth.p_IinG[i].copy(),
                               truth.v_IinG[i].copy(), truth.bg[i].copy(), truth.ba[i].copy(), init.covariance.copy())
    return dc.replace(sensors, imu=imu, frames=frames, initial=initial)


def run(sensors: AgentSensors, options) -> tuple:
    """(pipeline, estimates, per-frame results) of indp-slam over the stream."""
    pipe = AgentPipeline(VARIANT, sensors.calibration, sensors.initial, options)
    frame_times = np.array([f.t for f in sensors.frames])
    infos = []
    for imu, frame in zip(imu_slices(sensors.imu, frame_times), sensors.frames):
        infos.append(pipe.process_frame(imu, frame))
    return pipe, pipe.estimates(), infos


def one(scenario: str, seed: int, t_s: float, run_s: float, window_s: float, inflation: float = 1.0) -> dict:
    res = simulate(scenario_config(scenario, t_s + run_s), seed)
    s, truth = res.sensors[0], res.truth[0]
    row = {"scenario": scenario, "seed": seed, "t_start_s": t_s}

    # Self-initialized.
    opts = EstimatorOptions(init_mode="auto", dynamic_window_s=window_s, dynamic_cov_inflation=inflation)
    wall = time.perf_counter()
    sc = cut(s, truth, t_s, with_initial=False)
    pipe, est, infos = run(sc, opts)
    row["wall_s"] = time.perf_counter() - wall
    e = pipe.estimator
    row["attempts"] = e.init_attempts
    k = next((j for j, inf in enumerate(infos) if inf.get("init_method")), None)
    row["success"] = k is not None
    if k is None:
        row["reason"] = e.last_init_reason
        return row
    row["init_method"] = infos[k]["init_method"]
    t_init = float(sc.frames[k].t) + s.calibration.time_offset_s
    row["time_to_init_s"] = t_init - float(sc.frames[0].t)
    own = agent_truth_from(truth, t_init)
    info = e.init_info
    row["init_info"] = {kk: (float(v) if np.isscalar(v) else None) for kk, v in info.items() if np.isscalar(v)}
    _, R_est0, _, v_est0, bg_est0, _, cov0 = e.init_state
    i = int(np.argmin(np.abs(own.t - t_init)))
    R_true = Rotation.from_quat(own.q_ItoG[i]).as_matrix()
    up_t, up_e = R_true.T @ [0, 0, 1.0], R_est0.T @ [0, 0, 1.0]
    row["tilt_err_deg"] = float(np.degrees(np.arccos(np.clip(up_t @ up_e, -1, 1))))
    dv = own.v_IinG[i] - v_est0
    row["vel_err_mps"] = float(np.linalg.norm(dv))
    row["speed_mps"] = float(np.linalg.norm(own.v_IinG[i]))
    row["bg_err"] = float(np.linalg.norm(bg_est0 - own.bg[i]))
    dth = Rotation.from_matrix(R_true @ R_est0.T).as_rotvec()
    err5 = np.concatenate([dth[:2], dv])
    idx = np.r_[0:2, 6:9]
    P5 = cov0[np.ix_(idx, idx)]
    row["init_nees5"] = float(err5 @ np.linalg.solve(P5, err5))
    a = ate(est, own)
    n = nees(est, own)
    row.update(ate_pos_m=a["ate_pos_m"], ate_rot_deg=a["ate_rot_deg"], nees_pos=n["nees_pos"], nees_ori=n["nees_ori"])

    # Truth-initialized at t_s (same seed, same stream).
    sg = cut(s, truth, t_s, with_initial=True)
    _, est_g, _ = run(sg, None)
    ag = ate(est_g, truth)
    ng = nees(est_g, truth)
    row.update(gt_ate_pos_m=ag["ate_pos_m"], gt_ate_rot_deg=ag["ate_rot_deg"], gt_nees_pos=ng["nees_pos"],
               gt_nees_ori=ng["nees_ori"])
    return row


def _stats(x):
    x = np.asarray([v for v in x if v is not None and np.isfinite(v)], float)
    if not len(x):
        return {"n": 0}
    return {"n": int(len(x)), "median": float(np.median(x)), "mean": float(np.mean(x)),
            "p90": float(np.percentile(x, 90)), "max": float(np.max(x))}


def summarize(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["success"]]
    out = {"runs": len(rows), "success": len(ok), "success_rate": len(ok) / max(len(rows), 1)}
    for key in ("time_to_init_s", "attempts", "tilt_err_deg", "vel_err_mps", "bg_err", "init_nees5", "ate_pos_m",
                "gt_ate_pos_m", "ate_rot_deg", "gt_ate_rot_deg", "nees_pos", "gt_nees_pos", "nees_ori",
                "gt_nees_ori"):
        out[key] = _stats([r.get(key) for r in ok])
    out["ate_ratio"] = _stats([r["ate_pos_m"] / r["gt_ate_pos_m"] for r in ok if r.get("gt_ate_pos_m")])
    out["init_method"] = {m: sum(r.get("init_method") == m for r in ok) for m in ("static", "dynamic")}
    out["reasons"] = sorted({r.get("reason", "") for r in rows if not r["success"]})
    return out


def write_md(path: Path, command: str, per: dict, rows: list[dict]) -> None:
    lines = ["# Visual-inertial initialization in motion (issue #22 item 3)", "", f"`{command}`", "",
             "One agent per run (indp-slam), its stream cut at t_s while moving, no initial state, "
             "`init_mode = \"auto\"` (static if the IMU window is still, else agent/estimator/dynamic_init.py "
             "over the last `dynamic_window_s`). Errors at init against the truth at the init frame; ATE "
             "(no alignment) and NEES of the run after init in the own frame it started in (yaw and position "
             "of the true pose at init zeroed), beside the same seed's run started from the true state at t_s "
             "(\"truth-init\", judged in the shared frame). Medians (90th percentile) over the successful runs; "
             "init NEES over [roll, pitch, v] (5 for an honest covariance).", "",
             "| scenario | runs | success | time to init s | attempts | tilt err deg | vel err m/s | bg err rad/s "
             "| init NEES (5) | ATE m self / truth-init | ATE ratio | NEES pos self / truth-init "
             "| NEES ori self / truth-init |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(s, key, fmt="{:.3f}"):
        st = s[key]
        if not st.get("n"):
            return "-"
        return f"{fmt.format(st['median'])} ({fmt.format(st['p90'])})"

    for name, s in per.items():
        lines.append(
            f"| {name} | {s['runs']} | {s['success']} ({100 * s['success_rate']:.0f} %) "
            f"| {f(s, 'time_to_init_s', '{:.2f}')} "
            f"| {f(s, 'attempts', '{:.0f}')} | {f(s, 'tilt_err_deg', '{:.2f}')} | {f(s, 'vel_err_mps')} "
            f"| {f(s, 'bg_err', '{:.4f}')} | {f(s, 'init_nees5', '{:.1f}')} "
            f"| {f(s, 'ate_pos_m')} / {f(s, 'gt_ate_pos_m')} | {f(s, 'ate_ratio', '{:.2f}')} "
            f"| {f(s, 'nees_pos', '{:.1f}')} / {f(s, 'gt_nees_pos', '{:.1f}')} "
            f"| {f(s, 'nees_ori', '{:.1f}')} / {f(s, 'gt_nees_ori', '{:.1f}')} |")
    lines += ["", "Init methods and failures:", ""]
    for name, s in per.items():
        lines.append(f"- {name}: {s['init_method']}; failures: {s['runs'] - s['success']}"
                     + (f" ({'; '.join(s['reasons'])})" if s["reasons"] else ""))
    lines += ["", "## Runs", "", "| scenario | seed | t_s | ok | method | time to init s | tilt err deg | vel err m/s "
              "| init NEES | ATE m self | ATE m truth-init | NEES pos self | NEES pos truth-init |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["success"]:
            lines.append(f"| {r['scenario']} | {r['seed']} | {r['t_start_s']:g} | yes | {r['init_method']} "
                         f"| {r['time_to_init_s']:.2f} | {r['tilt_err_deg']:.2f} | {r['vel_err_mps']:.3f} "
                         f"| {r['init_nees5']:.1f} | {r['ate_pos_m']:.3f} | {r['gt_ate_pos_m']:.3f} "
                         f"| {r['nees_pos']:.1f} | {r['gt_nees_pos']:.1f} |")
        else:
            lines.append(f"| {r['scenario']} | {r['seed']} | {r['t_start_s']:g} | no ({r.get('reason', '')}) "
                         f"| | | | | | | | | |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="ar_table,room,building",
                    help=f"built-in scenarios or named set-ups ({', '.join(SETUPS)})")
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--starts", default="2,6,10", help="start times t_s (s into the trajectory)")
    ap.add_argument("--run", type=float, default=15.0, help="seconds of data after t_s")
    ap.add_argument("--window", type=float, default=1.5, help="EstimatorOptions.dynamic_window_s")
    ap.add_argument("--inflation", type=float, default=EstimatorOptions().dynamic_cov_inflation,
                    help="EstimatorOptions.dynamic_cov_inflation")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "vi_init"))
    args = ap.parse_args(argv)
    given = argv if argv is not None else sys.argv[1:]
    command = "OMP_NUM_THREADS=1 .venv/bin/python -m bench.vi_init " + " ".join(given)
    seeds = parse_seeds(args.seeds)
    starts = [float(x) for x in args.starts.split(",")]
    rows = []
    with threadpool_limits(1):
        for scenario in args.scenarios.split(","):
            for seed in seeds:
                for t_s in starts:
                    r = one(scenario, seed, t_s, args.run, args.window, args.inflation)
                    rows.append(r)
                    msg = (f"init {r['init_method']} after {r['time_to_init_s']:.2f} s, "
                           f"tilt {r['tilt_err_deg']:.2f} deg, v {r['vel_err_mps']:.3f} m/s, "
                           f"ATE {r['ate_pos_m']:.3f} vs {r['gt_ate_pos_m']:.3f} m"
                           if r["success"] else f"FAILED: {r.get('reason')}")
                    print(f"{scenario} seed {seed} t_s {t_s:g}: {msg} ({r['wall_s']:.1f} s)", file=sys.stderr,
                          flush=True)
    per = {name: summarize([r for r in rows if r["scenario"] == name]) for name in args.scenarios.split(",")}
    per["all"] = summarize(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"command": command, "summary": per, "runs": rows}, indent=1,
                                                   default=float))
    write_md(out.with_suffix(".md"), command, per, rows)
    print(f"-> {out.with_suffix('.md')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
