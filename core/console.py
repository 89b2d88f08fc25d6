"""What a command shows a person while it works: progress bars (tqdm) and step lines.

Library functions take a ``progress(k, n)`` callback (k of n done; n = 0 when the total is
unknown, as for a live sensor stream) and a few take ``show(message)`` for the steps of a
long job; they never print. A command builds those callbacks here:

- ``progress_bar(label, quiet)``: a tqdm bar. On a terminal it is redrawn in place at most
  every ``TTY_INTERVAL_S``; off a terminal (a log file, a pipe, a fleet's child) it writes a
  plain line every ``LOG_INTERVAL_S``, at each quarter of the run and at the end, so a log is
  never flooded with carriage returns. ``status=`` adds a suffix computed only when a line is
  drawn (``zenvio agent``'s status: rate, peers, merge, uplink).
- ``step_printer(label, quiet)``: ``[label    12.3 s] message`` lines through ``tqdm.write``
  (which never tears a bar being drawn).

``quiet`` (``-q``, zenvio.lifecycle) turns both into no-ops. tqdm is imported on first use:
the ground floor costs a command nothing it does not show.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable

TTY_INTERVAL_S = 0.5  # a terminal line is redrawn at most at 2 Hz
LOG_INTERVAL_S = 5.0  # off a terminal: a line every 5 s (and each quarter, and the last)


def _stderr():
    return sys.stderr  # looked up at call time (redirections, pytest's capture)


def is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or unusual stream
        return False


class _Lines:
    """A stream for tqdm off a terminal: every redraw becomes its own line."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> None:
        for part in text.replace("\r", "\n").split("\n"):
            part = part.rstrip()
            if part:
                self._stream.write(part + "\n")

    def flush(self) -> None:
        self._stream.flush()


class Progress:
    """``progress(k, n)`` drawn by a tqdm bar (see the module docstring); ``close()`` ends it
    (called by itself when k reaches n > 0)."""

    def __init__(self, label: str, quiet: bool = False, unit: str = "frame", stream=None,
                 status: Callable[[], str] | None = None, interval_s: float | None = None):
        self.label, self.quiet, self.unit, self.status = label, bool(quiet), unit, status
        self._stream = stream
        self._interval_s = interval_s
        self._bar = None
        self._tty = False
        self._last = -float("inf")
        self._quarter = 0
        self.closed = False

    def _open(self, n: int):
        from tqdm import tqdm  # on first use only (import cost)

        stream = self._stream if self._stream is not None else _stderr()
        self._tty = is_terminal(stream)
        if self._interval_s is None:
            self._interval_s = TTY_INTERVAL_S if self._tty else LOG_INTERVAL_S
        # Redraws are timed here (mininterval 0, miniters 1: tqdm draws when asked).
        return tqdm(total=n or None, desc=self.label, unit=self.unit, file=stream if self._tty else _Lines(stream),
                    mininterval=0.0, miniters=1, dynamic_ncols=self._tty, ascii=not self._tty,
                    # off a terminal the last line is drawn by close() alone (no repeat when tqdm ends),
                    # and no line is written before the first due call
                    leave=self._tty, delay=0.0 if self._tty else 1e-6)

    def __call__(self, k: int, n: int) -> None:
        if self.quiet or self.closed:
            return
        if self._bar is None:
            self._bar = self._open(n)
            self._last = time.monotonic()  # the first line after one interval (or the last one)
        bar = self._bar
        if n and bar.total != n:
            bar.total = n
        final = bool(n) and k >= n
        if final:
            bar.n = k
            self.close()
            return
        now = time.monotonic()
        quarter = int(4 * k / n) if n else 0
        due = now - self._last >= self._interval_s or (not self._tty and quarter > self._quarter)
        if not due:
            bar.n = k  # counted, drawn at the next due call
            return
        self._last, self._quarter = now, quarter
        if self.status is not None:
            bar.set_postfix_str(self.status(), refresh=False)
        bar.update(k - bar.n)

    def close(self, final_status: bool = True) -> None:
        """Draw the last line (with a fresh status) and end the bar."""
        if self._bar is None or self.closed:
            self.closed = True
            return
        self.closed = True
        if final_status and self.status is not None:
            self._bar.set_postfix_str(self.status(), refresh=False)
        self._bar.refresh()
        self._bar.close()


def progress_bar(label: str, quiet: bool = False, unit: str = "frame", stream=None,
                 status: Callable[[], str] | None = None) -> Progress | None:
    """The ``progress(k, n)`` callback of a command (None when quiet: library code then skips it)."""
    return None if quiet else Progress(label, unit=unit, stream=stream, status=status)


def step_printer(label: str, quiet: bool = False, stream=None) -> Callable[[str], None]:
    """``show(message)``: one ``[label  seconds] message`` line per step of a long job."""
    t0 = time.perf_counter()

    def show(message: str) -> None:
        if quiet:
            return
        from tqdm import tqdm

        tqdm.write(f"[{label} {time.perf_counter() - t0:7.1f} s] {message}",
                   file=stream if stream is not None else _stderr())

    return show
