"""Process lifecycle: how every zenvio command starts, logs, stops and reports bad input.

``dispatch`` turns a parsed command line into an exit code (library code never exits);
``run_one`` starts a single subcommand as ``python -m MODULE`` (how fleets launch their
children); ``stop_event``, ``EventLog`` and ``RejectLog`` serve the long-running processes
(agent, hub, record).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections import defaultdict

log = logging.getLogger(__name__)

VERBOSE_FLAGS = ("-v", "-vv", "--verbose")
QUIET_FLAGS = ("-q", "--quiet")
# Accepted before or after the subcommand: moved in front of it before parsing (global_flags_first).
GLOBAL_FLAGS = (*VERBOSE_FLAGS, *QUIET_FLAGS)


class UserError(Exception):
    """A problem with the user's input: printed without a traceback."""


def dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run the chosen subcommand's ``func``; failures become one line on stderr.

    Exit codes: 2 for bad input (UserError, ValueError, FileNotFoundError, a file that is not
    a readable MCAP recording: ``mcap.exceptions``), 1 for a Zenoh failure at run time (a
    listen port already in use, a router that cannot be reached: ``zenoh.ZError``), 130 on
    Ctrl-C. ``-q`` logs errors only (and turns progress output off, ``args.quiet``).
    """
    quiet = bool(getattr(args, "quiet", False))
    logging.basicConfig(
        level=logging.ERROR if quiet else logging.WARNING - 10 * min(getattr(args, "verbose", 0), 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as exc:
        # Bad input (a ValueError from config/file parsing names the field or line).
        print(f"zenvio {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:
        # Matched by module name: importing zenoh or mcap here would cost every command its
        # import time, and the ground floor imports no third-party I/O library.
        origin = _library_of(exc)
        if origin is None:
            raise
        print(f"zenvio {args.command}: error: {origin}: {one_line(exc)}", file=sys.stderr)
        return 2 if origin == "mcap" else 1
    except KeyboardInterrupt:
        print(f"zenvio {args.command}: interrupted", file=sys.stderr)
        return 130


def _library_of(exc: BaseException) -> str | None:
    """"zenoh" or "mcap" when ``exc`` comes from that library (by its class's module), else None."""
    for cls in type(exc).__mro__:
        top = (cls.__module__ or "").split(".")[0]
        if top in ("zenoh", "mcap"):
            return top
    return None


def one_line(exc: BaseException) -> str:
    """An exception's message on one line, without the Rust source locations Zenoh appends."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip()


def command_parser(prog: str = "zenvio") -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The top-level parser (``-v``, ``-q``) and the subparsers a command module registers into.

    ``-v`` and ``-q`` belong to the top level only (every subcommand gets ``args.verbose`` and
    ``args.quiet``); a subcommand must not define them again: its default would overwrite the
    top-level value. global_flags_first moves them in front wherever they stand.
    """
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="errors only, no progress output")
    return parser, parser.add_subparsers(dest="command", metavar="COMMAND")


def global_flags_first(argv: list[str]) -> list[str]:
    """``-v`` / ``-q`` flags moved in front, so that they may stand anywhere on the command line."""
    flags = [a for a in argv if a in GLOBAL_FLAGS]
    return [*flags, *[a for a in argv if a not in GLOBAL_FLAGS]]


verbose_first = global_flags_first  # the earlier name


def run_one(register, name: str, argv: list[str] | None = None) -> int:
    """``python -m MODULE ARGS`` = ``zenvio NAME ARGS``, loading only that subcommand.

    Child processes (fleet agents, the hub) start this way, so they do not import every
    subsystem's CLI. ``-v`` / ``-q`` flags may stand anywhere.
    """
    parser, sub = command_parser()
    register(sub)
    argv = global_flags_first(list(sys.argv[1:] if argv is None else argv))
    n = sum(a in GLOBAL_FLAGS for a in argv)
    return dispatch(parser, parser.parse_args([*argv[:n], name, *argv[n:]]))


def add_exit_with_parent_arg(parser) -> None:
    parser.add_argument("--exit-with-parent", type=int, nargs="?", const=-1, default=None, metavar="PID",
                        help="stop when this parent process (default: the current parent) is gone")


def stop_event(exit_with_parent: int | None = None, name: str = "zenvio") -> threading.Event:
    """An Event set on SIGINT/SIGTERM and, if asked, when the parent process disappears.

    exit_with_parent: the launcher's pid (> 0), -1 for "the parent now", None for no
    watchdog. A launcher killed with SIGKILL cannot clean up; its children then stop by
    themselves instead of lingering as orphans.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if exit_with_parent is not None:
        # The launcher passes its pid: our parent may already be gone when we get here.
        parent = exit_with_parent if exit_with_parent > 0 else os.getppid()

        def watch() -> None:
            while not stop.wait(0.5):
                if os.getppid() != parent:
                    log.warning("%s: parent process %d gone; stopping", name, parent)
                    stop.set()

        threading.Thread(target=watch, daemon=True, name=f"{name}-parent-watch").start()
    return stop


class EventLog:
    """JSON lines (event, wall time, fields) for a parent process (zenvio fleet) or a test.

    Line-buffered, so what was written survives a SIGKILL of the writer. ``path=None``
    makes every call a no-op.
    """

    def __init__(self, path):
        self._fh = open(path, "a", buffering=1, encoding="utf-8") if path else None
        self._lock = threading.Lock()

    def emit(self, event: str, **fields) -> None:
        if self._fh is None:
            return
        with self._lock:
            self._fh.write(json.dumps({"event": event, "wall": time.time(), **fields}) + "\n")

    def close(self) -> None:
        with self._lock:
            if self._fh:
                self._fh.close()
                self._fh = None


class RejectLog:
    """Refused payloads counted per (sender key, reason); the first of each is logged."""

    def __init__(self, logger: logging.Logger | None = None, who: str = "zenvio"):
        self.counts: dict[str, int] = defaultdict(int)
        self._log = logger or log
        self._who = who
        self._lock = threading.Lock()

    def refuse(self, key: str, err: Exception) -> None:
        reason = getattr(err, "reason", type(err).__name__)
        tag = f"{key}|{reason}"
        with self._lock:
            self.counts[tag] += 1
            first = self.counts[tag] == 1
        if first:
            self._log.warning("%s refused payload on %s (%s): %s; further ones are only counted",
                              self._who, key, reason, err)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())
