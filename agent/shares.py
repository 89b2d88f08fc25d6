"""What an agent publishes: each wire message built in one place, from its estimator's state.

One key, one meaning, whatever the variant (keys ``zv/<fleet>/agent/<id>/{state,keyframe,window}``):

- ``StateSummary`` (``state_summary``): IMU state, window clones, SLAM features and their
  joint covariance (15 + 6K + 3S, that order) — CI-VIO §IV "robots communicate their state
  and covariance";
- ``Keyframe`` (``keyframe``): a frame's normalized keypoints, descriptors and track ids
  with the pose and its 6x6 covariance at that frame (§IV-C.2);
- ``HistoryWindow`` (``WindowRecorder.window``): clones of the sliding window newer than
  the previous window's, their joint (6K, 6K) covariance, the SLAM features, every
  observation at those clones (clone index, track id, normalized xy) and the IMU samples
  up to each clone — consecutive windows of one agent do not overlap and leave no frame out.

A cooperative agent's share (``AgentShare``: the summary, a keyframe and its whole sliding
window, ``make_share``) is handed over as it is in process; over Zenoh it travels as the
three messages above (the window from ``WindowPublisher``: only the clones not sent before,
then the keyframe, the summary last) and ``ShareAssembler`` rebuilds it on the far side.
Normalized coordinates come from the camera model's one undistortion
(zenvio.geometry.camera.undistort), the same the estimator updates with.
"""
from __future__ import annotations

import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.geometry.so3 import rot_to_quat
from zenvio.protocol.messages import AgentInfo, HistoryWindow, Keyframe, StateSummary
from zenvio.sensors import DESCRIPTOR_BYTES, ImuData


def _ns(t) -> np.ndarray:
    return np.rint(np.asarray(t, float) * 1e9).astype(np.int64)


def _cat(parts: list, empty_shape: tuple, dtype=float) -> np.ndarray:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(empty_shape, dtype)


# ====================================================================== the builders

def state_summary(agent_id, seq: int, st: sh.State, epoch: int = 0) -> StateSummary:
    """The estimator's state as a StateSummary (nothing changed): IMU state, clones, SLAM
    features and their joint covariance (calibration variables are not shared); epoch: the
    sender's session epoch (zenvio.protocol.messages.new_epoch; 0 in process)."""
    clones = st.clone_list()
    K = len(clones)
    slam = list(st.slam.values())
    imu = st.imu
    return StateSummary(
        agent_id=str(agent_id), seq=int(seq), t=float(st.t),
        imu_state=np.concatenate([rot_to_quat(imu.R_ItoG), imu.p_IinG, imu.v_IinG, imu.bg, imu.ba]),
        clone_t=np.array([c.t for c in clones]),
        clone_q_ItoG=np.array([rot_to_quat(c.R_ItoG) for c in clones]).reshape(K, 4),
        clone_p_IinG=np.array([c.p_IinG for c in clones]).reshape(K, 3),
        slam_ids=np.array([f.track_id for f in slam], dtype=np.int64),
        slam_p_FinG=np.array([f.p_FinG for f in slam]).reshape(-1, 3),
        covariance=sh.marginal_of(st, [st.imu_var] + [c.var for c in clones] + [f.var for f in slam]),
        epoch=int(epoch),
    )


def keyframe(agent_id, frame_id: int, pose: tuple, track_ids, xy_n, descriptors, epoch: int = 0) -> Keyframe:
    """A frame as a Keyframe: pose = (t, q_ItoG, p_IinG, 6x6 [dθ, dp] covariance) at the
    frame (the estimator's ``pose()``), xy_n (M, 2) normalized undistorted keypoints."""
    t, q, p, cov = pose
    return Keyframe(str(agent_id), int(frame_id), float(t), np.asarray(q, float), np.asarray(p, float),
                    np.asarray(cov, float), np.asarray(track_ids, np.int64), np.asarray(xy_n, float).reshape(-1, 2),
                    np.asarray(descriptors, np.uint8).reshape(-1, DESCRIPTOR_BYTES), int(epoch))


