"""Process lifecycle shared by the long-running zenvio processes (agent, hub, record)."""
from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections import defaultdict

log = logging.getLogger(__name__)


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
