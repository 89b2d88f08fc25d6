"""Durable history of the fleet: keyframes and non-overlapping windows in SQLite (WAL).

The store keeps each message's encoded bytes (the wire payload, decoded only by whoever
reads it) next to the columns it is queried by. WAL journaling with synchronous=NORMAL
makes every committed row survive a crash of the hub process (SIGKILL included); a power
failure may lose the last commits, which the agents' own history queryables can refill.
"""
from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

SCHEMA_VERSION = 2  # 2: window payloads of wire schema 2 (compact observations)

def id_runs(ids) -> list[list[int]]:
    """Sorted ids as arithmetic runs [[first, last, step], ...] (a lone id: step 1).

    Windows are numbered 0, 1, 2, … and keyframes every few frames, so a long session's ids
    fold into a few runs; the status stays small however long the hub has run."""
    ids = sorted({int(i) for i in ids})
    runs: list[list[int]] = []
    i = 0
    while i < len(ids):
        step = ids[i + 1] - ids[i] if i + 1 < len(ids) else 1
        j = i
        while j + 1 < len(ids) and ids[j + 1] - ids[j] == step:
            j += 1
        runs.append([ids[i], ids[j], step])
        i = j + 1
    return runs


def expand_id_runs(runs) -> list[int]:
    """Inverse of id_runs: the sorted ids."""
    return [i for first, last, step in runs for i in range(first, last + 1, step)]


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS records (
    kind      TEXT    NOT NULL,          -- 'window' | 'keyframe'
    agent_id  INTEGER NOT NULL,
    record_id INTEGER NOT NULL,          -- window id or frame id, unique per agent and kind
    t0_ns     INTEGER NOT NULL,
    t1_ns     INTEGER NOT NULL,
    received_ns INTEGER NOT NULL,
    payload   BLOB    NOT NULL,
    PRIMARY KEY (kind, agent_id, record_id)
);
CREATE INDEX IF NOT EXISTS records_time ON records (kind, agent_id, t0_ns);
"""

KINDS = ("window", "keyframe")


@dataclass(frozen=True)
class StoreOptions:
    """Retention limits; None means unlimited.

    max_records_per_agent: per agent and kind, the oldest (by t0) go first.
    max_age_s: records whose t1 is older than the newest t1 of the same agent by more
    than this are dropped.
    """

    max_records_per_agent: int | None = 100_000
    max_age_s: float | None = None

    def __post_init__(self):
        if self.max_records_per_agent is not None and self.max_records_per_agent < 1:
            raise ValueError(f"store.max_records_per_agent: expected >= 1, got {self.max_records_per_agent}")
        if self.max_age_s is not None and self.max_age_s <= 0:
            raise ValueError(f"store.max_age_s: expected > 0, got {self.max_age_s}")


@dataclass(frozen=True)
class Record:
    kind: str
    agent_id: int
    record_id: int
    t0_ns: int
    t1_ns: int
    payload: bytes


class HistoryStore:
    """Thread-safe SQLite history (one connection behind a lock; WAL lets readers in)."""

    def __init__(self, path: str | Path, options: StoreOptions | None = None):
        self.path = Path(path)
        self.options = options or StoreOptions()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is None:
            self._db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        elif int(row[0]) != SCHEMA_VERSION:
            raise ValueError(f"{self.path}: history schema version {row[0]}, this zenvio reads {SCHEMA_VERSION}")

    def __enter__(self) -> "HistoryStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def put(self, kind: str, agent_id: int, record_id: int, t0_ns: int, t1_ns: int, payload: bytes) -> bool:
        """Store one record durably; False if it was already there (idempotent re-delivery)."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if t1_ns < t0_ns:
            raise ValueError(f"{kind} {agent_id}/{record_id}: t1 {t1_ns} before t0 {t0_ns}")
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO records VALUES (?, ?, ?, ?, ?, ?, ?)",
                (kind, int(agent_id), int(record_id), int(t0_ns), int(t1_ns), time.time_ns(), bytes(payload)),
            )
            inserted = cur.rowcount == 1
            if inserted:
                self._apply_retention(kind, int(agent_id))
        return inserted

    def _apply_retention(self, kind: str, agent_id: int) -> None:
        opts = self.options
        if opts.max_records_per_agent is not None:
            self._db.execute(
                "DELETE FROM records WHERE kind=? AND agent_id=? AND record_id NOT IN ("
                " SELECT record_id FROM records WHERE kind=? AND agent_id=? ORDER BY t0_ns DESC LIMIT ?)",
                (kind, agent_id, kind, agent_id, opts.max_records_per_agent),
            )
        if opts.max_age_s is not None:
            newest = self._db.execute(
                "SELECT MAX(t1_ns) FROM records WHERE kind=? AND agent_id=?", (kind, agent_id)
            ).fetchone()[0]
            if newest is not None:
                self._db.execute(
                    "DELETE FROM records WHERE kind=? AND agent_id=? AND t1_ns < ?",
                    (kind, agent_id, newest - int(opts.max_age_s * 1e9)),
                )

    def query(
        self,
        kind: str,
        agent_id: int | None = None,
        t_range_ns: tuple[int, int] | None = None,
        record_ids: list[int] | None = None,
        limit: int | None = None,
    ) -> list[Record]:
        """Records of ``kind``, oldest first, filtered by agent, overlapping time range, ids."""
        sql = "SELECT kind, agent_id, record_id, t0_ns, t1_ns, payload FROM records WHERE kind=?"
        args: list = [kind]
        if agent_id is not None:
            sql += " AND agent_id=?"
            args.append(int(agent_id))
        if t_range_ns is not None:
            sql += " AND t1_ns >= ? AND t0_ns <= ?"
            args += [int(t_range_ns[0]), int(t_range_ns[1])]
        if record_ids is not None:
            ids = [int(i) for i in record_ids]
            if not ids:
                return []
            sql += f" AND record_id IN ({','.join('?' * len(ids))})"
            args += ids
        sql += " ORDER BY agent_id, t0_ns"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [Record(k, a, r, t0, t1, bytes(p)) for k, a, r, t0, t1, p in rows]

    def ids(self, kind: str, agent_id: int) -> set[int]:
        """Record ids held for one agent and kind (for gap detection after a restart)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT record_id FROM records WHERE kind=? AND agent_id=?", (kind, int(agent_id))
            ).fetchall()
        return {r[0] for r in rows}

    def counts(self) -> dict[str, dict[int, int]]:
        """{kind: {agent_id: number of records}}."""
        with self._lock:
            rows = self._db.execute("SELECT kind, agent_id, COUNT(*) FROM records GROUP BY kind, agent_id").fetchall()
        out: dict[str, dict[int, int]] = {k: {} for k in KINDS}
        for kind, agent, n in rows:
            out[kind][agent] = n
        return out

    # -- added for the hub service (hub/service/): spans for gap detection, small metadata
    def spans(self, kind: str, agent_id: int) -> list[tuple[int, int, int]]:
        """(record_id, t0_ns, t1_ns) of one agent's records of ``kind``, by record id."""
        with self._lock:
            rows = self._db.execute(
                "SELECT record_id, t0_ns, t1_ns FROM records WHERE kind=? AND agent_id=? ORDER BY record_id",
                (kind, int(agent_id)),
            ).fetchall()
        return [(int(r), int(a), int(b)) for r, a, b in rows]

    def agents(self) -> list[int]:
        """Agent ids with any stored record, ascending."""
        with self._lock:
            rows = self._db.execute("SELECT DISTINCT agent_id FROM records ORDER BY agent_id").fetchall()
        return [int(r[0]) for r in rows]

    def set_meta(self, key: str, value: str) -> None:
        """Durable small metadata (never 'schema_version', which the store owns)."""
        if key == "schema_version":
            raise ValueError("meta key 'schema_version' is reserved")
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (str(key), str(value)))

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key=?", (str(key),)).fetchone()
        return default if row is None else row[0]

    def meta_items(self, prefix: str) -> dict[str, str]:
        """{key: value} of the metadata whose key starts with ``prefix``."""
        with self._lock:
            rows = self._db.execute("SELECT key, value FROM meta WHERE substr(key, 1, ?) = ?",
                                    (len(prefix), prefix)).fetchall()
        return {k: v for k, v in rows}

    def mean_payload_bytes(self, kind: str) -> float:
        """Mean stored payload size of ``kind`` (0 when there is none): memory planning."""
        with self._lock:
            row = self._db.execute("SELECT AVG(LENGTH(payload)) FROM records WHERE kind=?", (kind,)).fetchone()
        return float(row[0] or 0.0)

    def span(self, kind: str, agent_id: int, record_id: int) -> tuple[int, int] | None:
        """(t0_ns, t1_ns) of one stored record, None if it is not held."""
        with self._lock:
            row = self._db.execute("SELECT t0_ns, t1_ns FROM records WHERE kind=? AND agent_id=? AND record_id=?",
                                   (kind, int(agent_id), int(record_id))).fetchone()
        return None if row is None else (int(row[0]), int(row[1]))