class WindowRecorder:
    """What a window carries beside the state: per clone (by its time) the frame's
    observations (track ids, normalized xy) and the IMU samples after the previous frame up
    to it. Entries live while their clone is in the state (``record`` prunes the others)."""

    def __init__(self):
        self._obs: dict[float, tuple[np.ndarray, np.ndarray, ImuData]] = {}

    def record(self, st: sh.State, track_ids, xy_n, imu: ImuData) -> None:
        """After a frame: its observations belong to the newest clone."""
        t_new = next(reversed(st.clones))
        self._obs[t_new] = (np.asarray(track_ids, np.int64), np.asarray(xy_n, float).reshape(-1, 2), imu)
        for t in [t for t in self._obs if t not in st.clones]:
            del self._obs[t]

    def window(self, agent_id, window_id: int, st: sh.State, epoch: int = 0) -> HistoryWindow:
        """The state's whole sliding window as a HistoryWindow (t_start = its first clone)."""
        clones = st.clone_list()
        K = len(clones)
        slam = list(st.slam.values())
        oc, oi, ox, it, ig, ia = [], [], [], [], [], []
        for k, c in enumerate(clones):
            got = self._obs.get(c.t)
            if got is None:
                continue
            ids, xy, imu = got
            oc.append(np.full(len(ids), k, np.int64))
            oi.append(ids)
            ox.append(xy)
            it.append(imu.t)
            ig.append(imu.gyro)
            ia.append(imu.accel)
        return HistoryWindow(
            agent_id=str(agent_id), window_id=int(window_id),
            t_start=float(clones[0].t) if K else float(st.t), t_end=float(clones[-1].t) if K else float(st.t),
            clone_t=np.array([c.t for c in clones]),
            clone_q_ItoG=np.array([rot_to_quat(c.R_ItoG) for c in clones]).reshape(K, 4),
            clone_p_IinG=np.array([c.p_IinG for c in clones]).reshape(K, 3),
            clone_covariance=sh.marginal_of(st, [c.var for c in clones]),
            slam_ids=np.array([f.track_id for f in slam], dtype=np.int64),
            slam_p_FinG=np.array([f.p_FinG for f in slam]).reshape(-1, 3),
            obs_clone=_cat(oc, (0,), np.int64), obs_track_ids=_cat(oi, (0,), np.int64), obs_uv=_cat(ox, (0, 2)),
            imu_t=_cat(it, (0,)), imu_gyro=_cat(ig, (0, 3)), imu_accel=_cat(ia, (0, 3)), epoch=int(epoch))


def new_clones_window(window: HistoryWindow, after_t: float | None, window_id: int) -> HistoryWindow:
    """The part of a sliding window with clones newer than ``after_t`` (all if None): those
    clones, their (6k, 6k) covariance block, their observations (re-indexed) and the IMU
    after ``after_t``; t_start = after_t (or just before the first clone)."""
    ct = _ns(window.clone_t)
    new = np.flatnonzero(ct > _ns(after_t)) if after_t is not None else np.arange(len(ct))
    remap = np.full(len(ct), -1, np.int64)
    remap[new] = np.arange(len(new))
    keep = remap[window.obs_clone] >= 0 if len(window.obs_clone) else np.zeros(0, bool)
    cols = (6 * new[:, None] + np.arange(6)[None, :]).ravel()
    t_start = float(after_t) if after_t is not None else (float(window.clone_t[0]) - 1e-9 if len(ct) else window.t_start)
    imu = _ns(window.imu_t) > _ns(after_t) if after_t is not None else np.ones(len(window.imu_t), bool)
    return HistoryWindow(
        window.agent_id, int(window_id), t_start, float(window.clone_t[-1]) if len(ct) else window.t_end,
        window.clone_t[new], window.clone_q_ItoG[new], window.clone_p_IinG[new],
        window.clone_covariance[np.ix_(cols, cols)], window.slam_ids, window.slam_p_FinG,
        remap[window.obs_clone[keep]] if len(keep) else np.zeros(0, np.int64),
        window.obs_track_ids[keep] if len(keep) else np.zeros(0, np.int64),
        window.obs_uv[keep] if len(keep) else np.zeros((0, 2)),
        window.imu_t[imu], window.imu_gyro[imu], window.imu_accel[imu], epoch=window.epoch)


