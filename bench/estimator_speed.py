"""Estimator speed at the CI-VIO Table I configuration (single-threaded BLAS).

Prints, per scenario and variant, the per-frame compute time (propagate, update, total:
median and p95) and the real-time factor = simulated time / wall time of the estimator
(feeding IMU + frames + pose readout), measured side by side in one run.

    .venv/bin/python -m bench.estimator_speed [--duration 60] [--seed 0] [--out bench/results/estimator_speed.md]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.variants import make_estimator
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

CASES = (
    # (label, scenario, overrides, max_slam)
    ("AR-like (ar_table, 25 feats, 3 SLAM)", "ar_table", {}, 3),
    ("ETH-like (room, 50 feats, 5 SLAM)", "room", {}, 5),
)


def time_run(sensors, variant, opts):
    est = make_estimator(variant, sensors.calibration, sensors.initial, opts)
    imu = sensors.imu
    j = 0
    prop, upd = [], []
    t0 = time.perf_counter()
    c0 = time.process_time()
    for fr in sensors.frames:
        k = int(np.searchsorted(imu.t, fr.t, side="right"))
        est.feed_imu_batch(imu.t[j:k], imu.gyro[j:k], imu.accel[j:k])
        j = k
        r = est.feed_frame(fr)
        est.pose()
        prop.append(r.propagate_s)
        upd.append(r.update_s)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    sim_t = sensors.frames[-1].t - sensors.frames[0].t
    return np.array(prop) * 1e3, np.array(upd) * 1e3, sim_t / wall, sim_t / cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/results/estimator_speed.md")
    args = ap.parse_args(argv)
    rows = []
    with threadpool_limits(1):
        for label, scen, ov, nslam in CASES:
            sim = simulate(load_scenario(scen, duration_s=args.duration, agents__count=1, **ov), args.seed)
            s = sim.sensors[0]
            nfeat = np.mean([len(f.track_ids) for f in s.frames])
            for variant in ("imu-only", "indp", "indp-slam"):
                p, u, rtf, rtf_cpu = time_run(s, variant, EstimatorOptions(max_slam=nslam))
                tot = p + u
                row = (label, variant, f"{nfeat:.0f}", f"{np.median(p):.2f}", f"{np.median(u):.2f}",
                       f"{np.median(tot):.2f}", f"{np.percentile(tot, 95):.2f}", f"{rtf:.1f}", f"{rtf_cpu:.1f}")
                rows.append(row)
                print(" | ".join(row), flush=True)
    hdr = ("case", "variant", "feats/frame", "propagate ms (median)", "update ms (median)",
           "total ms (median)", "total ms (p95)", "real-time factor (wall)",
           "real-time factor (CPU time)")
    lines = ["# Estimator speed (one core, single-threaded BLAS)", "",
             f"Command: `.venv/bin/python -m bench.estimator_speed --duration {args.duration:g} --seed {args.seed}`",
             "", "Real-time factor = simulated seconds / estimator wall seconds (IMU feed + frames + pose).",
             "Goal: >= 15x at the Table I configuration; the paper's C++ takes ~3 ms per frame (Table IV).",
             f"Load average when the run ended: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (a shared",
             "machine: wall-clock figures grow with load; the CPU-time factor excludes waiting for the CPU).", "",
             "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
