"""``zenvio track SOURCE --out TRACKS.mcap [--overlay DIR]``: the image front-end alone.

Tracks a dataset folder's images (zenvio.agent.frontend) and writes what an agent's
estimator would eat: the recording's calibration, IMU and CameraFrame channels
(``/agent/<id>/camera``, times on the dataset's clock), so that ``zenvio run --input
TRACKS.mcap`` runs the estimator on it. ``--overlay DIR`` also writes each image with its
tracks drawn (a circle per track, a tail over its last positions), for a person to look at.
"""
from __future__ import annotations

import argparse
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np

from zenvio.agent.dataset_sensors import DatasetOptions, dataset_sensors, open_dataset
from zenvio.console import progress_bar
from zenvio.protocol.recording import write_sensors_file

TAIL = 10  # positions of a track drawn behind it


def _color(track_id: int) -> tuple[int, int, int]:
    h = zlib.crc32(int(track_id).to_bytes(8, "little", signed=True))
    return (64 + h % 192, 64 + (h >> 8) % 192, 64 + (h >> 16) % 192)


def write_overlays(source, frames, out_dir: Path) -> int:
    """Each of ``source``'s images that was tracked, with the tracks of ``frames`` drawn, as
    ``out_dir/<t_ns>.png``; returns the number written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    by_t = {round(f.t, 6): f for f in frames}
    history: dict[int, list] = {}
    n = 0
    for img in source.images():
        f = by_t.get(round(img.t, 6))
        if f is None:
            continue
        canvas = cv2.cvtColor(img.image, cv2.COLOR_GRAY2BGR)
        for tid, (u, v) in zip(f.track_ids.tolist(), f.uv):
            tail = history.setdefault(tid, [])
            tail.append((int(round(u)), int(round(v))))
            del tail[:-TAIL]
            c = _color(tid)
            if len(tail) > 1:
                cv2.polylines(canvas, [np.array(tail, np.int32)], False, c, 1, cv2.LINE_AA)
            cv2.circle(canvas, tail[-1], 3, c, 1, cv2.LINE_AA)
        for tid in [t for t in history if t not in set(f.track_ids.tolist())]:
            del history[tid]
        cv2.putText(canvas, f"{len(f.track_ids)} tracks", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 1,
                    cv2.LINE_AA)
        cv2.imwrite(str(out_dir / f"{img.t_ns}.png"), canvas)
        n += 1
    return n


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise ValueError(f"--out {out}: expected a .mcap file")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out: no such folder: {out.parent}")
    options = DatasetOptions(camera=args.camera, calibration=args.calibration)
    label = f"track {Path(args.source).name}"
    progress = progress_bar(label, quiet=args.quiet)
    sensors, report = dataset_sensors(args.source, args.agent, options, progress)
    n = write_sensors_file(out, [sensors])
    print(f"zenvio track: {report['frames']} frames, {report['tracks_per_frame_mean']:.0f} tracks per frame, "
          f"{report['ms_per_frame_mean']:.1f} ms per frame, skipped {report['skipped']} -> {out} ({n} messages)",
          file=sys.stderr)
    if args.overlay:
        k = write_overlays(open_dataset(args.source, options), sensors.frames, Path(args.overlay))
        print(f"zenvio track: {k} overlay images -> {args.overlay}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="the image front-end alone: a dataset's images to feature tracks (MCAP)",
        description=__doc__)
    p.add_argument("source", metavar="SOURCE", help="a dataset folder in the ASL layout (EuRoC, TUM-VI: holding mav0/)")
    p.add_argument("--out", required=True, metavar="TRACKS.mcap", help="the recording to write")
    p.add_argument("--overlay", metavar="DIR", help="also write every image with its tracks drawn here")
    p.add_argument("--agent", type=int, default=0, help="the agent id the recording's channels carry (default 0)")
    p.add_argument("--camera", default="cam0", help="the camera folder of mav0/ (default cam0)")
    p.add_argument("--calibration", metavar="YAML",
                   help="a Kalibr camchain-imucam YAML overriding the folder's camera and extrinsics (TUM-VI)")
    p.set_defaults(func=main)
