"""``zenvio publish-sensors``: a dataset folder or MCAP file replayed live over Zenoh as a raw-image
device (zenvio.sources.publisher), for ``zenvio agent --sensors-from-zenoh``.

``register`` adds the subcommand (zenvio.cli.main); ``python -m zenvio.sources.cli ARGS``
runs it alone.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from zenvio.console import Progress
from zenvio.lifecycle import add_exit_with_parent_arg, run_one, stop_event
from zenvio.protocol.zenoh_config import add_zenoh_args, zenoh_options_from_args
from zenvio.sources.open_source import open_source
from zenvio.sources.publisher import PublishOptions, publish_source


def main(args) -> int:
    if args.fast and args.speed != 1.0:
        raise ValueError("--fast and --speed: give one")
    options = PublishOptions(fleet=args.fleet, agent_id=args.agent, speed=None if args.fast else args.speed,
                             loops=args.loop, raw=args.raw, calibration_every_s=args.calibration_every,
                             wait_timeout_s=args.wait_timeout, linger_s=args.linger)
    source = open_source(args.source, args.camera, args.calibration, args.image_topic, args.imu_topic)
    stop = stop_event(args.exit_with_parent, f"publish-sensors {args.agent}")
    bar = None if getattr(args, "quiet", False) else Progress(f"publish-sensors {args.agent}")
    result = publish_source(source, options, zenoh_options_from_args(args), stop, progress=bar)
    if bar is not None:
        bar.close()
    result.update(source=str(args.source), fleet=args.fleet, agent=args.agent, speed=options.speed,
                  loops=options.loops)
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "publish-sensors", help="replay a dataset folder or MCAP file live over Zenoh as a raw-image device",
        description="Publish a dataset folder (EuRoC / TUM-VI ASL layout) or an MCAP file (ROS 2 / Foxglove) "
        "on zv/<fleet>/agent/<id>/sensors/: "
        "the calibration (zenvio.v1.SensorCalibration, re-sent every --calibration-every s), the IMU "
        "(zenvio.v1.ImuSamples) and the images (foxglove.CompressedImage PNG on sensors/image, or "
        "foxglove.RawImage mono8 on sensors/image_raw with --raw), at real time x --speed, for "
        "`zenvio agent --sensors-from-zenoh`.")
    p.add_argument("source", metavar="SOURCE", help="a dataset folder in the ASL layout (holding mav0/), or an "
                                                    "MCAP file with images and sensor_msgs/Imu (ROS 2, Foxglove)")
    p.add_argument("--camera", default="cam0", help="the camera folder of mav0/ (default cam0)")
    p.add_argument("--calibration", metavar="PATH",
                   help="a Kalibr camchain-imucam YAML (TUM-VI), or for an MCAP file an EuRoC mav0 folder")
    p.add_argument("--image-topic", metavar="TOPIC", help="an MCAP file's image channel (default: its only one)")
    p.add_argument("--imu-topic", metavar="TOPIC", help="an MCAP file's IMU channel (default: its only one)")
    p.add_argument("--fleet", default="default", help="fleet name (a key chunk)")
    p.add_argument("--agent", default="0", help="agent id on the wire (a key chunk)")
    p.add_argument("--speed", type=float, default=1.0, help="x real time (default 1)")
    p.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--loop", type=int, default=1, metavar="N",
                   help="publish the images N times over, each pass shifted in time (a short slice as a "
                        "longer stream)")
    p.add_argument("--raw", action="store_true", help="foxglove.RawImage mono8 on sensors/image_raw instead of PNG")
    p.add_argument("--calibration-every", type=float, default=1.0, metavar="S",
                   help="re-send the calibration every S s of wall time (default 1)")
    p.add_argument("--wait-timeout", type=float, default=20.0,
                   help="wait this long for a subscriber to the images before starting, s")
    p.add_argument("--linger", type=float, default=0.5, help="stay up this long after the last image, s")
    p.add_argument("--report", metavar="FILE.json", help="what was published (counts, seconds)")
    add_exit_with_parent_arg(p)
    add_zenoh_args(p)
    p.set_defaults(func=main)


def standalone(argv=None) -> int:
    """``python -m zenvio.sources.cli ARGS`` = ``zenvio publish-sensors ARGS``."""
    return run_one(register, "publish-sensors", argv)


if __name__ == "__main__":
    sys.exit(standalone())