class WindowPublisher:
    """An agent's sequence of windows on the window key: ids 0, 1, 2, ... (consecutive, so a
    receiver sees a gap), each with the clones newer than the last one published.

    ``due``: every ``period_s`` of sensor time (0: only when asked), before an unpublished
    clone would leave the sliding window (the estimator marginalizes its oldest clone once
    it holds more than ``num_clones``: no frame is left out), and on the last frame.
    """

    def __init__(self, agent_id, period_s: float = 0.0):
        self.agent_id = str(agent_id)
        self.period_s = float(period_s)
        self.next_id = 0
        self.published_t: float | None = None
        self._start_t: float | None = None

    def due(self, st: sh.State, num_clones: int, last: bool = False) -> bool:
        if not st.clones:
            return False
        newest = next(reversed(st.clones))
        if self._start_t is None:
            self._start_t = newest
        if last or (self.period_s > 0 and newest - self._start_t >= self.period_s - 1e-9):
            return True
        oldest = next(iter(st.clones))
        unpublished = self.published_t is None or _ns(oldest) > _ns(self.published_t)
        return unpublished and len(st.clones) >= num_clones

    def take(self, sliding: HistoryWindow) -> HistoryWindow | None:
        """The next window: the clones of ``sliding`` (the state's whole window, as
        ``WindowRecorder.window`` or a share gives it) newer than the last one published;
        None when there is none."""
        w = new_clones_window(sliding, self.published_t, self.next_id)
        if not len(w.clone_t):
            return None
        self.next_id += 1
        self.published_t = self._start_t = float(w.clone_t[-1])
        return w


# ====================================================================== the cooperative share

