"""``zenvio record`` / ``zenvio replay``: Zenoh traffic to and from MCAP (protocol/traffic.py);
``zenvio site init`` / ``zenvio router``: a site's certificates and access control
(protocol/site.py) and the router that enforces it."""
from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from zenvio.lifecycle import UserError, stop_event
from zenvio.protocol.site import SitePlan, init_site, parse_host_port
from zenvio.protocol.traffic import record, recording_is_truncated, replay
from zenvio.protocol.zenoh_config import ZenohOptions, add_zenoh_args, build_config, zenoh_options_from_args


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


def site_init_main(args) -> int:
    host, port = parse_host_port(args.router_host)
    agents = tuple(a.strip() for a in args.agents.split(",") if a.strip())
    observers = tuple(a.strip() for a in (args.observers or "").split(",") if a.strip())
    plan = SitePlan(fleet=args.fleet, router_host=host, port=port, hub=args.hub, agents=agents, observers=observers,
                    days=args.days, install_root=args.install_root)
    try:
        written = init_site(args.dir, plan, force=args.force)
    except FileExistsError as exc:
        raise UserError(str(exc)) from None
    if not args.quiet:
        print(f"site {plan.fleet} in {Path(args.dir).resolve()}: CA ca.crt (its key ca.key: keep it off the hosts), "
              f"router {host}:{port} router.json5, participants {', '.join(plan.participants)} "
              f"(<name>/client.json5)", file=sys.stderr)
        for name, path in written.items():
            print(f"  {name}: {path}", file=sys.stderr)
    return 0


def _config_value(conf, key: str):
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def router_main(args) -> int:
    if not Path(args.zenoh_config).is_file():
        raise FileNotFoundError(f"--zenoh-config {args.zenoh_config}: no such file")
    conf = build_config(ZenohOptions(mode="router", listen=list(args.listen), connect=list(args.connect),
                                     lease_s=args.lease, config_file=args.zenoh_config))
    endpoints = _config_value(conf, "listen/endpoints") or []
    acl = _config_value(conf, "access_control") or {}
    stop = stop_event(name="zenvio router")
    with zenoh.open(conf) as s:
        what = (f"access control on ({len(acl.get('subjects') or [])} subjects, "
                f"default {acl.get('default_permission')})"
                if acl.get("enabled") else "no access control")
        print(f"zenvio router {s.info.zid()} listening on {', '.join(map(str, endpoints)) or '(zenoh defaults)'}; "
              f"{what}", file=sys.stderr, flush=True)
        stop.wait()
    print("zenvio router stopped", file=sys.stderr)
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

    p = subparsers.add_parser("site", help="a site's CA, certificates and access-controlled Zenoh configs")
    site = p.add_subparsers(dest="site_command", metavar="SUBCOMMAND", required=True)
    q = site.add_parser("init", help="write a site: CA, router certificate and config, one directory per participant")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--fleet", required=True)
    q.add_argument("--router-host", required=True, metavar="HOST[:PORT]",
                   help="the name clients connect to (the router certificate's subjectAltName); port default 7448")
    q.add_argument("--hub", required=True, metavar="NAME", help="the hub's name (its certificate's common name)")
    q.add_argument("--agents", required=True, metavar="ID,...", help="agent ids, as in their keys")
    q.add_argument("--observers", metavar="NAME,...",
                   help="read-only participants (a recorder, a viewer): they may subscribe and query only")
    q.add_argument("--days", type=int, default=365, help="certificate validity (default 365)")
    q.add_argument("--install-root", metavar="PATH",
                   help="where DIR will be on the hosts (paths in the configs; default: DIR itself)")
    q.add_argument("--force", action="store_true", help="overwrite an existing site in DIR")
    q.set_defaults(func=site_init_main)

    p = subparsers.add_parser("router", help="run a Zenoh router (a site's router.json5: TLS and access control)")
    p.add_argument("--zenoh-config", required=True, metavar="FILE.json5", help="e.g. a `zenvio site init` router.json5")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="replaces the config's listen endpoints, e.g. tls/0.0.0.0:7448")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="another router of the site")
    p.add_argument("--lease", type=float, metavar="S", help="link lease (leave detection of hung peers)")
    p.set_defaults(func=router_main)
