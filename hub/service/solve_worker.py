"""The hub's solve process: the CM refinement runs in one spawned worker process, so a
solve never holds the serving process's interpreter lock (ingest and history queries keep
their latency while it runs, bench/results/hub_merged_map.md) and its memory is its own.

The worker starts at the first refinement and lives as long as the hub; a worker that dies
(killed, out of memory) is replaced at the next one, and that refinement reports why.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import psutil

log = logging.getLogger(__name__)


def _worker_init() -> None:
    # a stop signal to the hub's process group is the hub's to handle: it runs its last
    # (refined) consolidation in this worker, then shuts it down; a hub that dies closes the
    # worker's pipe and the worker exits with it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # a solve's dense systems are small: one BLAS thread, as every zenvio process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except Exception:  # pragma: no cover - threadpoolctl is a dependency
        pass


def _pid() -> int:
    return os.getpid()


class SolveWorker:
    """run(fn, *args) in the worker process and wait for its result (the caller's thread
    waits; the process's other threads run on)."""

    def __init__(self):
        self._pool: ProcessPoolExecutor | None = None
        self._pid: int | None = None

    def _start(self) -> None:
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=_worker_init)
        self._pid = self._pool.submit(_pid).result(timeout=120)

    def run(self, fn, *args, **kwargs):
        """fn(*args, **kwargs) in the worker. Raises RuntimeError if the worker died (it is
        replaced at the next call)."""
        if self._pool is None:
            self._start()
        try:
            return self._pool.submit(fn, *args, **kwargs).result()
        except BrokenProcessPool as exc:
            log.warning("hub: the solve process died (%s); a new one starts at the next refinement", exc)
            self._pool = None
            self._pid = None
            raise RuntimeError("solve process died") from exc

    def rss_bytes(self) -> int:
        """The worker's resident memory (0 when it is not running)."""
        if self._pid is None:
            return 0
        try:
            return int(psutil.Process(self._pid).memory_info().rss)
        except psutil.Error:
            return 0

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._pid = None
