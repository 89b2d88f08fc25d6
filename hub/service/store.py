"""Durable history of the fleet: keyframes and non-overlapping windows in SQLite (WAL).

The store keeps each message's encoded bytes (the wire payload, decoded only by whoever
reads it) next to the columns it is queried by. WAL journaling with synchronous=NORMAL
makes every committed row survive a crash of the hub process (SIGKILL included); a power
failure may lose the last commits, which the agents' own history queryables can refill.

Identity: a record is (kind, agent, epoch, id) -- the epoch is the agent's session epoch
(0: unknown / older schema), so a restarted agent's new run is kept apart from the old one.
A second record for a held identity that differs from the stored one is never resolved by
arrival order: it goes to the ``conflicts`` table (with its arrival time and sender) and is
reported; only an authoritative put (the agent's own history queryable, via the hub's
recovery) replaces the stored record, whose displaced copy goes to ``conflicts`` in turn.

Faults (issue #20): ``HistoryStore.open_checked`` runs ``PRAGMA integrity_check`` (``quick_check``
above QUICK_CHECK_ABOVE_BYTES) and moves a corrupt database aside (``<name>.corrupt-<utc>``,
with its -wal / -shm) before starting a fresh one. While running, sqlite errors are sorted
into ``state``: "full" (SQLITE_FULL, write I/O errors: ENOSPC, EFBIG under a file-size
limit) stops writes cleanly (WAL checkpointed, warnings once per WARN_EVERY_S with a count,
``probe`` every PROBE_EVERY_S until a write succeeds again); "corrupt" (SQLITE_CORRUPT,
SQLITE_NOTADB) is reported while whatever still reads and writes is served. Callers get a
``StoreError`` (``reason`` "store_full" / "store_corrupt"), never a raw sqlite traceback.
"""
from __future__ import annotations

import errno
import logging
import os
import sqlite3
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3  # 2: window payloads of wire schema 2 (compact observations); 3: epoch, conflicts
READABLE_SCHEMAS = (2, 3)  # 2 is migrated in place (epoch 0 for every old row)
QUICK_CHECK_ABOVE_BYTES = 256 * 1024 * 1024  # bigger files get PRAGMA quick_check at startup
WARN_EVERY_S = 30.0  # a full disk is logged at most this often (with the count since)
PROBE_EVERY_S = 3.0  # a full store tries one write this often
PROBE_BYTES = 256 * 1024  # what the probe writes (and deletes again)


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


_RECORDS = """
CREATE TABLE IF NOT EXISTS records (
    kind      TEXT    NOT NULL,          -- 'window' | 'keyframe'
    agent_id  INTEGER NOT NULL,
    epoch     INTEGER NOT NULL DEFAULT 0, -- the agent's session epoch (uint64 stored as int64); 0 unknown
    record_id INTEGER NOT NULL,          -- window id or frame id, unique per agent, epoch and kind
    t0_ns     INTEGER NOT NULL,
    t1_ns     INTEGER NOT NULL,
    received_ns INTEGER NOT NULL,
    payload   BLOB    NOT NULL,
    sender    TEXT    NOT NULL DEFAULT '',
    PRIMARY KEY (kind, agent_id, epoch, record_id)
);
"""
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
""" + _RECORDS + """
CREATE INDEX IF NOT EXISTS records_time ON records (kind, agent_id, t0_ns);
CREATE TABLE IF NOT EXISTS conflicts (
    n         INTEGER PRIMARY KEY AUTOINCREMENT,
    kind      TEXT    NOT NULL,
    agent_id  INTEGER NOT NULL,
    epoch     INTEGER NOT NULL,
    record_id INTEGER NOT NULL,
    t0_ns     INTEGER NOT NULL,
    t1_ns     INTEGER NOT NULL,
    received_ns INTEGER NOT NULL,         -- when this copy arrived
    sender    TEXT    NOT NULL DEFAULT '',
    why       TEXT    NOT NULL,           -- 'differs': arrived second | 'displaced': replaced by the agent's own
    resolved  INTEGER NOT NULL DEFAULT 0, -- 1 once the agent's own answer decided the identity
    payload   BLOB    NOT NULL
);
CREATE INDEX IF NOT EXISTS conflicts_key ON conflicts (kind, agent_id, epoch, record_id);
"""

KINDS = ("window", "keyframe")

_FULL_NAMES = ("SQLITE_FULL", "SQLITE_IOERR_WRITE", "SQLITE_IOERR_TRUNCATE", "SQLITE_IOERR_FSYNC",
               "SQLITE_IOERR_SHMSIZE", "SQLITE_IOERR_DIR_FSYNC")
_CORRUPT_NAMES = ("SQLITE_CORRUPT", "SQLITE_NOTADB", "SQLITE_IOERR_SHORT_READ", "SQLITE_IOERR_READ")


def _i64(epoch) -> int:
    """A uint64 epoch as SQLite's signed 64-bit integer (and back: _u64)."""
    e = int(epoch or 0)
    return e - (1 << 64) if e >= (1 << 63) else e


