"""The hub's history under forgery and bad disks, with a real hub process and a real agent
on loopback, windows counted by id against the agent's own history queryable (issue #20;
the scenarios and their figures: bench/hub_faults.py -> bench/results/hub_faults.md)."""
from __future__ import annotations

import pytest

from bench import hub_faults


@pytest.mark.timeout(90)
def test_forged_future_windows_never_displace_the_genuine_history(tmp_path):
    r = hub_faults.forged(tmp_path)
    assert r["forged"] == 200 and r["pre_empted"] >= 5, r  # the forgery took ids the agent then used
    assert r["lost"] == 0 and r["intact"] == r["genuine"] >= 15, r
    assert r["displaced"] == r["pre_empted"] and r["conflicts_unresolved"] == 0, r  # kept aside, reported
    assert r["conflicts_kept"] >= 2 * r["pre_empted"], r


@pytest.mark.timeout(120)
def test_sigkill_and_corrupt_databases_lose_nothing_the_agent_still_holds(tmp_path):
    *rows, procs = hub_faults.sigkill_and_corrupt(tmp_path)
    assert [r["scenario"] for r in rows] == ["sigkill", "corrupt: pages", "corrupt: header", "corrupt: truncated"]
    for r in rows:
        assert r["lost"] == 0 and r["intact"] == r["genuine"] >= 10 and r["hub_alive"] and r["store"] == "ok", r
        assert r["check"] == "integrity_check", r
        assert len(r["moved_aside"]) == (0 if r["scenario"] == "sigkill" else 1), r
        if r["scenario"] != "sigkill":
            assert r["recovered"] == r["genuine"], r  # a fresh file, refilled from the live agent
    assert procs["tracebacks"] == 0 and procs["hub_exit_codes"][-1] == 0, procs


@pytest.mark.timeout(120)
def test_a_full_disk_stops_ingest_cleanly_and_refetches_once_space_is_back(tmp_path):
    r = hub_faults.full_disk(tmp_path)  # a small tmpfs when mounting is allowed, else RLIMIT_FSIZE
    assert r["refused_while_full"] >= 3 and r["hub_alive"], r
    assert r["lost"] == 0 and r["intact"] == r["genuine"] >= 20, r
    assert r["tmp_files_left"] == 0 and 1 <= r["full_warnings"] <= 2, r  # once per 30 s, with a count


@pytest.mark.timeout(90)
def test_an_agent_restarted_with_a_new_epoch_keeps_both_runs(tmp_path):
    r = hub_faults.restart_epoch(tmp_path)
    assert r["epochs_filed"] and len(r["epochs"]) == 2 and r["lost"] == 0 and r["intact"] == r["genuine"], r