@dataclass
class AgentShare:
    """One agent's shared information after one of its frames (seq = its frame index)."""

    agent_id: int
    seq: int
    t: float
    summary: StateSummary
    keyframe: Keyframe | None
    window: HistoryWindow
    epoch: int = 0  # the sender's session epoch (0 in process)

    def window_track(self, track_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(clone indices (M,), xy_n (M, 2)) of one of this agent's tracks in its window."""
        sel = self.window.obs_track_ids == track_id
        return self.window.obs_clone[sel], self.window.obs_uv[sel]


def make_share(agent_id: int, seq: int, st: sh.State, recorder: WindowRecorder, kf: Keyframe | None,
               epoch: int = 0) -> AgentShare:
    """The share of a State: its summary, the keyframe given, and its whole sliding window."""
    return AgentShare(agent_id, seq, float(st.t), state_summary(agent_id, seq, st, epoch), kf,
                      recorder.window(agent_id, seq, st, epoch), epoch)


class ShareAssembler:
    """The receiving half of a share over Zenoh: assembles each peer's (summary, keyframe,
    windows) into AgentShares and keeps them until due.

    Keeps each peer's observations per clone time from its windows, and on a summary rebuilds
    the full AgentShare as ``make_share`` builds it: clones and their covariance block from the
    summary, the observations at those clones from the windows received. Incomplete shares:

    * summary lost: nothing of that seq is handed over (its observations stay cached and join
      the next summary's share; its keyframe rides with the next share that has none);
    * window lost (or late): the share goes out with no observations at those clones (fewer
      common-feature rows; the update stays consistent, it only sees less);
    * keyframe lost: the share goes out without one (no association from that frame);
    * a summary older than one already handed over (reordering) is dropped.

    Per peer, everything is kept per session epoch (zenvio.protocol.messages.new_epoch): a
    message of a newer epoch (the peer restarted: seq and ids from 0 again) starts that
    peer afresh; one of an older epoch after a newer one is dropped (``stale_epoch_messages``).
    The node's zenvio.protocol.plausibility.SenderGuard refuses those before they get here;
    this keeps the assembler right on its own.

    Thread use: the on_* methods run on the node's worker thread; take_due /
    wait_for_progress / calibration on the estimator thread. keep_s: how long (sensor time)
    a peer's per-clone observations are kept for rebuilding its windows.
    """

    def __init__(self, own_id: str, keep_s: float = 10.0):
        self.own_id, self.keep_s = str(own_id), keep_s
        self.cond = threading.Condition()
        self.counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.stats: dict[str, int] = defaultdict(int)
        self._calibrations: dict[int, object] = {}
        self._obs: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = defaultdict(dict)  # clone ns -> (ids, xy)
        self._kf: dict[int, dict[int, Keyframe]] = defaultdict(dict)
        self._ready: dict[int, deque] = defaultdict(deque)
        self._last_seq: dict[int, int] = {}
        self._epoch: dict[int, int] = {}  # agent -> its current session epoch
        self._runs: dict[int, int] = {}   # agent -> epochs seen (1 = its first run)
        self.progress: dict[str, float] = {}  # agent id -> latest sensor time heard from it

    # -------------------------------------------------------------- worker thread
    def _current(self, a: int, epoch: int) -> bool:
        """Under the lock: False for a message of an older epoch than agent a's current one;
        a newer epoch starts a afresh (its ids restart)."""
        cur = self._epoch.get(a)
        if cur is not None and epoch < cur:
            self.stats["stale_epoch_messages"] += 1
            return False
        if cur is None or epoch > cur:
            if cur is not None:
                self._last_seq.pop(a, None)
                self._kf[a].clear()
                self._obs[a].clear()
                self.progress.pop(str(a), None)
                self.stats["new_epochs"] += 1
            self._epoch[a] = int(epoch)
            self._runs[a] = self._runs.get(a, 0) + 1
        return True

    def _heard(self, agent: str, kind: str, t: float) -> None:
        self.counts[agent][kind] += 1
        if t > self.progress.get(agent, -np.inf):
            self.progress[agent] = float(t)
        self.cond.notify_all()

    def on_info(self, msg: AgentInfo) -> None:
        with self.cond:
            self.counts[msg.agent_id]["AgentInfo"] += 1
            if msg.role == "agent" and msg.calibration is not None:
                try:
                    self._calibrations[int(msg.agent_id)] = msg.calibration
                except ValueError:
                    self.stats["info_non_numeric_id"] += 1

    def on_merge(self, msg) -> None:
        with self.cond:
            self.counts[msg.hub_id]["MergeResult"] += 1

    def on_membership(self, role, member_id, joined) -> None:
        if role == "agent" and not joined:
            with self.cond:
                self.cond.notify_all()  # a waiting estimator thread stops waiting for it

    def on_window(self, w: HistoryWindow) -> None:
        a = int(w.agent_id)
        with self.cond:
            if not self._current(a, w.epoch):
                return
            self._heard(w.agent_id, "HistoryWindow", w.t_end)
            obs = self._obs[a]
            ct = _ns(w.clone_t)
            for k, t in enumerate(ct.tolist()):
                sel = w.obs_clone == k
                obs[t] = (w.obs_track_ids[sel], w.obs_uv[sel])
            if len(ct):
                old = int(ct.max() - self.keep_s * 1e9)
                for t in [t for t in obs if t < old]:
                    del obs[t]

    def on_keyframe(self, kf: Keyframe) -> None:
        a = int(kf.agent_id)
        with self.cond:
            if not self._current(a, kf.epoch):
                return
            self._heard(kf.agent_id, "Keyframe", kf.t)
            if kf.frame_id > self._last_seq.get(a, -1):
                self._kf[a][int(kf.frame_id)] = kf
            else:
                self.stats["late_keyframes"] += 1  # after its summary: that share went without it

    def on_state(self, s: StateSummary) -> None:
        a = int(s.agent_id)
        with self.cond:
            if not self._current(a, s.epoch):
                return
            self._heard(s.agent_id, "StateSummary", s.t)
            if s.seq <= self._last_seq.get(a, -1):
                self.stats["stale_summaries"] += 1
                return
            self._last_seq[a] = int(s.seq)
            K = len(s.clone_t)
            obs = self._obs[a]
            oc, oi, ox = [], [], []
            missing = 0
            for k, t in enumerate(_ns(s.clone_t).tolist()):
                got = obs.get(t)
                if got is None:
                    missing += 1
                    continue
                oc.append(np.full(len(got[0]), k, np.int64)); oi.append(got[0]); ox.append(got[1])
            P = s.covariance  # built from the wire factor here, off the estimator thread
            window = HistoryWindow(
                s.agent_id, int(s.seq), float(s.clone_t[0]) if K else s.t, float(s.clone_t[-1]) if K else s.t,
                s.clone_t, s.clone_q_ItoG, s.clone_p_IinG, P[15:15 + 6 * K, 15:15 + 6 * K],
                s.slam_ids, s.slam_p_FinG,
                np.concatenate(oc) if oc else np.zeros(0, np.int64),
                np.concatenate(oi).astype(np.int64) if oi else np.zeros(0, np.int64),
                np.concatenate(ox) if ox else np.zeros((0, 2)),
                np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), epoch=s.epoch)
            kfs = self._kf[a]
            kf = kfs.pop(int(s.seq), None)
            older = sorted(q for q in kfs if q < s.seq)
            if kf is None and older:
                kf = kfs[older[-1]]  # an orphan (its summary was lost): rides with this share
                self.stats["orphan_keyframes_attached"] += 1
            for q in older:
                del kfs[q]
            self.stats["shares_assembled"] += 1
            self.stats[f"shares_assembled_from_{a}"] += 1
            self.stats[f"shares_assembled_from_{a}_run{self._runs[a]}"] += 1
            self.stats["shares_without_keyframe"] += kf is None
            self.stats["share_clones_without_observations"] += missing
            self.stats["share_clones"] += K
            self._ready[a].append(AgentShare(a, int(s.seq), float(s.t), s, kf, window, int(s.epoch)))

    # -------------------------------------------------------------- estimator thread
    def take_due(self, t_frame: float, delay_s: float) -> list:
        """Shares due before the frame at sensor time t_frame (share.t + delay <= t_frame,
        share.t < t_frame), oldest first per agent."""
        out = []
        with self.cond:
            for a, q in self._ready.items():
                while q and q[0].t + delay_s <= t_frame + 1e-6 and q[0].t < t_frame - 1e-6:
                    out.append(q.popleft())
        return out

    def calibration(self, agent: int):
        with self.cond:
            return self._calibrations.get(agent)

    def wait_for_progress(self, peers: set[str], t_min: float, timeout_s: float, stop: threading.Event,
                          alive=None) -> set[str]:
        """Block until every peer in ``peers`` has been heard at sensor time >= t_min (or it
        left: ``alive()`` no longer lists it), at most timeout_s; returns the laggards."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                alive_now = alive() if alive is not None else peers
                late = {p for p in peers if p in alive_now and self.progress.get(p, -np.inf) < t_min}
                left = deadline - time.monotonic()
                if not late or left <= 0 or stop.is_set():
                    return late
                self.cond.wait(min(left, 0.05))

    def snapshot_counts(self) -> dict:
        with self.cond:
            return {a: dict(c) for a, c in self.counts.items()}

    def stats_report(self) -> dict:
        with self.cond:
            return dict(self.stats)
