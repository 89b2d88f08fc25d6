"""Build a ``zenoh.Config`` from a few typed options (peer on loopback, client, router).

Multicast scouting is off unless asked for (ARCHITECTURE.md "Zenoh": it fails silently in
containers and lets parallel test runs meet).
"""
from __future__ import annotations

import json
import socket
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from zenvio.lifecycle import one_line

MODES = ("peer", "client", "router")


@dataclass
class ZenohOptions:
    """mode: peer | client | router; listen / connect: endpoints like "tcp/127.0.0.1:7447";
    config_file: a JSON5 zenoh config loaded first (the options then override it);
    lease_s: link lease (how fast a hung peer is declared gone)."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = True
    lease_s: float | None = None
    config_file: str | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: expected one of {', '.join(MODES)}")
        for ep in [*self.listen, *self.connect]:
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
        if self.lease_s is not None and not self.lease_s > 0:
            raise ValueError(f"zenoh lease_s {self.lease_s!r}: must be > 0")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (tests give each process its own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{int(port)}"


def build_config(options: ZenohOptions):
    """A zenoh.Config for ``options``."""

    if options.config_file:
        path = Path(options.config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:  # a JSON5 syntax error or an unknown key: one line naming the file
            raise ValueError(f"--zenoh-config {path}: not a valid zenoh config: {one_line(exc)}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(options.mode))
    if options.listen:
        conf.insert_json5("listen", json.dumps({"endpoints": list(options.listen)}))
    if options.connect:
        conf.insert_json5("connect", json.dumps({"endpoints": list(options.connect)}))
    # Insert whole objects: inserting a sub-key under a null parent fails (ARCHITECTURE.md "Zenoh").
    conf.insert_json5(
        "scouting",
        json.dumps({"multicast": {"enabled": bool(options.multicast_scouting)},
                    "gossip": {"enabled": bool(options.gossip)}}),
    )
    if options.lease_s is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(options.lease_s * 1000)))
    return conf


def peer_loopback(listen_port: int, connect_ports: list[int] = ()) -> ZenohOptions:
    """Peer listening on 127.0.0.1:listen_port (0 = any free port) and connecting to others."""
    return ZenohOptions(
        mode="peer",
        listen=[loopback_endpoint(listen_port)],
        connect=[loopback_endpoint(p) for p in connect_ports if p != listen_port],
    )


def add_zenoh_args(parser) -> None:
    """The Zenoh session flags every zenvio process takes (an argparse group)."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", default=None, choices=["peer", "client", "router"],
                   help="zenoh session mode (default: the --zenoh-config file's, else peer)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="peer or router to connect to")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="a zenoh config file (deploy/zenoh/*.json5)")
    g.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--lease", type=float, metavar="S", help="link lease (leave detection of hung peers)")


def config_file_mode(path: str | None) -> str | None:
    """The mode a zenoh config file sets (None: no file, unreadable, or no mode in it): a
    `zenvio site` client.json5 makes its session a client without --mode."""
    if not path or not Path(path).is_file():
        return None
    try:
        mode = json.loads(zenoh.Config.from_file(str(path)).get_json("mode"))
    except (zenoh.ZError, ValueError):
        return None  # build_config reports a bad file in one line
    return mode if mode in MODES else None


def zenoh_options_from_args(args) -> ZenohOptions:
    """ZenohOptions from the flags of ``add_zenoh_args``."""
    return ZenohOptions(mode=args.mode or config_file_mode(args.zenoh_config) or "peer", listen=list(args.listen),
                        connect=list(args.connect),
                        multicast_scouting=args.multicast, lease_s=args.lease, config_file=args.zenoh_config)