def _u64(v) -> int:
    v = int(v)
    return v + (1 << 64) if v < 0 else v


def classify(exc: BaseException) -> str | None:
    """'full' | 'corrupt' | None (anything else: locked, misuse, ...) for an sqlite or OS error."""
    if isinstance(exc, OSError):
        return "full" if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) else None
    if not isinstance(exc, sqlite3.DatabaseError):
        return None
    name = getattr(exc, "sqlite_errorname", "") or ""
    msg = str(exc).lower()
    if name.startswith(_FULL_NAMES) or "database or disk is full" in msg:
        return "full"
    if name.startswith(_CORRUPT_NAMES) or "malformed" in msg or "not a database" in msg or "corrupt" in msg:
        return "corrupt"
    if name == "SQLITE_IOERR" or "disk i/o error" in msg:
        return "full"  # a failed write without a finer code: treated as no room (probed)
    return None


class StoreError(RuntimeError):
    """The store cannot do what was asked: ``reason`` 'store_full' or 'store_corrupt'."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def write_file_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through ``<path>.tmp`` + rename; on any failure (a full
    disk) the temporary file is removed, never left behind empty."""
    path = Path(path)
    tmp = Path(str(path) + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def move_aside(path: str | Path, stamp: str | None = None) -> Path:
    """Rename a database (and its -wal / -shm) to ``<name>.corrupt-<utc timestamp>``; the new name."""
    path = Path(path)
    stamp = stamp or datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    dest = path.with_name(f"{path.name}.corrupt-{stamp}")
    for suffix in ("", "-wal", "-shm"):
        src = Path(str(path) + suffix)
        if src.exists():
            os.replace(src, Path(str(dest) + suffix))
    return dest


def _check_readonly(path: Path, mode: str) -> str | None:
    """``PRAGMA <mode>`` (integrity_check | quick_check) on a read-only connection: None
    when the file is sound, else what the check found."""
    con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = con.execute(f"PRAGMA {mode}").fetchall()
    finally:
        con.close()
    bad = [str(r[0]) for r in rows if r[0] != "ok"]
    return None if not bad else "; ".join(bad[:3]) + (f" (+{len(bad) - 3} more)" if len(bad) > 3 else "")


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
    epoch: int = 0


class HistoryStore:
    """Thread-safe SQLite history (one connection behind a lock; WAL lets readers in).

    ``state``: "ok" | "full" | "corrupt" (see the module docstring); ``on_conflict``: called
    (kind, agent_id, epoch, record_id) after a differing record was kept aside."""

    def __init__(self, path: str | Path, options: StoreOptions | None = None):
        self.path = Path(path)
        self.options = options or StoreOptions()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.state = "ok"
        self.last_error: str | None = None
        self.errors = {"full": 0, "corrupt": 0}
        self.refused_full: dict[int, int] = {}  # per agent: records not stored while full
        self.on_conflict = None
        self.startup_check: dict | None = None  # set by open_checked
        self._warned_t = -1e18
        self._unwarned = 0
        self._probe_t = 0.0
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is not None and int(row[0]) not in READABLE_SCHEMAS:
                raise ValueError(f"{self.path}: history schema version {row[0]}, this zenvio reads "
                                 f"{', '.join(map(str, READABLE_SCHEMAS))}")
            self._migrate()
            self._db.executescript(_SCHEMA)
            if row is None or int(row[0]) != SCHEMA_VERSION:
                self._db.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except BaseException:
            self._db.close()
            raise

    def _migrate(self) -> None:
        """Schema 2 -> 3: the records table gains the epoch column (0 for every old row) and
        the (kind, agent, epoch, id) key; done in one transaction."""
        cols = [r[1] for r in self._db.execute("PRAGMA table_info(records)").fetchall()]
        if not cols or "epoch" in cols:
            return
        n = self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0]
        self._db.execute("BEGIN IMMEDIATE")
        try:
            self._db.execute("ALTER TABLE records RENAME TO records_v2")
            self._db.execute("DROP INDEX IF EXISTS records_time")
            self._db.execute(_RECORDS)
            self._db.execute("INSERT INTO records (kind, agent_id, epoch, record_id, t0_ns, t1_ns, received_ns, "
                             "payload) SELECT kind, agent_id, 0, record_id, t0_ns, t1_ns, received_ns, payload "
                             "FROM records_v2")
            self._db.execute("DROP TABLE records_v2")
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        log.info("hub store %s: migrated %d records to schema %d (epoch 0)", self.path, n, SCHEMA_VERSION)

    # ------------------------------------------------------------------ open, check, replace
    @classmethod
    def open_checked(cls, path: str | Path, options: StoreOptions | None = None) -> "HistoryStore":
        """Open the hub's database after an integrity check (``PRAGMA integrity_check``,
        ``quick_check`` above QUICK_CHECK_ABOVE_BYTES); a corrupt one (bad pages, a broken
        header, a truncated file) is moved aside (``move_aside``) and a fresh one started.
        ``startup_check`` says what was found: mode, result, moved_to, seconds."""
        path = Path(path)
        t0 = time.perf_counter()
        size = path.stat().st_size if path.exists() else 0
        mode = "quick_check" if size > QUICK_CHECK_ABOVE_BYTES else "integrity_check"
        problem = None
        if path.exists():
            # checked through a read-only connection first: a corrupt file (and its WAL) is moved
            # aside exactly as found, never checkpointed into by this process
            try:
                problem = _check_readonly(path, mode)
                if problem is None:
                    store = cls(path, options)
                    store.startup_check = {"mode": mode, "result": "ok", "moved_to": None,
                                           "s": time.perf_counter() - t0}
                    return store
            except sqlite3.DatabaseError as exc:
                if classify(exc) != "corrupt":
                    raise
                problem = str(exc)
        moved = None
        if problem is not None:
            moved = move_aside(path)
            log.error("hub store %s is corrupt (%s: %s): moved aside to %s; starting a fresh history, which the "
                      "recovery refills from the agents", path, mode, problem, moved.name)
        store = cls(path, options)
        store.startup_check = {"mode": mode, "result": "ok" if problem is None else problem,
                               "moved_to": None if moved is None else str(moved), "s": time.perf_counter() - t0}
        return store

    # ------------------------------------------------------------------ error handling
    @contextmanager
    def _guard(self, what: str, agent_id: int | None = None):
        """Runs one operation under the lock; sqlite / OS errors become ``state`` and a StoreError."""
        with self._lock:
            try:
                yield self._db  # a corrupt state stays until a restart, even when some writes succeed
            except (sqlite3.DatabaseError, OSError) as exc:
                kind = classify(exc)
                if kind is None:
                    raise
                self._failed(kind, exc, what, agent_id)
                raise StoreError(f"store_{kind}", f"history store {kind}: {exc}") from None

    def _failed(self, kind: str, exc: BaseException, what: str, agent_id: int | None) -> None:
        """Under the lock: note a full / corrupt store (rate-limited warnings)."""
        self.errors[kind] += 1
        self.last_error = f"{what}: {exc}"
        if kind == "full":
            if agent_id is not None:
                self.refused_full[agent_id] = self.refused_full.get(agent_id, 0) + 1
            entering = self.state != "full"
            if self.state != "corrupt":
                self.state = "full"
            self._probe_t = time.monotonic()
            if entering:
                try:  # give the WAL's space back (a checkpoint needs no new pages in most cases)
                    self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                except sqlite3.Error:
                    pass
            self._warn_full(exc)
        elif self.state != "corrupt":
            self.state = "corrupt"
            log.error("hub store %s: corruption found while running (%s: %s): serving what still reads; "
                      "restart the hub to move it aside and refill it from the agents", self.path, what, exc)

    def _warn_full(self, exc) -> None:
        now = time.monotonic()
        self._unwarned += 1
        if now - self._warned_t >= WARN_EVERY_S:
            log.warning("hub store %s: no room to write (%s): ingest stopped, %d records not stored since the last "
                        "warning; probing every %.0f s", self.path, exc, self._unwarned, PROBE_EVERY_S)
            self._warned_t, self._unwarned = now, 0

    def _refuse_while_full(self, agent_id: int) -> None:
        """Under the lock: while full, writes are refused without touching the disk."""
        self.refused_full[agent_id] = self.refused_full.get(agent_id, 0) + 1
        self._warn_full("still full")
        raise StoreError("store_full", "history store full: not stored (recovered once space is back)")

    def probe(self, force: bool = False) -> bool:
        """While ``state`` is "full": at most every PROBE_EVERY_S, try one small write; True
        when it succeeded (space is back, state "ok")."""
        with self._lock:
            if self.state != "full":
                return False
            now = time.monotonic()
            if not force and now - self._probe_t < PROBE_EVERY_S:
                return False
            self._probe_t = now
            try:
                # as much as a few windows: a write that fits in a page left free proves nothing
                self._db.execute("INSERT OR REPLACE INTO meta VALUES ('probe', ?)", ("p" * PROBE_BYTES,))
                self._db.execute("DELETE FROM meta WHERE key='probe'")
            except (sqlite3.DatabaseError, OSError):
                return False
            self.state = "ok"
            refused = sum(self.refused_full.values())
        log.warning("hub store %s: writable again (%d records were refused while full: recovery refetches them)",
                    self.path, refused)
        return True

    def health(self) -> dict:
        """What the status reports: state, error counts, the last error, refused-while-full per agent."""
        with self._lock:
            return {"store": self.state, "store_errors": dict(self.errors), "store_last_error": self.last_error,
                    "store_refused_full": {int(k): v for k, v in self.refused_full.items()},
                    "store_check": self.startup_check}

    def __enter__(self) -> "HistoryStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # ------------------------------------------------------------------ writes
    def put(self, kind: str, agent_id: int, record_id: int, t0_ns: int, t1_ns: int, payload: bytes, *,
            epoch: int = 0, sender: str = "", authoritative: bool = False) -> bool:
        """Store one record durably; True when it is now the stored one and was not before
        (new, or replacing a differing one on an authoritative put). False for a re-delivery
        (idempotent) and for a differing record kept aside in ``conflicts`` (``put_outcome``)."""
        return self.put_outcome(kind, agent_id, record_id, t0_ns, t1_ns, payload, epoch=epoch, sender=sender,
                                authoritative=authoritative) in ("new", "replaced")

    def put_outcome(self, kind: str, agent_id: int, record_id: int, t0_ns: int, t1_ns: int, payload: bytes, *,
                    epoch: int = 0, sender: str = "", authoritative: bool = False) -> str:
        """Store one record: "new" | "same" (re-delivery) | "conflict" (differs from the stored
        one: kept aside, the stored one stays) | "replaced" (authoritative: the agent's own
        answer replaced a differing stored one, which went to ``conflicts``)."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if t1_ns < t0_ns:
            raise ValueError(f"{kind} {agent_id}/{record_id}: t1 {t1_ns} before t0 {t0_ns}")
        a, e, r = int(agent_id), _i64(epoch), int(record_id)
        key = (kind, a, e, r)
        now, payload = time.time_ns(), bytes(payload)
        with self._guard("write", a) as db:
            if self.state == "full":
                self._refuse_while_full(a)
            row = db.execute("SELECT t0_ns, t1_ns, payload, received_ns, sender FROM records WHERE kind=? AND "
                             "agent_id=? AND epoch=? AND record_id=?", key).fetchone()
            if row is None:
                db.execute("INSERT INTO records VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                           (*key[:2], e, r, int(t0_ns), int(t1_ns), now, payload, str(sender)))
                self._apply_retention(kind, a)
                return "new"
            if bytes(row[2]) == payload and (row[0], row[1]) == (int(t0_ns), int(t1_ns)):
                if authoritative:  # the agent confirms the stored one: what differed was not its own
                    db.execute("UPDATE conflicts SET resolved=1 WHERE kind=? AND agent_id=? AND epoch=? AND "
                               "record_id=? AND resolved=0", key)
                return "same"
            if authoritative:
                db.execute("BEGIN IMMEDIATE")
                try:
                    db.execute("INSERT INTO conflicts (kind, agent_id, epoch, record_id, t0_ns, t1_ns, received_ns, "
                               "sender, why, resolved, payload) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'displaced', 1, ?)",
                               (*key, row[0], row[1], row[3], row[4], bytes(row[2])))
                    db.execute("UPDATE records SET t0_ns=?, t1_ns=?, received_ns=?, payload=?, sender=? WHERE "
                               "kind=? AND agent_id=? AND epoch=? AND record_id=?",
                               (int(t0_ns), int(t1_ns), now, payload, str(sender), *key))
                    db.execute("UPDATE conflicts SET resolved=1 WHERE kind=? AND agent_id=? AND epoch=? AND "
                               "record_id=? AND resolved=0", key)
                    db.execute("COMMIT")
                except BaseException:
                    db.execute("ROLLBACK")
                    raise
                return "replaced"
            seen = db.execute("SELECT 1 FROM conflicts WHERE kind=? AND agent_id=? AND epoch=? AND record_id=? AND "
                              "payload=? LIMIT 1", (*key, payload)).fetchone()
            if seen is None:
                db.execute("INSERT INTO conflicts (kind, agent_id, epoch, record_id, t0_ns, t1_ns, received_ns, "
                           "sender, why, payload) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'differs', ?)",
                           (*key, int(t0_ns), int(t1_ns), now, str(sender), payload))
        if seen is None and self.on_conflict is not None:
            try:
                self.on_conflict(kind, a, _u64(e), r)
            except Exception as exc:  # informative only
                log.warning("hub store: conflict callback failed: %s", exc)
        return "conflict"

    def _apply_retention(self, kind: str, agent_id: int) -> None:
        opts = self.options
        if opts.max_records_per_agent is not None:
            n = self._db.execute("SELECT COUNT(*) FROM records WHERE kind=? AND agent_id=?",
                                 (kind, agent_id)).fetchone()[0]
            if n > opts.max_records_per_agent:
                self._db.execute(
                    "DELETE FROM records WHERE rowid IN (SELECT rowid FROM records WHERE kind=? AND agent_id=? "
                    "ORDER BY t0_ns LIMIT ?)", (kind, agent_id, n - opts.max_records_per_agent))
        if opts.max_age_s is not None:
            newest = self._db.execute(
                "SELECT MAX(t1_ns) FROM records WHERE kind=? AND agent_id=?", (kind, agent_id)
            ).fetchone()[0]
            if newest is not None:
                self._db.execute(
                    "DELETE FROM records WHERE kind=? AND agent_id=? AND t1_ns < ?",
                    (kind, agent_id, newest - int(opts.max_age_s * 1e9)),
                )

    # ------------------------------------------------------------------ reads
    def query(
        self,
        kind: str,
        agent_id: int | None = None,
        t_range_ns: tuple[int, int] | None = None,
        record_ids: list[int] | None = None,
        limit: int | None = None,
        epoch: int | None = None,
    ) -> list[Record]:
        """Records of ``kind``, oldest first, filtered by agent, overlapping time range, ids,
        epoch (None: every epoch)."""
        sql = "SELECT kind, agent_id, record_id, t0_ns, t1_ns, payload, epoch FROM records WHERE kind=?"
        args: list = [kind]
        if agent_id is not None:
            sql += " AND agent_id=?"
            args.append(int(agent_id))
        if epoch is not None:
            sql += " AND epoch=?"
            args.append(_i64(epoch))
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
        with self._guard("read") as db:
            rows = db.execute(sql, args).fetchall()
        return [Record(k, a, r, t0, t1, bytes(p), _u64(e)) for k, a, r, t0, t1, p, e in rows]

    def get(self, kind: str, agent_id: int, record_id: int, epoch: int = 0) -> Record | None:
        """One stored record by its identity, None if it is not held."""
        with self._guard("read") as db:
            row = db.execute("SELECT t0_ns, t1_ns, payload FROM records WHERE kind=? AND agent_id=? AND epoch=? "
                             "AND record_id=?", (kind, int(agent_id), _i64(epoch), int(record_id))).fetchone()
        return None if row is None else Record(kind, int(agent_id), int(record_id), row[0], row[1], bytes(row[2]),
                                               int(epoch))

    def ids(self, kind: str, agent_id: int, epoch: int | None = None) -> set[int]:
        """Record ids held for one agent and kind (every epoch unless given)."""
        sql, args = "SELECT record_id FROM records WHERE kind=? AND agent_id=?", [kind, int(agent_id)]
        if epoch is not None:
            sql, args = sql + " AND epoch=?", args + [_i64(epoch)]
        with self._guard("read") as db:
            rows = db.execute(sql, args).fetchall()
        return {r[0] for r in rows}

    def counts(self) -> dict[str, dict[int, int]]:
        """{kind: {agent_id: number of records}} (every epoch)."""
        with self._guard("read") as db:
            rows = db.execute("SELECT kind, agent_id, COUNT(*) FROM records GROUP BY kind, agent_id").fetchall()
        out: dict[str, dict[int, int]] = {k: {} for k in KINDS}
        for kind, agent, n in rows:
            out[kind][agent] = n
        return out

    def epochs(self, kind: str, agent_id: int) -> dict[int, int]:
        """{epoch: number of records} of one agent and kind."""
        with self._guard("read") as db:
            rows = db.execute("SELECT epoch, COUNT(*) FROM records WHERE kind=? AND agent_id=? GROUP BY epoch",
                              (kind, int(agent_id))).fetchall()
        return {_u64(e): n for e, n in rows}

    def latest_epoch(self, kind: str, agent_id: int) -> int | None:
        """The newest session epoch held for ``agent_id`` (epochs grow with each start of an
        agent, zenvio.protocol.messages.new_epoch; 0, an older schema's, is the oldest); None
        when nothing is held."""
        held = self.epochs(kind, agent_id)  # uint64: compared after _u64, not as SQLite's int64
        return max(held) if held else None

    # -- conflicts
    def conflicts(self, kind: str | None = None, agent_id: int | None = None,
                  unresolved_only: bool = False) -> list[dict]:
        """The records kept aside, oldest first: identity, span, arrival, sender, why, resolved."""
        sql = ("SELECT kind, agent_id, epoch, record_id, t0_ns, t1_ns, received_ns, sender, why, resolved "
               "FROM conflicts WHERE 1=1")
        args: list = []
        if kind is not None:
            sql, args = sql + " AND kind=?", args + [kind]
        if agent_id is not None:
            sql, args = sql + " AND agent_id=?", args + [int(agent_id)]
        if unresolved_only:
            sql += " AND resolved=0"
        with self._guard("read") as db:
            rows = db.execute(sql + " ORDER BY n", args).fetchall()
        names = ("kind", "agent_id", "epoch", "record_id", "t0_ns", "t1_ns", "received_ns", "sender", "why", "resolved")
        return [{**dict(zip(names, r)), "epoch": _u64(r[2]), "resolved": bool(r[9])} for r in rows]

    def conflict_counts(self) -> dict[int, dict[str, int]]:
        """{agent_id: {"kept": rows in conflicts, "unresolved": of them undecided, "displaced": stored
        records the agent's own answer replaced}}."""
        with self._guard("read") as db:
            rows = db.execute("SELECT agent_id, COUNT(*), SUM(resolved=0), SUM(why='displaced') FROM conflicts "
                              "GROUP BY agent_id").fetchall()
        return {int(a): {"kept": int(n), "unresolved": int(u or 0), "displaced": int(d or 0)} for a, n, u, d in rows}

    # -- added for the hub service (hub/service/): spans for gap detection, small metadata
    def spans(self, kind: str, agent_id: int, epoch: int | None = None) -> list[tuple[int, int, int]]:
        """(record_id, t0_ns, t1_ns) of one agent's records of ``kind`` (one epoch, or every
        epoch: None), by record id."""
        sql, args = "SELECT record_id, t0_ns, t1_ns FROM records WHERE kind=? AND agent_id=?", [kind, int(agent_id)]
        if epoch is not None:
            sql, args = sql + " AND epoch=?", args + [_i64(epoch)]
        with self._guard("read") as db:
            rows = db.execute(sql + " ORDER BY record_id", args).fetchall()
        return [(int(r), int(a), int(b)) for r, a, b in rows]

    def agents(self) -> list[int]:
        """Agent ids with any stored record, ascending."""
        with self._guard("read") as db:
            rows = db.execute("SELECT DISTINCT agent_id FROM records ORDER BY agent_id").fetchall()
        return [int(r[0]) for r in rows]

    def set_meta(self, key: str, value: str) -> None:
        """Durable small metadata (never 'schema_version', which the store owns)."""
        if key == "schema_version":
            raise ValueError("meta key 'schema_version' is reserved")
        with self._guard("write") as db:
            db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (str(key), str(value)))

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        with self._guard("read") as db:
            row = db.execute("SELECT value FROM meta WHERE key=?", (str(key),)).fetchone()
        return default if row is None else row[0]

    def meta_items(self, prefix: str) -> dict[str, str]:
        """{key: value} of the metadata whose key starts with ``prefix``."""
        with self._guard("read") as db:
            rows = db.execute("SELECT key, value FROM meta WHERE substr(key, 1, ?) = ?",
                              (len(prefix), prefix)).fetchall()
        return {k: v for k, v in rows}

    def mean_payload_bytes(self, kind: str) -> float:
        """Mean stored payload size of ``kind`` (0 when there is none): memory planning."""
        with self._guard("read") as db:
            row = db.execute("SELECT AVG(LENGTH(payload)) FROM records WHERE kind=?", (kind,)).fetchone()
        return float(row[0] or 0.0)

    def span(self, kind: str, agent_id: int, record_id: int, epoch: int = 0) -> tuple[int, int] | None:
        """(t0_ns, t1_ns) of one stored record, None if it is not held."""
        with self._guard("read") as db:
            row = db.execute("SELECT t0_ns, t1_ns FROM records WHERE kind=? AND agent_id=? AND epoch=? AND "
                             "record_id=?", (kind, int(agent_id), _i64(epoch), int(record_id))).fetchone()
        return None if row is None else (int(row[0]), int(row[1]))
