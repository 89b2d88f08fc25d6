"""``zenvio record`` / ``zenvio replay``: Zenoh traffic to and from MCAP (protocol/traffic.py)."""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import zenoh

from zenvio.lifecycle import stop_event
from zenvio.protocol.traffic import record, recording_is_truncated, replay
from zenvio.protocol.zenoh_config import add_zenoh_args, build_config, zenoh_options_from_args


def _session(args):
    return zenoh.open(build_config(zenoh_options_from_args(args)))


def record_main(args) -> int:
    for k in args.keyexpr:
        zenoh.KeyExpr(k)  # raises ZError for an invalid key expression
    stop = stop_event(name="zenvio record/replay")
    if args.duration:
        threading.Timer(args.duration, stop.set).start()
    with _session(args) as s:
        stats = record(s, args.keyexpr, args.out, stop, max_messages=args.max_messages)
    print(f"recorded {stats.messages} messages ({stats.bytes} B) on {stats.channels} channels, "
          f"{stats.foxglove} Foxglove views -> {args.out}", file=sys.stderr)
    return 0


def replay_main(args) -> int:
    if args.speed is not None and not args.speed > 0:
        raise ValueError(f"--speed {args.speed}: must be > 0")
    if not Path(args.file).is_file():
        raise FileNotFoundError(f"no such recording: {args.file}")
    truncated = recording_is_truncated(args.file)
    stop = stop_event(name="zenvio record/replay")
    with _session(args) as s:
        time.sleep(args.wait)  # let subscribers be discovered: earlier puts are dropped (ARCHITECTURE.md "Zenoh")
        n = replay(s, args.file, speed=None if args.fast else (args.speed or 1.0), stop=stop)
    note = " (a truncated recording: salvaged up to its last complete chunk)" if truncated else ""
    print(f"replayed {n} messages from {args.file}{note}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("record", help="record Zenoh traffic to MCAP (with protobuf schemas)")
    p.add_argument("keyexpr", nargs="+", metavar="KEYEXPR", help="e.g. 'zv/fleet/**'")
    p.add_argument("--out", required=True, metavar="FILE.mcap")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: SIGINT)")
    p.add_argument("--max-messages", type=int, metavar="N")
    add_zenoh_args(p)
    p.set_defaults(func=record_main)

    p = subparsers.add_parser("replay", help="publish a recorded MCAP back onto Zenoh")
    p.add_argument("file", metavar="FILE.mcap")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, help="x recorded timing (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--wait", type=float, default=1.0, help="seconds to wait for subscribers before replaying")
    add_zenoh_args(p)
    p.set_defaults(func=replay_main)
