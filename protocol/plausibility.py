"""What a receiver checks of a decoded message before it uses it: who sent it, and whether
its values can be true (issue #20, "Why" 1, 2 and 5).

The codec (zenvio.protocol.codec) makes sure a payload is a well-formed message; this
module, run right after decode by every receiver (the agent's node worker and the hub's
ingest), refuses a well-formed one that is implausible, each with a stable reason that the
receiver counts through zenvio.lifecycle.RejectLog (all are :class:`Implausible`, a
ProtocolError):

``sender_mismatch``
    the body's agent id is not the one in the key it came on (zv/<fleet>/agent/<id>/…), or
    the key is of another fleet.
``id_range``
    a sequence number, frame or window id, or a track / SLAM id of 2^53 or more (beyond
    what a float64 holds exactly: nothing genuine gets there).
``bad_quaternion``
    a quaternion whose norm is not within 1e-3 of 1 (finiteness the codec checks).
``std_range``
    a standard deviation above 1e6 (SI units: m, rad, m/s; a std of 1e200 is no estimate).
    Zero is allowed (an exactly known state travels as one, codec "covariance on the wire").
``epoch_implausible``
    a session epoch more than ``max_time_gap_s`` ahead of the receiver's wall clock (an
    epoch is the sender's wall clock at start, zenvio.protocol.messages.new_epoch).
``stale_epoch``
    a message of an older epoch of a sender after a newer one was heard (its late
    messages after a restart).
``seq_jump``
    within one (sender, epoch, kind), a sequence number more than ``max_seq_jump``
    (10^6) away from the last accepted one. The first message of an epoch sets the
    baseline (a late joiner meets agents mid-run); a refused one never moves it, so one
    forged ``seq = 2^62`` cannot make later genuine messages look old. Should the baseline
    itself have been forged, ``rebase_after`` (3) consecutive refused messages that are
    consistent with each other (each within the bound of the one before) become the new
    baseline: the genuine stream re-establishes itself.
``time_implausible``
    a sensor time more than ``max_time_gap_s`` (1 hour) away from the receiver's clock:
    its own latest sensor time when it has one (an agent), otherwise the median of the
    other senders' latest accepted times (the hub: one forger does not move a median),
    otherwise the same sender's latest accepted time. Sensor times are seconds since each
    source's start (sources.base), so a fleet's clocks agree far better than that.

What this does not stop: a forger who picks a plausible newer epoch for another agent can
retire that agent's genuine epoch; only authorization of who may write which key (the
site's access control, issue #20 item 1) prevents that.
"""
from __future__ import annotations

import math
import statistics
import threading
import time
from dataclasses import dataclass

import numpy as np

from zenvio.protocol.codec import ProtocolError, _CovFactor
from zenvio.protocol.messages import HistoryWindow, Keyframe, StateSummary

ID_LIMIT = 2**53
QUATERNION_TOLERANCE = 1e-3
MAX_STD = 1e6
MAX_SEQ_JUMP = 10**6
MAX_TIME_GAP_S = 3600.0
REBASE_AFTER = 3

REASONS = ("sender_mismatch", "id_range", "bad_quaternion", "std_range", "epoch_implausible", "stale_epoch",
           "seq_jump", "time_implausible")

# The sequence number of each kind that has one, and its sensor times.
_SEQ = {"StateSummary": "seq", "Keyframe": "frame_id", "HistoryWindow": "window_id"}


class Implausible(ProtocolError):
    """A well-formed message whose sender or values cannot be true; ``reason`` in REASONS."""

    def __init__(self, message: str, reason: str):
        super().__init__(message, reason=reason)


# --------------------------------------------------------------------------- values


def _quats(q: np.ndarray, name: str) -> None:
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    if len(q) and not (np.abs(np.sqrt(np.einsum("ij,ij->i", q, q)) - 1.0) <= QUATERNION_TOLERANCE).all():
        raise Implausible(f"{name}: a quaternion's norm is not 1 (within {QUATERNION_TOLERANCE})", "bad_quaternion")


