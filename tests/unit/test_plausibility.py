"""zenvio.protocol.plausibility: every rule refuses its case and accepts the genuine
neighbour; per (sender, epoch) sequence state that one forged message cannot poison; the
epoch on the wire (schema 4) and the older schemas without it; the receivers' epoch rules
(ShareAssembler, CooperativeAgent.receive)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from zenvio.agent.shares import ShareAssembler
from zenvio.protocol import codec, messages
from zenvio.protocol.plausibility import Implausible, SenderGuard, check_values

EPOCH = 1_700_000_000 * 10**9


def summary(agent="1", seq=10, t=5.0, epoch=EPOCH, q=(0, 0, 0, 1.0), std=0.1, slam_ids=(3,)):
    S = len(slam_ids)
    P = (std ** 2) * np.eye(15 + 6 + 3 * S)
    return messages.StateSummary(agent, seq, t, np.r_[q, np.zeros(12)], np.array([t]), np.array([[0, 0, 0, 1.0]]),
                                 np.zeros((1, 3)), np.array(slam_ids, np.int64), np.zeros((S, 3)), P, epoch)


def wire(m):
    return codec.decode(type(m).__name__, codec.encode(m))


def refused(fn) -> str | None:
    try:
        fn()
    except Implausible as exc:
        return exc.reason
    return None


def test_epoch_travels_in_schema_4_and_older_schemas_decode_as_epoch_0():
    s = summary()
    assert wire(s).epoch == EPOCH
    kf = messages.Keyframe("1", 3, 1.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6), np.arange(2),
                           np.zeros((2, 2)), np.zeros((2, 32), np.uint8), EPOCH + 1)
    assert wire(kf).epoch == EPOCH + 1
    info = messages.AgentInfo("1", epoch=EPOCH + 2)
    assert wire(info).epoch == EPOCH + 2
    for version in (2, 3):  # a hub's stored payloads: no epoch
        m = codec._enc_StateSummary(summary(epoch=0), 32)
        m.schema_version = version
        body = m.SerializeToString()
        data = body + codec._CRC_TAG + codec.struct.pack("<I", codec.crc32(body))
        assert codec.decode("StateSummary", data).epoch == 0
    assert codec.FAST_STATE_DECODER
    assert 0 < messages.new_epoch() <= time.time_ns()


@pytest.mark.parametrize("case, reason", [
    (dict(seq=2**62), "id_range"), (dict(slam_ids=(2**60,)), "id_range"),
    (dict(q=(0, 0, 0, 0.0)), "bad_quaternion"), (dict(q=(0, 0, 0, 1.01)), "bad_quaternion"),
    (dict(std=1e7), "std_range"),
])
def test_each_value_rule_refuses_its_case_and_accepts_the_genuine_neighbour(case, reason):
    neighbour = {"seq": 2**53 - 1, "slam_ids": (2**52,), "q": (0, 0, 0, 1.0005), "std": 1e5}
    key = next(iter(case))
    assert refused(lambda: check_values(wire(summary(**case)))) == reason
    assert refused(lambda: check_values(wire(summary(**{key: neighbour[key]})))) is None


def test_window_and_keyframe_values_are_checked_too():
    kf = messages.Keyframe("1", 3, 1.0, np.zeros(4), np.zeros(3), np.eye(6), np.arange(2), np.zeros((2, 2)),
                           np.zeros((2, 32), np.uint8))
    assert refused(lambda: check_values(kf)) == "bad_quaternion"
    kf.q_ItoG = np.array([0, 0, 0, 1.0])
    assert refused(lambda: check_values(kf)) is None
    kf.pose_covariance = 1e200 * np.eye(6)
    assert refused(lambda: check_values(kf)) == "std_range"


def test_sender_must_match_the_key():
    g = SenderGuard()
    assert refused(lambda: g.admit(summary(agent="1"), "2")) == "sender_mismatch"
    assert refused(lambda: g.admit(summary(agent="1"), "1")) is None
    assert refused(lambda: g.admit(messages.AgentInfo("1", epoch=EPOCH), "0")) == "sender_mismatch"


def test_one_forged_seq_jump_never_poisons_the_genuine_stream():
    g = SenderGuard()
    g.admit(summary(seq=10), "1")
    assert refused(lambda: g.admit(summary(seq=10 + 10**6 + 1), "1")) == "seq_jump"
    assert refused(lambda: g.admit(summary(seq=10 + 10**6), "1")) is None  # the bound itself: accepted
    g = SenderGuard()
    g.admit(summary(seq=10), "1")
    assert refused(lambda: g.admit(summary(seq=2**52), "1")) == "seq_jump"
    for seq in (11, 12, 13):  # the genuine ones after it
        assert refused(lambda seq=seq: g.admit(summary(seq=seq), "1")) is None


def test_a_forged_baseline_gives_way_to_the_consistent_genuine_stream():
    g = SenderGuard()
    g.admit(summary(seq=2**52), "1")  # forged before any genuine one
    got = [refused(lambda seq=seq: g.admit(summary(seq=seq), "1")) for seq in (5, 6, 7, 8)]
    assert got == ["seq_jump", "seq_jump", None, None]  # rebased after 3 consistent ones


def test_epochs_restart_the_sequence_and_older_epochs_are_stale():
    g = SenderGuard()
    g.admit(summary(seq=500), "1")
    assert refused(lambda: g.admit(summary(seq=0, epoch=EPOCH + 1), "1")) is None  # a restart: seq from 0
    assert refused(lambda: g.admit(summary(seq=501, epoch=EPOCH), "1")) == "stale_epoch"
    assert refused(lambda: g.admit(summary(seq=1, epoch=EPOCH + 1), "1")) is None
    future = time.time_ns() + 2 * 3600 * 10**9
    assert refused(lambda: g.admit(summary(seq=0, epoch=future), "1")) == "epoch_implausible"
    assert g.new_epochs == {"1": 1}


def test_times_far_from_the_receivers_clock_are_refused():
    g = SenderGuard()
    assert refused(lambda: g.admit(summary(t=5.0 + 3601), "1", own_t=5.0)) == "time_implausible"
    assert refused(lambda: g.admit(summary(t=5.0 + 3599), "1", own_t=5.0)) is None
    hub = SenderGuard()  # no clock of its own: the other senders' median
    hub.admit(summary(agent="0", t=10.0), "0")
    hub.admit(summary(agent="2", t=12.0), "2")
    assert refused(lambda: hub.admit(summary(t=-1e9), "1")) == "time_implausible"
    assert refused(lambda: hub.admit(summary(t=11.0), "1")) is None


def test_share_assembler_starts_a_restarted_peer_afresh():
    asm = ShareAssembler("0")
    asm.on_state(summary(seq=40, t=4.0))
    asm.on_state(summary(seq=0, t=0.5, epoch=EPOCH + 1))  # restarted: seq 0 is not "old"
    asm.on_state(summary(seq=41, t=4.1))  # its old run's late message
    shares = asm.take_due(10.0, 0.0)
    assert [(s.seq, s.epoch) for s in shares] == [(40, EPOCH), (0, EPOCH + 1)]
    st = asm.stats_report()
    assert st["new_epochs"] == 1 and st["stale_epoch_messages"] == 1 and st["shares_assembled_from_1_run2"] == 1
