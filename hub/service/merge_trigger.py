"""When and on what the hub consolidates: the trigger, the snapshot, the publication.

Every ``consolidation_period_s``, or after ``consolidation_windows`` new windows, the
consolidation thread reads a snapshot of the newest stored history through its own store
connection (bounded per agent so that it fits the memory budget), merges it
(zenvio.hub.service.consolidate: 4-dof initialization + spanning tree; then, at most every
``refine_period_s`` and when the budget has room, the CM refinement), and publishes the
MergeResult on ``zv/<fleet>/hub/merge`` (``iterations`` > 0 when refined), with a summary in
``<data_dir>/merge_latest.json``. Serving never waits on it. A failed run (a corrupt or
full store) is retried after MERGE_RETRY_S, doubling up to MERGE_RETRY_MAX_S.
"""
from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from zenvio.hub.service import memory
from zenvio.hub.service.cm_refine import Refinement, refine
from zenvio.hub.service.consolidate import AgentHistory, consolidate, merge_result
from zenvio.hub.service.solve_worker import SolveWorker
from zenvio.hub.service.store import HistoryStore, StoreError, write_file_atomic
from zenvio.hub.solver.map_files import write_merge_outputs
from zenvio.protocol import codec, messages

log = logging.getLogger(__name__)

SNAPSHOT_BUDGET_SHARE = 0.25  # of the memory budget, for one consolidation's snapshot
SNAPSHOT_EXPANSION = 3.0  # decoded / stored bytes (dense covariances, float64 arrays)
REFINE_FINAL_MAX_S = 15.0  # the stop's last consolidation refines only if the last ones took less (fleet grace: 30 s)
MERGE_RETRY_S = 1.0  # a failed consolidation is retried after this, doubling per failure in a row
MERGE_RETRY_MAX_S = 60.0


def _json_stats(stats: dict) -> dict:
    """A refinement's stats for merge_latest.json: floats, and the reason as text."""
    return {k: (v if isinstance(v, str) else float(v)) for k, v in stats.items()}


