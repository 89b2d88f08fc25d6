"""The whole agent on pixels at EuRoC's 20 Hz: the image front-end plus indp-slam, per frame,
single-threaded (cv2.setNumThreads(1), one BLAS thread), against the 12.8 ms per frame that
OpenVINS' documentation gives for its monocular EuRoC V1_01 run (C++).

Two parts, each measured in this run:

- real pixels: EuRoC V1_01's first 4.7 s (../shared/data/euroc_micro_v1_01, 95 frames;
  the vehicle sits still, so the estimator sees little parallax after its static start):
  front-end ms per frame and estimator ms per frame after initialization, as `zenvio run
  --dataset` runs them;
- a moving 20 Hz camera with as many tracks as the front-end keeps (the simulator's room
  around EuRoC MH_04's flight, the front-end's default track count, EuRoC's cam0): the
  estimator's ms per frame in motion, which the still slice cannot show.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.agent_speed [--out bench/results/agent_speed.md]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from zenvio.agent.dataset_sensors import dataset_sensors
from zenvio.agent.frontend import FrontendOptions
from zenvio.agent.pipeline import run_agent
from zenvio.eval.metrics import ate
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
SLICE = REPO.parent / "shared" / "data" / "euroc_micro_v1_01"
MH04 = REPO.parent / "shared" / "data" / "euroc" / "MH_04_difficult.csv"
OPENVINS_MS = 12.8


def _stats(ms: np.ndarray) -> str:
    return f"{np.mean(ms):.2f} / {np.median(ms):.2f} / {np.percentile(ms, 95):.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0, help="seconds of the moving simulated run")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "agent_speed.md"))
    args = ap.parse_args(argv)
    for need in (SLICE, MH04):
        if not need.exists():
            print(f"bench.agent_speed: {need} not found (the shared reference data)", file=sys.stderr)
            return 2
    cv2.setNumThreads(1)
    rows = []
    with threadpool_limits(1):
        sensors, fe = dataset_sensors(SLICE, 0)
        run = run_agent("indp-slam", sensors)
        n0 = len(sensors.frames) - len(run.estimates)  # frames before the static start
        est_ms = np.asarray(run.frame_time_s)[n0:] * 1e3
        fe_ms = fe["ms_per_frame_mean"]
        rows.append(("EuRoC V1_01 cam0, real images, still (95 frames; estimator after its start at "
                     f"{run.estimates.t[0]:.1f} s)", fe["tracks_per_frame_mean"], f"{fe_ms:.2f}", _stats(est_ms),
                     fe_ms + float(np.mean(est_ms))))
        n_tracks = FrontendOptions().num_features
        cfg = load_scenario("room", duration_s=args.duration, agents={"count": 1},
                            trajectory={"kind": "file", "files": [str(MH04)]},
                            camera={"fps": 20.0, "max_features": n_tracks})
        result = simulate(cfg, 0)
        sim = result.sensors[0]
        run = run_agent("indp-slam", sim)
        moving_ate = ate(run.estimates, result.truth[0])["ate_pos_m"]
        est_ms = np.asarray(run.frame_time_s) * 1e3
        tracks = float(np.mean([len(f.track_ids) for f in sim.frames]))
        rows.append((f"simulated room around MH_04, moving, 20 Hz, {args.duration:g} s, ATE "
                     f"{moving_ate * 100:.1f} cm (estimator only; front-end as the pan below)",
                     tracks, "-", _stats(est_ms), None))
    pan_ms = {px: _frontend_pan_ms(px) for px in (20.0, 40.0)}
    moving_ms = float(np.mean(est_ms))
    lines = [
        "# The whole agent at EuRoC's 20 Hz: front-end + indp-slam per frame",
        "",
        f"Command: `OMP_NUM_THREADS=1 .venv/bin/python -m bench.agent_speed` (single-threaded OpenCV and BLAS; "
        f"load average {os.getloadavg()[0]:.1f} on 2 cores when it ended, a shared machine).",
        "",
        "| run | tracks / frame | front-end ms (mean) | estimator ms per frame (mean / median / p95) "
        "| total ms (mean) |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, tracks, fe_s, est_s, total in rows:
        lines.append(f"| {label} | {tracks:.0f} | {fe_s} | {est_s} | {'-' if total is None else f'{total:.2f}'} |")
    lines += ["", "Moving camera, the whole agent: the front-end on the real images panned (bench/results/frontend.md's "
              "pans, measured again here) plus the estimator in motion above, against OpenVINS' "
              f"{OPENVINS_MS} ms (C++):", ""]
    for px, ms in pan_ms.items():
        total = ms + moving_ms
        lines.append(f"- pan {px:.0f} px per frame: front-end {ms:.2f} ms + estimator {moving_ms:.2f} ms = "
                     f"**{total:.1f} ms per frame**, {total / OPENVINS_MS:.2f}x OpenVINS "
                     f"({'below' if total < OPENVINS_MS else 'above'} it); the 50 ms of a 20 Hz frame "
                     f"{'met' if total < 50 else 'NOT met'}.")
    lines += ["", f"OpenVINS' {OPENVINS_MS} ms comes from its documentation (another machine, C++), not from this run: "
              "the comparison is the issue's yardstick, not a same-machine ratio. The estimator's profile in motion "
              "(cProfile, this scenario): MSCKF update ~50 % of its time, of which the batched Gauss-Newton "
              "triangulation about half.", ""]
    text = "\n".join(lines)
    print(text)
    Path(args.out).write_text(text, encoding="utf-8")
    return 0


def _frontend_pan_ms(peak_px: float) -> float:
    """Mean Tracker ms per frame on the real slice panned peak_px per frame (as bench.frontend_speed)."""
    from bench.frontend_speed import cost_and_tracks, pan, read_camera, read_images

    cam, _ = read_camera(SLICE / "mav0" / "cam0")
    seq, pinhole, _ = pan(read_images(SLICE, "cam0"), cam, peak_px)
    with threadpool_limits(1):
        return cost_and_tracks(seq, pinhole, repeats=1)["tracker_ms"]


if __name__ == "__main__":
    raise SystemExit(main())
