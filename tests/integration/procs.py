"""Helpers for tests that drive real zenvio processes: waiting, stopping, reading events."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path


def wait_for(pred, timeout: float = 20.0, what: str = "condition", poll_s: float = 0.02):
    """Poll ``pred`` until it returns something truthy (returned), else AssertionError."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out waiting for {what}")


def stop_process_groups(procs, grace_s: float = 15.0) -> None:
    """SIGTERM every process group still running, then SIGKILL what outlives ``grace_s``."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def read_events(path: Path) -> list[dict]:
    """The JSON-lines events a process wrote (zenvio.lifecycle.EventLog); a line cut by a
    SIGKILL is skipped."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out
