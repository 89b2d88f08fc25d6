"""Process lifecycle shared by the long-running zenvio processes (agent, hub, record)."""
from __future__ import annotations

import logging
import os
import signal
import threading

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
