"""The hub's SQLite history: idempotent puts, queries, retention, crash durability."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from zenvio.hub.service.store import HistoryStore, StoreOptions, expand_id_runs, id_runs


def test_put_is_idempotent_and_queries_filter(tmp_path):
    with HistoryStore(tmp_path / "h.db") as store:
        for agent in (0, 1):
            for w in range(5):
                assert store.put("window", agent, w, w * 10**9, (w + 1) * 10**9, bytes([agent, w]))
        assert not store.put("window", 0, 3, 3 * 10**9, 4 * 10**9, b"again")
        assert store.counts()["window"] == {0: 5, 1: 5}
        got = store.query("window", agent_id=1, t_range_ns=(int(2.5e9), int(3.5e9)))
        assert [r.record_id for r in got] == [2, 3]
        assert got[0].payload == bytes([1, 2])
        assert [r.record_id for r in store.query("window", record_ids=[4, 0], agent_id=0)] == [0, 4]
        assert store.ids("window", 0) == {0, 1, 2, 3, 4}


def test_retention_drops_oldest_first(tmp_path):
    with HistoryStore(tmp_path / "h.db", StoreOptions(max_records_per_agent=3)) as store:
        for k in range(7):
            store.put("keyframe", 2, k, k, k, b"x")
        assert store.ids("keyframe", 2) == {4, 5, 6}
    with HistoryStore(tmp_path / "age.db", StoreOptions(max_records_per_agent=None, max_age_s=2.0)) as store:
        for k in range(10):
            store.put("window", 0, k, k * 10**9, k * 10**9, b"x")
        assert store.ids("window", 0) == {7, 8, 9}


def test_bad_input_is_named(tmp_path):
    with HistoryStore(tmp_path / "h.db") as store:
        with pytest.raises(ValueError, match="kind"):
            store.put("image", 0, 0, 0, 0, b"")
        with pytest.raises(ValueError, match="before t0"):
            store.put("window", 0, 0, 5, 1, b"")
    with pytest.raises(ValueError, match="max_records_per_agent"):
        StoreOptions(max_records_per_agent=0)


def test_committed_records_survive_sigkill(tmp_path):
    db = tmp_path / "crash.db"
    ready = tmp_path / "ready"
    code = textwrap.dedent(
        f"""
        import pathlib, time
        from zenvio.hub.service.store import HistoryStore
        store = HistoryStore({str(db)!r})
        for k in range(200):
            store.put("window", 7, k, k, k + 1, b"w" * 1000)
        pathlib.Path({str(ready)!r}).write_text("ok")
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=os.getcwd())
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert proc.poll() is None, "writer died"
            assert time.monotonic() < deadline, "writer never got ready"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    with HistoryStore(db) as store:
        assert store.ids("window", 7) == set(range(200))


def test_id_runs_fold_a_long_session_and_expand_back_exactly():
    rng = np.random.default_rng(0)
    windows = list(range(3600))  # an hour of 1 s windows
    keyframes = list(range(0, 36000, 5))  # 2 Hz keyframes of a 10 Hz camera
    assert id_runs(windows) == [[0, 3599, 1]]
    assert id_runs(keyframes) == [[0, 35995, 5]]
    gappy = sorted(set(rng.choice(5000, 800, replace=False).tolist()) | set(range(100, 400)))
    for ids in (windows, keyframes, gappy, [], [7], [3, 9]):
        assert expand_id_runs(id_runs(ids)) == sorted(ids)
    assert id_runs([5, 1, 3, 3]) == [[1, 5, 2]]  # unordered, repeated: sorted set