def _std(cov, name: str) -> None:
    if isinstance(cov, _CovFactor):  # the wire's standard deviations, without building P
        std = np.frombuffer(cov.std, "<f8")
    else:
        std = np.sqrt(np.clip(np.diagonal(np.asarray(cov, dtype=float)), 0.0, None))
    if len(std) and not (std <= MAX_STD).all():
        raise Implausible(f"{name}: a standard deviation above {MAX_STD:g}", "std_range")


def _ids(ids, name: str) -> None:
    ids = np.asarray(ids)
    if ids.size and not (np.abs(ids.astype(np.int64)) < ID_LIMIT).all():
        raise Implausible(f"{name}: an id of 2^53 or more", "id_range")


def check_values(msg) -> None:
    """Refuse (Implausible) a decoded message with values nothing genuine has: ids of 2^53
    or more, quaternions of norm off 1, standard deviations above 1e6. Messages of other
    kinds pass."""
    if isinstance(msg, StateSummary):
        kind, cov = "StateSummary", msg.__dict__["covariance"]  # the factor if never read
        _quats(msg.imu_state[:4], f"{kind}.imu_state")
        _quats(msg.clone_q_ItoG, f"{kind}.clone_q_ItoG")
        _std(cov, f"{kind}.covariance")
        _ids(msg.slam_ids, f"{kind}.slam_ids")
    elif isinstance(msg, Keyframe):
        kind = "Keyframe"
        _quats(msg.q_ItoG, f"{kind}.q_ItoG")
        _std(msg.pose_covariance, f"{kind}.pose_covariance")
        _ids(msg.track_ids, f"{kind}.track_ids")
    elif isinstance(msg, HistoryWindow):
        kind = "HistoryWindow"
        _quats(msg.clone_q_ItoG, f"{kind}.clone_q_ItoG")
        _std(msg.clone_covariance, f"{kind}.clone_covariance")
        _ids(msg.slam_ids, f"{kind}.slam_ids")
        _ids(msg.obs_track_ids, f"{kind}.obs_track_ids")
    else:
        return
    seq = getattr(msg, _SEQ[kind])
    if not 0 <= int(seq) < ID_LIMIT:
        raise Implausible(f"{kind}.{_SEQ[kind]}: {seq} is 2^53 or more", "id_range")


def check_sender(msg, member: str | None) -> None:
    """Refuse (sender_mismatch) a message whose body's agent id is not the key's ``member``
    (keys.parse_key(key).member; None: a hub key, whose messages name the hub instead)."""
    if member is None:
        return
    body = getattr(msg, "agent_id", None)
    if body is not None and body != member:
        raise Implausible(f"body says agent {body!r}, the key says {member!r}", "sender_mismatch")


def sensor_times(msg) -> tuple[float, ...]:
    """The sensor times a message states (empty for those without)."""
    if isinstance(msg, (StateSummary, Keyframe)):
        return (float(msg.t),)
    if isinstance(msg, HistoryWindow):
        return (float(msg.t_start), float(msg.t_end))
    return ()


# --------------------------------------------------------------------------- per sender


@dataclass
class _Stream:
    last: int
    alt: int | None = None  # the latest refused seq, and how many consistent ones led to it
    alt_n: int = 0