class MergeTrigger:
    """The consolidation thread's schedule and work, and what the last merge was."""

    def __init__(self, node):
        self._node = node
        o = node.options
        self._cv = threading.Condition()
        self._new_windows = 0
        self.dirty = False
        self.running = threading.Event()
        self.seq = int(node.store.get_meta("merge_seq", "0"))
        self.merges = 0
        self.errors = 0
        self.errors_in_row = 0
        self.last_error: str | None = None
        self.last: dict | None = None
        self.snapshot_limit = (o.consolidation_max_windows, o.consolidation_max_keyframes)
        self._warned_calibration: set[str] = set()
        self._last_refine_t: float | None = None
        # the latest merged map (zenvio.hub.solver.merged_map.MergedMap) and what it was solved
        # from: served by the history queryable (kind=map), written to <data_dir>/merged_map/
        self.merged = None
        self.merged_seq = 0
        self._warm: tuple[str, dict] | None = None  # (root, {agent: (yaw, t)}) of the last refinement
        self.worker = SolveWorker()  # the CM refinement's process (started at the first one)
        self._last_msg: messages.MergeResult | None = None
        self._last_refine_s = float("inf")  # of the last successful refinement
        self._last_consolidation_s = 0.0

    # ------------------------------------------------------------------ what ingest tells it
    def window_stored(self) -> None:
        """A new window is in the store: consolidate once enough have come."""
        with self._cv:
            self._new_windows += 1
            self.dirty = True
            n = self._node.options.consolidation_windows
            if n and self._new_windows >= n:
                self._cv.notify_all()

    def mark_dirty(self) -> None:
        with self._cv:
            self.dirty = True

    def wake(self) -> None:
        with self._cv:
            self._cv.notify_all()

    # ------------------------------------------------------------------ the thread
    def loop(self) -> None:
        node = self._node
        o = node.options
        reader = HistoryStore(o.db_path, o.store_options())
        try:
            while not node.stopping.is_set():
                retry = self.errors_in_row > 0
                wait = min(MERGE_RETRY_MAX_S, MERGE_RETRY_S * 2 ** (self.errors_in_row - 1)) if retry \
                    else o.consolidation_period_s
                deadline = time.monotonic() + wait
                with self._cv:
                    while not node.stopping.is_set():
                        left = deadline - time.monotonic()
                        by_count = not retry and o.consolidation_windows and \
                            self._new_windows >= o.consolidation_windows
                        if by_count or left <= 0:
                            break
                        self._cv.wait(left)
                    if node.stopping.is_set():
                        return
                    if not self.dirty:
                        continue
                    self.dirty = False
                    self._new_windows = 0
                try:
                    self.consolidate_once(reader)
                    self.errors_in_row = 0
                except Exception as exc:
                    with self._cv:
                        self.errors += 1
                        self.errors_in_row += 1
                        self.dirty = True  # retried (backoff) rather than waiting for new windows
                        self.last_error = f"{exc.reason}" if isinstance(exc, StoreError) else type(exc).__name__
                    if self.errors_in_row == 1 or self.errors_in_row % 10 == 0:
                        if isinstance(exc, StoreError):
                            log.warning("hub: consolidation failed (%s), %d in a row; retrying with backoff",
                                        exc, self.errors_in_row)
                        else:
                            log.exception("hub: consolidation failed (%d in a row; retrying with backoff): %s",
                                          self.errors_in_row, exc)
                    node.events.emit("merge_error", error=self.last_error, in_row=self.errors_in_row)
        finally:
            reader.close()

    # ------------------------------------------------------------------ the snapshot
    def snapshot_limits(self, reader: HistoryStore, n_agents: int, rss_bytes: int | None = None) -> tuple[int, int]:
        """(windows, keyframes) per agent a consolidation may hold: the configured caps,
        lowered so that the decoded snapshot (about SNAPSHOT_EXPANSION x the stored
        bytes) stays within SNAPSHOT_BUDGET_SHARE of the memory budget and within half
        of what the budget has left above the current RSS, times the memory governor's
        ``snapshot_scale``."""
        o = self._node.options
        total = o.memory_budget_mb * 1e6
        rss = memory.rss_bytes() if rss_bytes is None else rss_bytes
        share = min(total * SNAPSHOT_BUDGET_SHARE, 0.5 * max(0.0, total - rss))
        budget = share * self._node.memory.snapshot_scale / max(1, n_agents)
        limits = []
        for kind, cap in (("window", o.consolidation_max_windows), ("keyframe", o.consolidation_max_keyframes)):
            size = reader.mean_payload_bytes(kind) * SNAPSHOT_EXPANSION
            # half of each agent's share for windows, half for keyframes
            limits.append(int(max(1, min(cap, 0.5 * budget // size))) if size > 0 else cap)
        return limits[0], limits[1]

    def snapshot(self, reader: HistoryStore) -> list[AgentHistory]:
        """The newest stored windows and keyframes of every agent (bounded per agent), of its
        newest session epoch only: a restarted agent estimates in a new frame, so its earlier
        runs stay stored and queryable but are not merged into the current one."""
        node = self._node
        out = []
        nums = reader.agents()
        max_w, max_k = self.snapshot_limits(reader, len(nums))
        self.snapshot_limit = (max_w, max_k)
        for num in nums:
            name = node.agent_name(num)
            epoch = reader.latest_epoch("window", num)

            def newest(kind: str, n: int) -> list[int]:
                spans = sorted(reader.spans(kind, num, epoch), key=lambda s: s[1])
                return [r for r, _, _ in spans][-n:]

            windows = [codec.decode("HistoryWindow", r.payload)
                       for r in reader.query("window", num, record_ids=newest("window", max_w), epoch=epoch)]
            kfs = [codec.decode("Keyframe", r.payload)
                   for r in reader.query("keyframe", num, record_ids=newest("keyframe", max_k), epoch=epoch)]
            info = node.info(name)
            h = AgentHistory(name, num, windows, kfs)
            if info is not None and info.calibration is not None:
                h.R_CtoI = np.asarray(info.calibration.R_CtoI, float)
                h.p_CinI = np.asarray(info.calibration.p_CinI, float)
                h.calibration = info.calibration
            elif name not in self._warned_calibration:
                # without its camera-IMU extrinsics the agent's features triangulate wrongly
                # (and are gated out): it will not merge until its AgentInfo arrives.
                self._warned_calibration.add(name)
                log.warning("hub: no AgentInfo (calibration) from agent %s yet: identity extrinsics assumed", name)
            out.append(h)
        return out

    # ------------------------------------------------------------------ refinement
    def refine_due(self, final: bool) -> bool:
        o = self._node.options
        if o.refine_period_s <= 0:
            return False
        if final:  # the stop waits on it: when none ran yet, or the last consolidation and refinement were quick
            return (self._last_refine_t is None
                    or self._last_refine_s + self._last_consolidation_s < REFINE_FINAL_MAX_S)
        return self._last_refine_t is None or time.monotonic() - self._last_refine_t >= o.refine_period_s

    def _refine_inplace(self, agents: list, result) -> dict:
        """CM refinement of ``result`` (its transforms replaced, the 4-dof ones kept in
        ``result.initialization``, the session anchors in ``result.anchors``) within the
        memory budget: exact CM, or a sparsified one when that does not fit
        (zenvio.hub.service.cm_refine); it starts from the previous refinement's transforms
        when the root is the same. Returns the stats (``reason`` when it did not run)."""
        budget = self._node.options.memory_budget_mb * 1e6
        # the budget covers the hub and its solve process: what both leave, less a 10 % margin
        limit = 0.9 * max(0.0, budget - memory.rss_bytes() - self.worker.rss_bytes())
        t0 = time.perf_counter()
        warm = self._warm[1] if self._warm is not None and self._warm[0] == result.root else None
        kw = dict(memory_limit_bytes=limit, warm=warm,
                  roll_pitch_sigma=self._node.options.consolidation.roll_pitch_sigma_rad)
        try:  # in the solve process (zenvio.hub.service.solve_worker): serving keeps its latency
            ref = self.worker.run(refine, agents, result, self._node.options.refine, **kw)
        except RuntimeError as exc:
            ref = Refinement(None, {"reason": str(exc)})
        st = ref.stats
        st["worker_rss_bytes"] = float(self.worker.rss_bytes())
        if ref.transforms is not None:
            # the period counts from the last refinement that ran; one that could not run
            # (too few windows or constraints yet) is tried again at the next consolidation
            self._last_refine_t = time.monotonic()
            self._last_refine_s = time.perf_counter() - t0
            result.initialization = result.transforms
            result.transforms = ref.transforms
            epochs = {a.agent_id: int(getattr(a.windows[-1], "epoch", 0) or 0) if a.windows else 0 for a in agents}
            result.anchors = [messages.SessionAnchor(aid, t, q, p, c, epochs.get(aid, 0))
                              for aid, (t, q, p, c) in sorted(ref.anchors.items())]
            result.stats.update(level_refined=1.0, refine_iterations=st["iterations"],
                                refine_constraints=st["constraints"], refine_s=st["refine_s"],
                                refine_max_shift_m=st["max_shift_m"], refine_grid_m=st["grid_m"],
                                refine_warm_started_agents=st["warm_started_agents"])
            self._warm = (result.root, ref.solution)
            self.merged = ref.merged
        elif st.get("reason") != "one_agent":
            log.info("hub: no CM refinement: %s", st.get("reason"))
        return st

    def _write_merged_map(self, summary: dict) -> None:
        """<data_dir>/merged_map/ (zenvio.hub.solver.map_files, as `zenvio merge --out`): written
        to merged_map.tmp/ and swapped in, so a reader never sees two merges mixed."""
        base = Path(self._node.options.data_dir)
        tmp, final, old = base / "merged_map.tmp", base / "merged_map", base / "merged_map.old"
        for d in (tmp, old):
            if d.exists():
                shutil.rmtree(d)
        write_merge_outputs(tmp, [self.merged], summary)
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        if old.exists():
            shutil.rmtree(old)

    def final_due(self) -> bool:
        """Whether the stop should consolidate once more: new data, or an unrefined last merge."""
        last = self.last
        unrefined = last is not None and last.get("level") != "cm" and len(last.get("transforms", {})) > 1 \
            and self.refine_due(final=True)
        return self.dirty or unrefined

    def _publish(self, result, refine_stats: dict, t0: float) -> messages.MergeResult:
        """Publish one merge (MergeResult, merge_latest.json, the merged map's folder when it
        is refined) under the next seq."""
        node = self._node
        o = node.options
        self.seq += 1
        msg = merge_result(result, o.hub_id, self.seq, time.time())
        refined = result.initialization is not None
        if self.merged is not None and refined:
            self.merged_seq = self.seq
        msg.stats["wall_s"] = time.perf_counter() - t0
        msg.stats["snapshot_windows_per_agent"] = float(self.snapshot_limit[0])
        msg.stats["snapshot_keyframes_per_agent"] = float(self.snapshot_limit[1])
        node.publish_merge(codec.encode(msg))
        try:
            node.store.set_meta("merge_seq", str(self.seq))
        except StoreError:  # a full store: the published merge stands; the number is kept in memory
            pass
        summary = {"seq": self.seq, "root": result.root, "components": result.components,
                   "common_features": result.common_features, "pairs": result.pairs,
                   "transforms": {a: {"q_AtoRoot": q.tolist(), "p_AinRoot": p.tolist(),
                                      "covariance_diag": np.diag(c).tolist()}
                                  for a, (q, p, c) in result.transforms.items()},
                   "stats": msg.stats, "level": "cm" if refined else "initialization",
                   "refine": _json_stats(refine_stats)}
        if refined:
            summary["initialization"] = {a: {"q_AtoRoot": q.tolist(), "p_AinRoot": p.tolist()}
                                         for a, (q, p, c) in result.initialization.items()}
        if result.anchors:
            summary["anchors"] = {a.agent_id: {"t": a.t, "epoch": a.epoch, "q_AtoSession": a.q_AtoSession.tolist(),
                                               "p_AinSession": a.p_AinSession.tolist(),
                                               "covariance_diag": np.diag(a.covariance).tolist()}
                                  for a in result.anchors}
        try:
            write_file_atomic(Path(o.data_dir) / "merge_latest.json", json.dumps(summary, indent=1, default=float))
            if self.merged is not None and self.merged_seq == self.seq:
                self._write_merged_map({"seq": self.seq, "hub": o.hub_id, "stats": msg.stats})
        except OSError as exc:  # a full disk: the merge was published; its files wait
            log.warning("hub: merge_latest.json / merged_map not written: %s", exc)
        with self._cv:
            self.merges += 1
            self.last = summary
        node.events.emit("merge", seq=self.seq, root=result.root, merged=sorted(result.transforms),
                         components=result.components, common_features=result.common_features,
                         run_s=msg.stats.get("run_s"), wall_s=msg.stats["wall_s"], level=summary["level"],
                         refine_iterations=msg.iterations)
        self._last_msg = msg
        return msg

    # ------------------------------------------------------------------ one run
    def consolidate_once(self, reader: HistoryStore | None = None, final: bool = False) -> messages.MergeResult:
        """One consolidation run: snapshot, merge, publish MergeResult; when a refinement is due,
        the 4-dof merge is published first and the CM-refined one after it (the next seq).
        Returns the last MergeResult published."""
        node = self._node
        o = node.options
        self.running.set()
        with self._cv:
            self.dirty = False  # this run covers everything stored before its snapshot
            self._new_windows = 0
        try:
            t0 = time.perf_counter()
            agents = self.snapshot(reader or node.store)
            node.events.emit("merge_started", seq=self.seq + 1, agents=[a.agent_id for a in agents],
                             windows=sum(len(a.windows) for a in agents))
            if o.consolidation_stall_s > 0:  # artificial stall (tests): serving must not notice
                node.stopping.wait(o.consolidation_stall_s)
            rng = np.random.default_rng([o.seed, self.seq + 1])
            result = consolidate(agents, rng, o.consolidation, node.places_options)
            self._last_consolidation_s = time.perf_counter() - t0
            due = len(result.transforms) > 1 and self.refine_due(final)
            if due:  # the 4-dof merge goes out at once; the refined one follows when its solve is done
                self._publish(result, {"reason": "refining"}, t0)
                node.events.emit("refine_started", seq=self.seq + 1, agents=sorted(result.transforms))
            refine_stats = self._refine_inplace(agents, result) if due else {"reason": "not_due"}
            if due and result.initialization is None:  # it did not run: the 4-dof merge stands, saying why
                with self._cv:
                    self.last = dict(self.last, refine=_json_stats(refine_stats))
                try:
                    write_file_atomic(Path(o.data_dir) / "merge_latest.json",
                                      json.dumps(self.last, indent=1, default=float))
                except OSError as exc:
                    log.warning("hub: merge_latest.json not written: %s", exc)
                return self._last_msg
            msg = self._publish(result, refine_stats, t0)
            return msg
        finally:
            self.running.clear()

    def counts(self) -> dict:
        with self._cv:
            return {"merges": self.merges, "merge_seq": self.seq, "merge_errors": self.errors,
                    "merge_errors_in_row": self.errors_in_row, "merge_last_error": self.last_error,
                    "merge_running": self.running.is_set()}
