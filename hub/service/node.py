"""The hub as a Zenoh process: durable history, history queries, recovery, consolidation.

Zenoh wiring, agent identities and status only; each job lives in its own module, with its
own thread (the Zenoh callbacks only enqueue, ARCHITECTURE.md "Zenoh"):

* ingest (zenvio.hub.service.ingest): agents' keyframes, windows and infos, decoded and
  stored in SQLite (zenvio.hub.service.store) and the in-memory keyframe index;
* queries (zenvio.hub.service.history_queries): ``zv/<fleet>/hub/history`` answered from
  the query thread's own store connection;
* recovery (zenvio.hub.service.recovery): what the store misses, refetched from the agents;
* consolidation (zenvio.hub.service.merge_trigger): periodic merges of the stored history,
  published as MergeResult;
* status: ``<data_dir>/status.json`` every ``status_interval_s``, and the memory budget
  enforced (zenvio.hub.service.memory).
"""
from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import cv2
import faiss
import zenoh
from threadpoolctl import threadpool_limits

from zenvio.hub.service import memory
from zenvio.hub.service.consolidate import places_keyframe
from zenvio.hub.service.history_queries import QueryServer
from zenvio.hub.service.ingest import KEYFRAME_HISTORY_CAPABILITY, Ingest
from zenvio.hub.service.merge_trigger import MergeTrigger
from zenvio.hub.service.options import HubOptions
from zenvio.hub.service.recovery import Recovery
from zenvio.hub.service.store import HistoryStore, StoreError, id_runs, write_file_atomic
from zenvio.lifecycle import EventLog, RejectLog
from zenvio.places import KeyframeDatabase
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.codec import ProtocolError
from zenvio.protocol.traffic import BandwidthMeter, encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config

log = logging.getLogger(__name__)

NAME_BASE = 1_000_000  # store numbers of agents whose wire id is not a plain integer


def _single_threaded_libraries() -> None:
    """OpenCV, faiss and BLAS on one thread each: a consolidation must leave the other
    cores to serving (and to the agents on the same machine)."""
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    threadpool_limits(1)


