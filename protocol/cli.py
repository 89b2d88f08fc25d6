"""``zenvio record`` / ``zenvio replay``: Zenoh traffic to and from MCAP (protocol/traffic.py)."""
from __future__ import annotations

import signal
import sys
import threading
import time


def _zenoh_args(p) -> None:
    p.add_argument("--mode", default="peer", choices=["peer", "client", "router"])
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-config", metavar="FILE.json5")


def _session(args):
    import zenoh

    from protocol.zenoh_config import ZenohOptions, build_config

    return zenoh.open(build_config(ZenohOptions(mode=args.mode, listen=list(args.listen), connect=list(args.connect),
                                                config_file=args.zenoh_config)))


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    return stop


def record_main(args) -> int:
    import zenoh

    from protocol.traffic import record

    for k in args.keyexpr:
        zenoh.KeyExpr(k)  # raises ZError for an invalid key expression
    stop = _stop_on_signals()
    if args.duration:
        threading.Timer(args.duration, stop.set).start()
    with _session(args) as s:
        stats = record(s, args.keyexpr, args.out, stop, max_messages=args.max_messages)
    print(f"recorded {stats.messages} messages ({stats.bytes} B) on {stats.channels} channels -> {args.out}",
          file=sys.stderr)
    return 0


def replay_main(args) -> int:
    from protocol.traffic import replay

    if args.speed is not None and not args.speed > 0:
        raise ValueError(f"--speed {args.speed}: must be > 0")
    stop = _stop_on_signals()
    with _session(args) as s:
        time.sleep(args.wait)  # let subscribers be discovered: earlier puts are dropped (ZENOH.md)
        n = replay(s, args.file, speed=None if args.fast else (args.speed or 1.0), stop=stop)
    print(f"replayed {n} messages from {args.file}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("record", help="record Zenoh traffic to MCAP (with protobuf schemas)")
    p.add_argument("keyexpr", nargs="+", metavar="KEYEXPR", help="e.g. 'zv/fleet/**'")
    p.add_argument("--out", required=True, metavar="FILE.mcap")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: SIGINT)")
    p.add_argument("--max-messages", type=int, metavar="N")
    _zenoh_args(p)
    p.set_defaults(func=record_main)

    p = subparsers.add_parser("replay", help="publish a recorded MCAP back onto Zenoh")
    p.add_argument("file", metavar="FILE.mcap")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, help="x recorded timing (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--wait", type=float, default=1.0, help="seconds to wait for subscribers before replaying")
    _zenoh_args(p)
    p.set_defaults(func=replay_main)
