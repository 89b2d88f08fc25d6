"""Forged senders and a restart against two real cooperative agent processes (issue #20).

bench/forged_senders.py runs the scenario: two dc-cmsckf agents over Zenoh on loopback; a
test session injects forged StateSummaries (seq = 2^62 on agent 1's key and, body agent 1,
on agent 2's; a seq jump; a far-future epoch; an implausible time, quaternion and std),
then agent 1 is SIGKILLed and restarted (a new session epoch, seq from 0) and an old-epoch
summary replayed. Agent 0 must refuse each forgery with its reason and keep fusing agent
1's genuine shares, of both runs.
"""
from __future__ import annotations

import pytest

from bench.forged_senders import run_attacks


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    return run_attacks(tmp_path_factory.mktemp("forged"), duration_s=16.0, repeat=3)


@pytest.mark.timeout(180)
def test_every_forgery_is_refused_with_its_reason(attacked):
    r = attacked
    for reason, n in r["injected"].items():
        assert r["refused"].get(reason, 0) == n, (reason, r["refused"], r["rejected"])
    # the forgery on agent 2's key is counted against that key (agent 2 never ran)
    assert any(k.endswith("/agent/2/state|sender_mismatch") for k in r["rejected"]), r["rejected"]


@pytest.mark.timeout(180)
def test_genuine_shares_are_still_fused_after_a_forged_seq_of_2_pow_62(attacked):
    r = attacked
    assert r["frames_done"] == r["frames_total"]
    assert r["taken"]["run1"] > 0
    # agent 0 took agent 1's shares made after the attack (before the fix: none, 67 of 67 dropped)
    assert r["last_seq_taken_run1"] > r["seq_at_attack"], r
    assert r["ci_updates"] > 0 and r["fused_links_from_1"] > 0, r


@pytest.mark.timeout(180)
def test_a_restarted_agent_with_a_new_epoch_is_fused_again(attacked):
    r = attacked
    assert r["agent1_epochs"][1] > r["agent1_epochs"][0] > 0
    assert r["peer_new_epochs"] == 1
    assert r["taken"]["run2"] > 0, r  # before the fix: 33 of 33 new shares dropped as old
    assert r["agent0_peer_epochs"]["1"] == r["agent1_epochs"][1]