class HubNode:
    """The hub service. Use as a context manager (the session and the store are closed).

    The parts every job shares: ``options``, ``store`` (the ingest thread's connection),
    ``kfdb`` (the keyframe index), ``events``, ``meter``, ``rejects``, the agents' ids and
    AgentInfos; the jobs: ``ingest``, ``queries``, ``recovery``, ``merges``, ``memory``.
    """

    def __init__(self, options: HubOptions, zenoh_options: ZenohOptions, events: EventLog | None = None,
                 live=None):
        self.options = options
        # a live view (zenvio.protocol.foxglove_live.FoxgloveView or None): every merge published
        # is logged to it (root -> agent frames, a log line); it never blocks a merge
        self.live = live
        self.recorder = None  # zenvio.protocol.traffic.TrafficWriter (`zenvio hub --record`): every merge published
        self.zenoh_options = zenoh_options
        self.events = events or EventLog(None)
        self.meter = BandwidthMeter()
        self.rejects = RejectLog(log, "hub")
        Path(options.data_dir).mkdir(parents=True, exist_ok=True)
        # integrity-checked: a corrupt file is moved aside and a fresh one started (the
        # recovery refills it from the agents on their join)
        self.store = HistoryStore.open_checked(options.db_path, options.store_options())
        self.store.on_conflict = self._on_conflict
        self.places_options = options.places
        self.kfdb = KeyframeDatabase(self.places_options)
        self.stopping = threading.Event()
        self.session = None
        self._lock = threading.RLock()  # ids and infos below
        self._names: dict[int, str] = {}
        self._nums: dict[str, int] = {}
        self._infos: dict[str, messages.AgentInfo] = {}
        self._decls: list = []
        self._threads: list[threading.Thread] = []
        self._merge_pub = None
        self._t_start = time.monotonic()
        self._status_warned_t = -1e18
        self.status_after_close: dict | None = None  # the status once close() is done (its last merge)
        self._load_names()
        self.ingest = Ingest(self)
        self.queries = QueryServer(self)
        self.recovery = Recovery(self)
        self.merges = MergeTrigger(self)
        self.memory = memory.MemoryGovernor(self)

    # ------------------------------------------------------------------ ids and infos
    def _load_names(self) -> None:
        for k, v in self.store.meta_items("agent_num/").items():
            name, num = k[len("agent_num/"):], int(v)
            self._names[num], self._nums[name] = name, num
        for k, v in self.store.meta_items("agent_info/").items():
            try:
                self._infos[k[len("agent_info/"):]] = codec.decode("AgentInfo", bytes.fromhex(v))
            except (ProtocolError, ValueError) as exc:
                self.rejects.refuse(k, exc)

    def agent_num(self, name: str) -> int:
        """The store's integer id of a wire agent id (the integer itself if it is one)."""
        with self._lock:
            if name in self._nums:
                return self._nums[name]
            if name.isdigit() and str(int(name)) == name and int(name) < NAME_BASE:
                num = int(name)
            else:
                num = NAME_BASE + sum(1 for n in self._nums.values() if n >= NAME_BASE)
                self.store.set_meta(f"agent_num/{name}", str(num))
            self._nums[name], self._names[num] = num, name
            return num

    def known_num(self, name: str) -> int | None:
        """The store's integer id of a wire agent id, without creating one (read-only
        queries): None for a name never stored."""
        with self._lock:
            if name in self._nums:
                return self._nums[name]
        if name.isdigit() and str(int(name)) == name and int(name) < NAME_BASE:
            return int(name)
        return None

    def _on_conflict(self, kind: str, num: int, epoch: int, record_id: int) -> None:
        """A differing record for a held identity was kept aside: ask the agent itself."""
        self.recovery.request(self.agent_name(num))

    def agent_name(self, num: int) -> str:
        with self._lock:
            return self._names.get(int(num), str(int(num)))

    def info(self, name: str) -> messages.AgentInfo | None:
        with self._lock:
            return self._infos.get(name)

    def set_info(self, name: str, info: messages.AgentInfo, payload: bytes) -> messages.AgentInfo | None:
        """Keep an agent's AgentInfo (durably: a late joiner needs it); returns the previous one."""
        self.store.set_meta(f"agent_info/{name}", payload.hex())
        with self._lock:
            old = self._infos.get(name)
            self._infos[name] = info
        return old

    def keyframe_history_supported(self, name: str) -> bool | None:
        """Whether agent ``name`` answers keyframe history queries (its AgentInfo
        capabilities); None while no AgentInfo has arrived."""
        info = self.info(name)
        return None if info is None else KEYFRAME_HISTORY_CAPABILITY in info.capabilities

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def start(self) -> None:
        o = self.options
        _single_threaded_libraries()
        self._load_keyframe_index()
        for num in self.store.agents():
            self.agent_name(num)
        if self.store.agents():
            self.merges.mark_dirty()
        self.session = zenoh.open(build_config(self.zenoh_options))
        s = self.session
        remote = zenoh.Locality.REMOTE
        on_sample = lambda sample: self.ingest.enqueue(str(sample.key_expr), sample.payload.to_bytes())
        for topic in ("keyframe", "window", "info"):
            self._decls.append(s.declare_subscriber(keys.all_agents_key(o.fleet, topic), on_sample,
                                                    allowed_origin=remote))
        self._decls.append(s.declare_queryable(keys.hub_key(o.fleet, "history"), self.queries.enqueue, complete=True))
        self._merge_pub = s.declare_publisher(keys.hub_key(o.fleet, "merge"), encoding=encoding_for("MergeResult"))
        on_alive = lambda sample: self.recovery.membership(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        self._decls.append(s.liveliness().declare_subscriber(keys.alive_all_key(o.fleet), on_alive, history=True))
        for name, target in (("ingest", self.ingest.loop), ("query", self.queries.loop),
                             ("recovery", self.recovery.loop), ("consolidation", self.merges.loop),
                             ("status", self._status_loop)):
            t = threading.Thread(target=target, name=f"zenvio-hub-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._token = s.liveliness().declare_token(keys.alive_key(o.fleet, "hub", o.hub_id))
        counts = self.store.counts()
        check = self.store.startup_check or {}
        if check.get("moved_to"):
            self.events.emit("store_replaced", moved_to=check["moved_to"], check=check.get("mode"),
                             problem=check.get("result"))
        self.events.emit("ready", id=o.hub_id, stored_windows=sum(counts["window"].values()),
                         stored_keyframes=sum(counts["keyframe"].values()), merge_seq=self.merges.seq)
        log.info("hub %s ready: %s windows, %s keyframes stored in %s", o.hub_id, sum(counts["window"].values()),
                 sum(counts["keyframe"].values()), o.db_path)

    def close(self) -> None:
        self.stopping.set()
        self.merges.wake()
        self.ingest.queue.put(None)
        self.queries.queue.put(None)
        self.recovery.queue.put(None)
        for t in self._threads:
            t.join(timeout=10.0)
        if self.options.final_consolidation and self.merges.final_due() and self.session is not None:
            # what arrived since the last run is merged once more before leaving (a clean
            # stop), refined when refining has been quick: the last word is the best one
            try:
                self.merges.consolidate_once(self.store, final=True)
            except Exception as exc:
                log.warning("hub: final consolidation failed: %s", exc)
        self.merges.worker.close()
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None
        self.write_status()
        self.status_after_close = self.status()
        self.store.close()
        self.events.emit("closed", id=self.options.hub_id)

    def _load_keyframe_index(self) -> None:
        """Refill the in-memory keyframe index from the store (newest first, up to its size)."""
        limit = self.places_options.max_keyframes or None
        n = 0
        for num in self.store.agents():
            spans = self.store.spans("keyframe", num)
            ids = [r for r, _, _ in sorted(spans, key=lambda s: s[1])][-limit:] if limit else [r for r, _, _ in spans]
            for rec in self.store.query("keyframe", num, record_ids=ids):
                try:
                    self.kfdb.add(places_keyframe(codec.decode("Keyframe", rec.payload), num))
                    n += 1
                except (ProtocolError, ValueError) as exc:
                    self.rejects.refuse(f"store/keyframe/{num}/{rec.record_id}", exc)
        if n:
            log.info("hub: %d stored keyframes indexed", n)

    def publish_merge(self, data: bytes) -> None:
        """An encoded MergeResult onto ``zv/<fleet>/hub/merge`` (nothing when offline)."""
        if self._merge_pub is not None:
            self._merge_pub.put(data)
            self.meter.sent("MergeResult", len(data))
        if self.recorder is not None:  # raw + its Foxglove views (root -> agent transforms)
            self.recorder.write(keys.hub_key(self.options.fleet, "merge"), data)
        if self.live is not None:
            try:
                self.live.log_merge(codec.decode("MergeResult", data))
            except Exception as exc:  # the view is informative only
                log.warning("hub: live view: merge not logged: %s", exc)

    def forget_old_query_latencies(self) -> None:
        self.queries.forget_old_latencies()

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        health = self.store.health()
        try:
            counts = self.store.counts()
            conflicts = self.store.conflict_counts()
        except StoreError as exc:  # a corrupt store: say so, report what is known
            counts, conflicts = {"window": {}, "keyframe": {}}, {}
            health["store_last_error"] = str(exc)
        with self._lock:
            infos = dict(self._infos)
        st = {
            "hub_id": self.options.hub_id, "fleet": self.options.fleet,
            "uptime_s": time.monotonic() - self._t_start,
            "stored": {k: {self.agent_name(a): n for a, n in v.items()} for k, v in counts.items()},
            "window_id_runs": {},
            **self.ingest.counts(), **self.recovery.counts(),
            "keyframe_recovery": {n: ("supported" if KEYFRAME_HISTORY_CAPABILITY in i.capabilities
                                      else "unsupported") for n, i in infos.items()},
            **self.queries.counts(), **self.merges.counts(),
            "rejected_total": self.rejects.total,
            "keyframes_indexed": len(self.kfdb),
            "rss_bytes": memory.rss_bytes(),
            "memory_budget_bytes": int(self.options.memory_budget_mb * 1e6),
        }
        # the store's health ("ok" | "full" | "corrupt") and the records kept aside per agent
        # (ingest's own "conflicts" count stays as "ingest_conflicts")
        st["ingest_conflicts"] = st.pop("conflicts", {})
        st.update(health)
        st["store_refused_full"] = {self.agent_name(a): n for a, n in health["store_refused_full"].items()}
        st["conflicts"] = {self.agent_name(a): c for a, c in conflicts.items()}
        st["conflicts_total"] = sum(c["kept"] for c in conflicts.values())
        st["memory"] = self.memory.status(st["rss_bytes"])
        st["keyframe_id_runs"] = {}
        st["epochs"] = {}
        try:
            for num in counts["window"]:
                name = self.agent_name(num)
                st["window_id_runs"][name] = id_runs(self.store.ids("window", num))
                st["epochs"][name] = {str(e): n for e, n in sorted(self.store.epochs("window", num).items())}
            for num in counts["keyframe"]:
                st["keyframe_id_runs"][self.agent_name(num)] = id_runs(self.store.ids("keyframe", num))
        except StoreError as exc:
            st["store"], st["store_last_error"] = self.store.state, str(exc)
        return st

    def write_status(self) -> None:
        try:
            write_file_atomic(Path(self.options.data_dir) / "status.json", json.dumps(self.status(), indent=1))
        except Exception as exc:  # status is informative only (a full disk: no .tmp left behind)
            now = time.monotonic()
            if now - self._status_warned_t >= 30.0:
                self._status_warned_t = now
                log.warning("hub: status not written: %s", exc)

    def _status_loop(self) -> None:
        warned = False
        while not self.stopping.wait(self.options.status_interval_s):
            try:
                self.memory.enforce()
            except Exception as exc:  # shedding is best effort; serving goes on
                log.warning("hub: memory budget enforcement failed: %s", exc)
            if self.store.probe():  # space is back: refetch what could not be stored
                self.events.emit("store_writable")
                for name in sorted(self.recovery.alive):
                    self.recovery.request(name)
            self.write_status()
            rss, budget = memory.rss_bytes(), self.options.memory_budget_mb * 1e6
            if rss > budget and not warned:
                warned = True
                log.warning("hub: RSS %.0f MB above the memory budget %.0f MB%s", rss / 1e6, budget / 1e6,
                            "" if self.options.memory_enforce else " (memory_enforce off)")
