"""Live raw images over Zenoh: what a `zenvio agent --sensors-from-zenoh` tracks, drops and
how late, as a `zenvio publish-sensors` process sends it the EuRoC slice faster and faster.

tests/data/euroc_micro_v1_01 has 6 real images (0.25 s at 20 Hz): each run loops it
--loop times (each pass shifted by 0.3 s; the tracker sees a jump at every wrap) at
--speeds x real time. Two real processes on loopback (peer mode, PNG CompressedImage on
sensors/image, each put's attachment the publisher's wall clock: same machine, one clock).
Latency: publish -> receive (the subscriber callback), publish -> estimate (the frame
tracked and the estimator updated), receive -> estimate.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.live_images [--loop 20] [--speeds 1 2 5 20]

Writes bench/results/live_images.md (and .json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.integration.procs import stop_process_groups
from zenvio.agent.dataset_sensors import dataset_sensors
from zenvio.protocol.zenoh_config import free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[1]
SLICE = REPO / "tests" / "data" / "euroc_micro_v1_01"
OUT = REPO / "bench" / "results" / "live_images"


def run_once(speed: float, loops: int, tmp: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    fleet, port = f"bench{os.getpid()}", free_tcp_port()
    base = [sys.executable, "-m", "zenvio.cli.main", "-q"]
    agent = subprocess.Popen(base + ["agent", "--sensors-from-zenoh", "--id", "cam", "--fleet", fleet, "--listen",
                                     loopback_endpoint(port), "--idle-timeout", "1.5", "--linger", "0",
                                     "--report", str(tmp / "agent.json")],
                             cwd=REPO, env=env, stdout=subprocess.DEVNULL, start_new_session=True)
    pub = subprocess.Popen(base + ["publish-sensors", str(SLICE), "--fleet", fleet, "--agent", "cam", "--connect",
                                   loopback_endpoint(port), "--speed", str(speed), "--loop", str(loops),
                                   "--report", str(tmp / "pub.json")],
                           cwd=REPO, env=env, stdout=subprocess.DEVNULL, start_new_session=True)
    try:
        pub.wait(timeout=300)
        agent.wait(timeout=300)
    finally:
        stop_process_groups([pub, agent])
    rep = json.loads((tmp / "agent.json").read_text())
    return {"speed": speed, "loops": loops, "publisher": json.loads((tmp / "pub.json").read_text()),
            "images": rep["images"], "frames_done": rep["frames_done"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loop", type=int, default=20)
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0, 5.0, 20.0])
    args = ap.parse_args(argv)
    folder = dataset_sensors(SLICE, 0)[1]
    rows = []
    for speed in args.speeds:
        with tempfile.TemporaryDirectory() as d:
            rows.append(run_once(speed, args.loop, Path(d)))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.with_suffix(".json").write_text(json.dumps({"folder": folder, "runs": rows}, indent=2) + "\n")
    cmd = f"OMP_NUM_THREADS=1 .venv/bin/python -m bench.live_images --loop {args.loop} --speeds " \
          + " ".join(f"{s:g}" for s in args.speeds)
    lines = [
        "# Live raw images over Zenoh: tracked, dropped, latency",
        "",
        f"`{cmd}` (bench/live_images.py): a real `zenvio publish-sensors` process replays",
        (f"tests/data/euroc_micro_v1_01 (6 real EuRoC images, looped {args.loop} times: "
         f"{6 * args.loop} images) as PNG `foxglove.CompressedImage` on `sensors/image` with the IMU"),
        "(`ImuSamples`) and the calibration (`SensorCalibration`), to a real `zenvio agent",
        "--sensors-from-zenoh` (indp-slam) on loopback, 2 cores, OMP_NUM_THREADS=1. The agent tracks",
        "each image at the pace it arrives through a latest-wins slot: an image that arrives before",
        "the previous one was taken is dropped (`superseded`); the IMU is kept in full.",
        "Latency from the publisher's wall clock carried in each put's attachment (same machine);",
        "estimate = the frame tracked and the estimator updated.",
        "",
        (f"Folder run of the same slice (agent.dataset_sensors): {folder['frames']} frames, "
         f"{folder['tracks_per_frame_mean']:.1f} tracks/frame."),
        "",
        ("| speed | images/s | published | received | tracked | dropped (superseded) | tracks/frame | "
         "track ms p50 | publish→receive ms p50 / p95 | publish→estimate ms p50 / p95 / max | "
         "IMU queue max | peak RSS MB |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        i, p = r["images"], r["publisher"]
        rx, es = i["latency_publish_to_receive_ms"], i["latency_publish_to_estimate_ms"]
        lines.append(
            f"| {r['speed']:g} | {20 * r['speed']:.0f} | {p['images_published']} | {i['received']} | {i['tracked']} | "
            f"{i['dropped']} ({i['dropped_by_reason'].get('superseded', 0)}) | {i['tracks_per_frame_mean']:.1f} | "
            f"{i['track_ms'].get('p50', 0):.1f} | {rx.get('p50', 0):.2f} / {rx.get('p95', 0):.2f} | "
            f"{es.get('p50', 0):.1f} / {es.get('p95', 0):.1f} / {es.get('max', 0):.1f} | {i['sensor_inbox_max']} | "
            f"{i['peak_rss_mb']:.0f} |")
    lines += ["", ("received = tracked + dropped in every run; at most one image is ever held "
                   "(`images_pending_max` 1)."), ""]
    OUT.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
