"""The ``zenvio`` command: one entry point, one subcommand per subsystem.

Each subsystem's CLI module exposes ``register(subparsers)``, which adds its
subcommand(s) and sets ``func`` (called with the parsed namespace, returns an exit
code). Library code never exits; only ``main`` turns errors into exit codes.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from zenvio import __version__

# Order is the order in --help. A module that does not exist yet is skipped, so a
# partial checkout still runs what it has.
SUBCOMMAND_MODULES = (
    "sim.cli",
    "eval.harness",
    "agent.node_cli",
    "zenvio.fleet",
    "hub.merge_cli",
    "hub.cli",
    "eval.cli",
    "protocol.cli",
    "zenvio.demo",
)


class UserError(Exception):
    """A problem with the user's input: printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zenvio",
        description="Cooperative visual-inertial localization and mapping over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"zenvio {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def _dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as exc:
        # Bad input (a ValueError from config/file parsing names the field or line).
        print(f"zenvio {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"zenvio {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    return _dispatch(parser, parser.parse_args(argv))


def run_one(register, name: str, argv: list[str] | None = None) -> int:
    """``python -m MODULE ARGS`` = ``zenvio NAME ARGS``, loading only that subcommand.

    Child processes (fleet agents, the hub) start this way, so they do not import every
    subsystem's CLI. ``-v`` flags may stand anywhere.
    """
    parser = argparse.ArgumentParser(prog="zenvio")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    register(parser.add_subparsers(dest="command", metavar="COMMAND"))
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = [a for a in argv if a in ("-v", "-vv", "--verbose")]
    return _dispatch(parser, parser.parse_args([*verbose, name, *[a for a in argv if a not in verbose]]))


if __name__ == "__main__":
    sys.exit(main())
