"""The ``zenvio`` command: one entry point, one subcommand per subsystem.

Each subcommand's CLI module exposes ``register(subparsers)``, which adds its subcommand(s)
and sets ``func`` (called with the parsed namespace, returns an exit code). Library code
never exits; zenvio.lifecycle.dispatch turns errors into exit codes.

``zenvio CMD …`` imports only CMD's module: importing every subsystem (numpy, scipy,
OpenCV, Zenoh, CHOLMOD, faiss, rerun, matplotlib) costs about 3.2 s (`zenvio --help`,
measured on 2 cores) against 1.5 s for `zenvio sim --help`, so the table below loads each
module in its own function, and ``zenvio --help`` alone imports them all.
"""
from __future__ import annotations

import sys
from collections.abc import Callable
from types import ModuleType

from zenvio import __version__
from zenvio.lifecycle import GLOBAL_FLAGS, command_parser, dispatch, global_flags_first


# Function-local imports, on purpose: see the module docstring (import cost).
def _sim() -> ModuleType:
    from zenvio.sim import cli
    return cli


def _run() -> ModuleType:
    from zenvio.cli import run
    return run


def _agent() -> ModuleType:
    from zenvio.agent import node_cli
    return node_cli


def _fleet() -> ModuleType:
    from zenvio.cli import fleet
    return fleet


def _merge() -> ModuleType:
    from zenvio.hub.batch import cli
    return cli


def _hub() -> ModuleType:
    from zenvio.hub.service import cli
    return cli


def _eval() -> ModuleType:
    from zenvio.eval import cli
    return cli


def _traffic() -> ModuleType:
    from zenvio.protocol import cli
    return cli


def _track() -> ModuleType:
    from zenvio.cli import track
    return track


def _publish_sensors() -> ModuleType:
    from zenvio.sources import cli
    return cli


def _demo() -> ModuleType:
    from zenvio.cli import demo
    return demo


# Subcommand -> the module that registers it; the order is the order in --help.
COMMANDS: dict[str, Callable[[], ModuleType]] = {
    "sim": _sim, "run": _run, "agent": _agent, "fleet": _fleet, "merge": _merge, "hub": _hub,
    "track": _track, "eval": _eval, "record": _traffic, "replay": _traffic, "site": _traffic,
    "router": _traffic, "publish-sensors": _publish_sensors, "demo": _demo,
}


def build_parser(only: str | None = None):
    """The whole parser (every subcommand), or only the one that registers ``only``."""
    parser, sub = command_parser()
    parser.description = "Cooperative visual-inertial localization and mapping over Zenoh."
    parser.add_argument("--version", action="version", version=f"zenvio {__version__}")
    loaders = [COMMANDS[only]] if only in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for load in loaders:
        load().register(sub)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the first argument that is not -v / -q)."""
    rest = [a for a in argv if a not in GLOBAL_FLAGS]
    return rest[0] if rest and rest[0] in COMMANDS else None


def main(argv: list[str] | None = None) -> int:
    argv = global_flags_first(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser(_command_of(argv))
    return dispatch(parser, parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
