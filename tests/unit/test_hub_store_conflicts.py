"""The hub's store under conflict, bad disks and read-only queries (issue #20, items 3-5):
records keyed by (agent, epoch, id), differing copies kept aside and reported, the agent's
own answer authoritative, the previous schema migrated, corrupt files moved aside, a full
store refusing cleanly until a probe write succeeds, queries that never write."""
from __future__ import annotations

import os
import re
import sqlite3
import time

import numpy as np
import pytest

from zenvio.hub.service import store as store_mod
from zenvio.hub.service.history_queries import MAX_QUERY_LIMIT, QueryError, answer, error_reply
from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions
from zenvio.hub.service.store import HistoryStore, StoreError, move_aside, write_file_atomic
from zenvio.protocol.zenoh_config import ZenohOptions

S = 10**9

# the CREATE statements of schema 2 (git show HEAD~:hub/service/store.py before issue #20)
OLD_SCHEMA = """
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


def fill(store, agent=0, n=20, epoch=0, tag=b"g"):
    for k in range(n):
        assert store.put("window", agent, k, k * S, (k + 1) * S, tag + bytes([k]) * 50, epoch=epoch)


def test_a_differing_second_copy_is_kept_aside_and_reported_never_resolved_by_arrival(tmp_path):
    seen = []
    with HistoryStore(tmp_path / "h.db") as st:
        st.on_conflict = lambda *key: seen.append(key)
        fill(st, tag=b"forged")  # the forger came first
        assert st.put_outcome("window", 0, 3, 3 * S, 4 * S, b"forged" + bytes([3]) * 50) == "same"
        assert st.put_outcome("window", 0, 3, 30 * S, 31 * S, b"genuine", sender="zv/f/agent/0/window") == "conflict"
        assert st.put_outcome("window", 0, 3, 30 * S, 31 * S, b"genuine") == "conflict"  # re-delivered: one row
        assert st.get("window", 0, 3).payload.startswith(b"forged")  # the stored one stays
        rows = st.conflicts()
        assert len(rows) == 1 and rows[0]["why"] == "differs" and rows[0]["sender"] == "zv/f/agent/0/window"
        assert rows[0]["received_ns"] > 0 and not rows[0]["resolved"]
        assert st.conflict_counts() == {0: {"kept": 1, "unresolved": 1, "displaced": 0}}
        assert seen == [("window", 0, 0, 3)]
        # the agent's own answer (recovery): replaces the stored one, which goes aside
        assert st.put_outcome("window", 0, 3, 30 * S, 31 * S, b"genuine", authoritative=True) == "replaced"
        assert st.get("window", 0, 3).payload == b"genuine" and st.span("window", 0, 3) == (30 * S, 31 * S)
        assert st.conflict_counts() == {0: {"kept": 2, "unresolved": 0, "displaced": 1}}
        assert [c["why"] for c in st.conflicts()] == ["differs", "displaced"]
        # the agent confirming a stored record resolves what differed from it
        st.put_outcome("window", 0, 4, 4 * S, 5 * S, b"other")
        assert st.put_outcome("window", 0, 4, 4 * S, 5 * S, b"forged" + bytes([4]) * 50, authoritative=True) == "same"
        assert st.conflict_counts()[0]["unresolved"] == 0
        assert st.ids("window", 0) == set(range(20))


def test_epochs_keep_a_restarted_agents_runs_apart(tmp_path):
    big = (1 << 64) - 5  # uint64 epochs beyond int64
    with HistoryStore(tmp_path / "h.db") as st:
        fill(st, epoch=7, tag=b"run1")
        fill(st, n=8, epoch=big, tag=b"run2")
        assert st.conflicts() == []
        assert st.epochs("window", 0) == {7: 20, big: 8}
        assert st.counts()["window"] == {0: 28}
        assert st.ids("window", 0, epoch=big) == set(range(8))
        assert [r[0] for r in st.spans("window", 0, 7)] == list(range(20))
        assert st.latest_epoch("window", 0) == big
        assert {r.epoch for r in st.query("window", 0, record_ids=[2])} == {7, big}
        assert st.get("window", 0, 2, epoch=big).payload.startswith(b"run2")


def test_a_database_of_the_previous_schema_opens_migrated(tmp_path):
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.executescript(OLD_SCHEMA)
    con.execute("INSERT INTO meta VALUES ('schema_version', '2')")
    con.execute("INSERT INTO meta VALUES ('agent_num/phone', '1000000')")
    for k in range(30):
        con.execute("INSERT INTO records VALUES ('window', 0, ?, ?, ?, 1, ?)", (k, k * S, (k + 1) * S, b"w%d" % k))
    con.execute("INSERT INTO records VALUES ('keyframe', 1000000, 5, 5, 5, 1, x'00')")
    con.commit()
    con.close()
    with HistoryStore.open_checked(db) as st:
        assert st.startup_check["result"] == "ok" and st.startup_check["moved_to"] is None
        assert st.get_meta("schema_version") == "3" and st.get_meta("agent_num/phone") == "1000000"
        assert st.ids("window", 0) == set(range(30)) and st.epochs("window", 0) == {0: 30}
        assert st.get("window", 0, 4).payload == b"w4"
        assert st.ids("keyframe", 1000000) == {5}
        assert st.put("window", 0, 4, 0, 1, b"new run", epoch=99)  # a new epoch beside the old rows
        assert st.put_outcome("window", 0, 4, 4 * S, 5 * S, b"w4") == "same"
    with HistoryStore(db) as st:  # reopened: nothing migrated twice
        assert st.counts()["window"] == {0: 31}


def _healthy_db(path, n=400):
    with HistoryStore(path) as st:
        for k in range(n):
            st.put("window", 0, k, k * S, (k + 1) * S, os.urandom(300))
        st._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


def _random_pages(path, rng):
    size = path.stat().st_size
    with open(path, "r+b") as f:
        for page in rng.choice(np.arange(1, size // 4096), 4, replace=False):
            f.seek(int(page) * 4096)
            f.write(rng.bytes(4096))


def _header(path, rng):
    with open(path, "r+b") as f:
        f.write(rng.bytes(100))


def _truncate(path, rng):
    os.truncate(path, path.stat().st_size // 3 + 1000)


@pytest.mark.parametrize("damage", [_random_pages, _header, _truncate], ids=["pages", "header", "truncated"])
def test_a_corrupt_database_is_moved_aside_and_a_fresh_one_started(tmp_path, damage):
    db = _healthy_db(tmp_path / "history.sqlite")
    damage(db, np.random.default_rng(3))
    Path_wal = db.with_name(db.name + "-wal")
    Path_wal.write_bytes(b"")  # a WAL beside it moves with it
    with HistoryStore.open_checked(db) as st:
        chk = st.startup_check
        assert chk["mode"] == "integrity_check" and chk["result"] != "ok"
        assert re.fullmatch(r"history\.sqlite\.corrupt-\d{8}T\d{6}\.\d+Z", os.path.basename(chk["moved_to"]))
        assert os.path.exists(chk["moved_to"]) and os.path.exists(chk["moved_to"] + "-wal")
        assert st.counts()["window"] == {} and st.state == "ok"
        assert st.put("window", 0, 0, 0, S, b"fresh")


def test_a_healthy_database_is_kept(tmp_path):
    db = _healthy_db(tmp_path / "history.sqlite", 50)
    with HistoryStore.open_checked(db) as st:
        assert st.startup_check["result"] == "ok" and len(st.ids("window", 0)) == 50
    assert [p.name for p in tmp_path.iterdir() if "corrupt" in p.name] == []


def test_a_full_store_refuses_cleanly_and_resumes_after_a_probe(tmp_path, monkeypatch):
    monkeypatch.setattr(store_mod, "PROBE_EVERY_S", 0.0)
    with HistoryStore(tmp_path / "h.db") as st:
        fill(st, n=5)
        pages = st._db.execute("PRAGMA page_count").fetchone()[0]
        st._db.execute(f"PRAGMA max_page_count={pages}")  # SQLITE_FULL as on a full disk
        refused = 0
        for k in range(5, 60):
            try:
                st.put("window", 0, k, k * S, (k + 1) * S, os.urandom(3000))
            except StoreError as exc:
                assert exc.reason == "store_full" and "Traceback" not in str(exc)
                refused += 1
        assert st.state == "full" and refused >= 50
        assert st.health()["store_refused_full"] == {0: refused} and st.errors["full"] >= 1
        assert not st.probe()  # still no room
        st._db.execute("PRAGMA max_page_count=1073741823")
        assert st.probe() and st.state == "ok"
        assert st.put("window", 0, 100, 100 * S, 101 * S, b"after")
        assert os.path.getsize(str(tmp_path / "h.db") + "-wal") < 4 * 10**6


def test_sqlite_errors_are_classified():
    full = sqlite3.OperationalError("database or disk is full")
    assert store_mod.classify(full) == "full"
    assert store_mod.classify(OSError(27, "File too large")) == "full"  # EFBIG under RLIMIT_FSIZE
    assert store_mod.classify(sqlite3.DatabaseError("database disk image is malformed")) == "corrupt"
    assert store_mod.classify(sqlite3.DatabaseError("file is not a database")) == "corrupt"
    assert store_mod.classify(sqlite3.OperationalError("database is locked")) is None


def test_atomic_writes_leave_no_tmp_behind(tmp_path):
    target = tmp_path / "status.json"
    target.mkdir()  # the rename fails
    with pytest.raises(OSError):
        write_file_atomic(target, "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]
    write_file_atomic(tmp_path / "ok.json", "{}")
    assert (tmp_path / "ok.json").read_text() == "{}" and not (tmp_path / "ok.json.tmp").exists()
    moved = move_aside(tmp_path / "ok.json", "X")
    assert moved.name == "ok.json.corrupt-X" and moved.exists()


class FakeQuery:
    def __init__(self, **params):
        self.parameters, self.payload, self.encoding, self.key_expr = params, None, "", "zv/t/hub/history"
        self.replies = []

    def reply(self, key, data, encoding=None, attachment=None):
        self.replies.append(data)


def test_queries_never_write_and_check_their_limits(tmp_path):
    node = HubNode(HubOptions(fleet="t", data_dir=str(tmp_path / "hub")), ZenohOptions())
    try:
        for k in range(5):
            node.store.put("window", 0, k, k * S, (k + 1) * S, b"w%d" % k)
        before = node.store.meta_items("")
        for name in ("stranger", "phone-x", "7", "0" * 3):
            q = FakeQuery(kind="window", agent=name)
            answer(node, node.store, q)
            assert q.replies == []
        assert node.store.meta_items("") == before and node.known_num("stranger") is None
        assert len(node._nums) == 0
        q = FakeQuery(kind="window", agent="0", limit="2")
        answer(node, node.store, q)
        assert q.replies == [b"w0", b"w1"]
        q = FakeQuery(kind="window", limit=str(10**12))
        answer(node, node.store, q)
        assert len(q.replies) == 5
        q = FakeQuery(kind="window", limit="0")
        answer(node, node.store, q)
        assert q.replies == []
        for bad in ({"limit": "-1"}, {"limit": "x"}, {"t0": "nan"}, {"ids": "1,a"}, {"kind": "secrets"}):
            with pytest.raises(QueryError) as err:
                answer(node, node.store, FakeQuery(**{"kind": "window", **bad}))
            reply = error_reply(err.value)
            assert re.fullmatch(r"(bad_parameter|bad_kind): [^\n]{5,60}", reply), reply
        assert error_reply(QueryError("bad_parameter", "limit must be >= 0")) == "bad_parameter: limit must be >= 0"
        assert error_reply(KeyError("internal detail /etc/x")) == "internal_error: see the hub's log"
        assert error_reply(StoreError("store_corrupt", "sqlite3 said x")).startswith("store_corrupt: ")
        assert MAX_QUERY_LIMIT == 10000
    finally:
        node.store.close()


def test_status_reports_conflicts_and_the_store_state(tmp_path):
    node = HubNode(HubOptions(fleet="t", data_dir=str(tmp_path / "hub")), ZenohOptions())
    try:
        fill(node.store, n=3)
        node.store.put("window", 0, 1, 0, 1, b"other")
        st = node.status()
        assert st["store"] == "ok" and st["conflicts"] == {"0": {"kept": 1, "unresolved": 1, "displaced": 0}}
        assert st["conflicts_total"] == 1 and st["store_check"]["result"] == "ok"
        assert st["epochs"] == {"0": {"0": 3}}
        node.store.state = "corrupt"
        assert node.status()["store"] == "corrupt"
    finally:
        node.store.close()


def test_corruption_found_while_running_is_reported_and_reads_degrade(tmp_path):
    db = _healthy_db(tmp_path / "history.sqlite", 400)
    _random_pages(db, np.random.default_rng(8))
    with HistoryStore(db) as st:  # opened without the check: the damage is found by a read
        with pytest.raises(StoreError) as err:
            for k in range(0, 400, 7):
                st.query("window", 0, record_ids=[k])
            st.counts(), st.spans("window", 0), st.query("window", 0)
        assert err.value.reason == "store_corrupt" and st.state == "corrupt"
        h = st.health()
        assert h["store"] == "corrupt" and h["store_errors"]["corrupt"] >= 1 and "malformed" in h["store_last_error"]


def test_a_failing_consolidation_is_retried_with_backoff(tmp_path, monkeypatch):
    from zenvio.hub.service import merge_trigger

    monkeypatch.setattr(merge_trigger, "MERGE_RETRY_S", 0.05)
    node = HubNode(HubOptions(fleet="t", data_dir=str(tmp_path / "hub"), consolidation_period_s=3600.0),
                   ZenohOptions())
    calls = []

    def failing(reader=None, final=False):
        calls.append(time.monotonic())
        raise StoreError("store_corrupt", "database disk image is malformed")

    node.merges.consolidate_once = failing
    node.merges.mark_dirty()
    node.options.consolidation_period_s = 0.01  # the first run at once, then the backoff decides
    import threading
    t = threading.Thread(target=node.merges.loop, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 5
        while len(calls) < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        node.stopping.set()
        node.merges.wake()
        t.join(5)
        node.store.close()
    assert len(calls) >= 4
    gaps = np.diff(calls)
    assert gaps[2] > 1.5 * gaps[0]  # doubling
    c = node.merges.counts()
    assert c["merge_errors"] >= 4 and c["merge_last_error"] == "store_corrupt"