class SenderGuard:
    """Per sender: its current (newest) epoch, per (epoch, kind) the last accepted
    sequence number, and its latest accepted sensor time; see the module docstring for
    the rules. Thread-safe; one per receiver.

    ``admit(msg, member, own_t=None)`` runs every check (sender, values, epoch, sequence,
    time) and records the message as accepted, or raises Implausible and records nothing
    (but the evidence for a rebase). Going backwards in sequence (a duplicate, a
    reordering) is not refused here: the receivers already handle it their own way.
    """

    def __init__(self, max_seq_jump: int = MAX_SEQ_JUMP, max_time_gap_s: float = MAX_TIME_GAP_S,
                 rebase_after: int = REBASE_AFTER, wall_clock=time.time_ns):
        self.max_seq_jump, self.max_time_gap_s = int(max_seq_jump), float(max_time_gap_s)
        self.rebase_after = rebase_after
        self._wall = wall_clock
        self._lock = threading.Lock()
        self.epochs: dict[str, int] = {}                        # sender -> newest epoch heard
        self._streams: dict[tuple[str, int, str], _Stream] = {}  # (sender, epoch, kind)
        self._t: dict[str, float] = {}                          # sender -> latest accepted sensor time
        self.new_epochs: dict[str, int] = {}                    # sender -> epochs started after the first

    def epoch_of(self, sender: str) -> int | None:
        with self._lock:
            return self.epochs.get(sender)

    def admit(self, msg, member: str | None, own_t: float | None = None) -> None:
        check_sender(msg, member)
        check_values(msg)
        sender = getattr(msg, "agent_id", None)
        if sender is None or not hasattr(msg, "epoch"):
            return
        kind = type(msg).__name__
        epoch = int(msg.epoch)
        with self._lock:
            cur = self.epochs.get(sender)
            if cur is not None and epoch < cur:
                raise Implausible(f"{kind} of agent {sender} from epoch {epoch}, older than its {cur}", "stale_epoch")
            if epoch > 0 and (cur is None or epoch > cur) and \
                    epoch > self._wall() + int(self.max_time_gap_s * 1e9):
                raise Implausible(f"{kind} of agent {sender}: epoch {epoch} is in the future", "epoch_implausible")
            self._check_time(kind, sender, msg, own_t)
            stream = None
            if kind in _SEQ:
                seq = int(getattr(msg, _SEQ[kind]))
                stream = self._streams.get((sender, epoch, kind))
                if stream is not None and abs(seq - stream.last) > self.max_seq_jump:
                    if stream.alt is not None and 0 < seq - stream.alt <= self.max_seq_jump:
                        stream.alt, stream.alt_n = seq, stream.alt_n + 1
                    else:
                        stream.alt, stream.alt_n = seq, 1
                    if stream.alt_n < self.rebase_after:
                        raise Implausible(f"{kind} of agent {sender}: {_SEQ[kind]} {seq} jumps from {stream.last}",
                                          "seq_jump")
            # accepted: record
            if cur is not None and epoch > cur:
                self.new_epochs[sender] = self.new_epochs.get(sender, 0) + 1
                for k in [k for k in self._streams if k[0] == sender and k[1] != epoch]:
                    del self._streams[k]
            self.epochs[sender] = epoch
            if kind in _SEQ:
                if stream is None:
                    self._streams[(sender, epoch, kind)] = _Stream(seq)
                else:  # within the bound, or the rebase: the new baseline
                    stream.last = seq if stream.alt_n >= self.rebase_after else max(stream.last, seq)
                    stream.alt, stream.alt_n = None, 0
            ts = sensor_times(msg)
            if ts:
                self._t[sender] = max(ts)

    def _check_time(self, kind: str, sender: str, msg, own_t: float | None) -> None:
        ts = sensor_times(msg)
        if not ts:
            return
        if own_t is not None and math.isfinite(own_t):
            ref, what = float(own_t), "this receiver's latest sensor time"
        else:
            others = [t for s, t in self._t.items() if s != sender]
            if others:
                ref, what = statistics.median(others), "the fleet's (median of the other senders')"
            elif sender in self._t:
                ref, what = self._t[sender], "its own latest"
            else:
                return
        for t in ts:
            if abs(t - ref) > self.max_time_gap_s:
                raise Implausible(f"{kind} of agent {sender}: sensor time {t:.6g} s is more than "
                                  f"{self.max_time_gap_s:g} s from {what} ({ref:.6g} s)", "time_implausible")
