"""The hub's memory budget: measure the RSS, shed memory above the high-water mark, relax below.

Above MEMORY_HIGH_WATER of ``memory_budget_mb`` the hub evicts the oldest keyframes of its
in-memory descriptor index (history stays on disk; the index's cap is lowered so it stays
small), halves the share of history the next consolidations read (``snapshot_scale``: a
coarser merge) and returns freed heap to the OS. Below MEMORY_LOW_WATER the share and the
cap grow back. Every action is an event ``memory`` and a row in the status' ``memory.actions``.
"""
from __future__ import annotations

import ctypes
import gc
import logging
import math
import threading
import time

import psutil

log = logging.getLogger(__name__)

MEMORY_HIGH_WATER = 0.9  # of the budget: above, the hub sheds memory
MEMORY_LOW_WATER = 0.6  # below, the consolidation's share grows back
MIN_INDEX_KEYFRAMES = 50  # the keyframe index never shrinks below this
MIN_SNAPSHOT_SCALE = 1.0 / 64
INDEX_BYTES_PER_PAYLOAD_BYTE = 2.5  # measured: decoded arrays + faiss rows per stored byte


def rss_bytes() -> int:
    """This process's resident set size, bytes."""
    return int(psutil.Process().memory_info().rss)


def release_heap() -> None:
    """Collect garbage and hand freed heap pages back to the OS (glibc malloc_trim):
    without it, memory freed by evictions stays in the process' RSS."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class MemoryGovernor:
    """Keeps one hub's RSS within its budget; ``snapshot_scale`` is what consolidations read."""

    def __init__(self, node):
        self._node = node
        self.snapshot_scale = 1.0  # lowered when shedding: a coarser merge
        self.actions: list[dict] = []
        self.actions_total = 0
        self.peak_rss_bytes = 0
        self._floor_logged = False
        self._lock = threading.Lock()
        self._t_start = time.monotonic()

    @property
    def budget_bytes(self) -> float:
        return self._node.options.memory_budget_mb * 1e6

    def enforce(self, rss: int | None = None) -> dict | None:
        """Keep the RSS within ``memory_budget_mb``: above MEMORY_HIGH_WATER of it, evict
        the oldest keyframes of the in-memory index (enough to bring the RSS to the middle
        of the water marks at the measured bytes per keyframe, at least a quarter, never below
        MIN_INDEX_KEYFRAMES; the cap stays lowered), halve ``snapshot_scale`` (coarser
        consolidations) and release the freed heap. Below MEMORY_LOW_WATER the scale and the
        cap double back towards 1 and the configured cap. Returns the action taken (also in
        ``actions`` and an event ``memory``), or None. rss: the measured RSS (None: measure now)."""
        node = self._node
        o = node.options
        budget = self.budget_bytes
        measured = rss is None
        # the budget is the hub's whole: its own process and its solve process (solve_worker)
        rss = rss_bytes() + node.merges.worker.rss_bytes() if measured else int(rss)
        self.peak_rss_bytes = max(self.peak_rss_bytes, rss)
        if not o.memory_enforce:
            return None
        kfdb = node.kfdb
        if rss <= MEMORY_HIGH_WATER * budget:
            full_cap = node.places_options.max_keyframes
            cap = kfdb.options.max_keyframes
            if rss < MEMORY_LOW_WATER * budget and (self.snapshot_scale < 1.0 or cap < full_cap):
                self.snapshot_scale = min(1.0, 2.0 * self.snapshot_scale)
                cap = min(full_cap, 2 * cap)
                kfdb.options = kfdb.options.replace(max_keyframes=cap)
                return self._action({"action": "relax", "rss_bytes": rss, "index_cap": cap,
                                     "snapshot_scale": self.snapshot_scale})
            return None
        n = len(kfdb)
        if n <= MIN_INDEX_KEYFRAMES and self.snapshot_scale <= MIN_SNAPSHOT_SCALE:
            if not self._floor_logged:  # nothing left to shed: say so once, not every second
                self._floor_logged = True
                log.warning("hub: RSS %.0f MB above %.0f%% of the memory budget %.0f MB with nothing left to shed "
                            "(index at %d keyframes, merge share at its minimum): raise --memory-budget-mb",
                            rss / 1e6, 100 * MEMORY_HIGH_WATER, budget / 1e6, n)
            return None
        per_kf = max(1.0, node.store.mean_payload_bytes("keyframe") * INDEX_BYTES_PER_PAYLOAD_BYTE)
        excess = rss - 0.5 * (MEMORY_LOW_WATER + MEMORY_HIGH_WATER) * budget
        keep = max(MIN_INDEX_KEYFRAMES, min(int(0.75 * n), n - math.ceil(excess / per_kf)))
        evicted = 0
        if keep < n:
            for kf in kfdb.keyframes()[: n - keep]:  # oldest first
                evicted += kfdb.remove(kf.agent_id, kf.frame_id)
        cap = max(MIN_INDEX_KEYFRAMES, min(keep, kfdb.options.max_keyframes or keep))
        kfdb.options = kfdb.options.replace(max_keyframes=cap)
        self.snapshot_scale = max(MIN_SNAPSHOT_SCALE, 0.5 * self.snapshot_scale)
        node.forget_old_query_latencies()
        release_heap()
        after = rss_bytes() if measured else None
        act = {"action": "shed", "rss_bytes": rss, "rss_after_bytes": after, "budget_bytes": int(budget),
               "index_evicted": evicted, "index_cap": cap, "snapshot_scale": self.snapshot_scale}
        log.warning("hub: RSS %.0f MB above %.0f%% of the memory budget %.0f MB: evicted %d keyframes from the "
                    "index (cap %d), merge share x%.3g%s", rss / 1e6, 100 * MEMORY_HIGH_WATER, budget / 1e6,
                    evicted, cap, self.snapshot_scale, f", RSS now {after / 1e6:.0f} MB" if after else "")
        return self._action(act)

    def _action(self, act: dict) -> dict:
        act["t_s"] = time.monotonic() - self._t_start
        with self._lock:
            self.actions.append(act)
            del self.actions[:-50]
            self.actions_total += 1
        self._node.events.emit("memory", **act)
        return act

    def status(self, rss: int | None = None) -> dict:
        node = self._node
        worker = node.merges.worker.rss_bytes()
        rss = rss_bytes() + worker if rss is None else rss
        with self._lock:
            return {"budget_bytes": int(self.budget_bytes), "rss_bytes": rss, "solve_process_rss_bytes": worker,
                    "peak_rss_bytes": max(self.peak_rss_bytes, rss), "enforced": node.options.memory_enforce,
                    "index_keyframes": len(node.kfdb), "index_cap": node.kfdb.options.max_keyframes,
                    "snapshot_scale": self.snapshot_scale, "snapshot_limit": list(node.merges.snapshot_limit),
                    "actions_total": self.actions_total, "actions": list(self.actions[-10:])}
