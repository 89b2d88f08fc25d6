"""What an agent shares after each frame, in the wire dataclasses of zenvio.protocol.messages.

In-process the fleet hands these objects over directly; the Zenoh node can carry the same
objects unchanged (keys ``zv/<fleet>/agent/<id>/{state,keyframe,window}``):

- ``StateSummary``: IMU state, window clones, SLAM features and their covariance
  (15 + 6K + 3S, that order) — CI-VIO §IV "robots communicate their state and covariance";
- ``Keyframe``: the latest frame's normalized keypoints, descriptors and track ids (§IV-C.2);
- ``HistoryWindow`` of the current sliding window: clone poses, their (6K, 6K) covariance
  and every observation at those clones (clone index, track id, normalized xy) — the
  "history of measurements" a matched feature's common update needs (Fig. 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenvio.geometry.so3 import rot_to_quat
from zenvio.protocol.messages import HistoryWindow, Keyframe, StateSummary


@dataclass
class AgentShare:
    """One agent's shared information after one of its frames (seq = its frame index)."""

    agent_id: int
    seq: int
    t: float
    summary: StateSummary
    keyframe: Keyframe | None
    window: HistoryWindow

    def window_track(self, track_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(clone indices (M,), xy_n (M, 2)) of one of this agent's tracks in its window."""
        sel = self.window.obs_track_ids == track_id
        return self.window.obs_clone[sel], self.window.obs_uv[sel]


def make_share(agent_id: int, seq: int, st, window_obs: dict, keyframe: Keyframe | None) -> AgentShare:
    """Build the share from an estimator State ``st``.

    window_obs: clone time -> (track_ids (N,), xy_n (N, 2)) of the frames this agent
    observed, at least those whose clones are in ``st.clones``.
    """
    clones = st.clone_list()
    K = len(clones)
    clone_t = np.array([c.t for c in clones])
    clone_q = np.array([rot_to_quat(c.R_ItoG) for c in clones]).reshape(K, 4)
    clone_p = np.array([c.p_IinG for c in clones]).reshape(K, 3)
    slam = list(st.slam.values())
    order = [st.imu_var] + [c.var for c in clones] + [f.var for f in slam]
    cols = st.cols(order)
    cov = st.P[np.ix_(cols, cols)]
    imu = st.imu
    summary = StateSummary(
        agent_id=str(agent_id), seq=seq, t=float(st.t),
        imu_state=np.concatenate([rot_to_quat(imu.R_ItoG), imu.p_IinG, imu.v_IinG, imu.bg, imu.ba]),
        clone_t=clone_t, clone_q_ItoG=clone_q, clone_p_IinG=clone_p,
        slam_ids=np.array([f.track_id for f in slam], dtype=np.int64),
        slam_p_FinG=np.array([f.p_FinG for f in slam]).reshape(-1, 3),
        covariance=cov,
    )
    obs_clone, obs_ids, obs_xy = [], [], []
    for k, t in enumerate(clone_t.tolist()):
        got = window_obs.get(t)
        if got is None:
            continue
        ids, xy = got
        obs_clone.append(np.full(len(ids), k, dtype=np.int64))
        obs_ids.append(np.asarray(ids, dtype=np.int64))
        obs_xy.append(np.asarray(xy, dtype=float).reshape(-1, 2))
    cc = cov[15:15 + 6 * K, 15:15 + 6 * K]
    window = HistoryWindow(
        agent_id=str(agent_id), window_id=seq,
        t_start=float(clone_t[0]) if K else float(st.t), t_end=float(clone_t[-1]) if K else float(st.t),
        clone_t=clone_t, clone_q_ItoG=clone_q, clone_p_IinG=clone_p, clone_covariance=cc,
        slam_ids=summary.slam_ids, slam_p_FinG=summary.slam_p_FinG,
        obs_clone=np.concatenate(obs_clone) if obs_clone else np.zeros(0, np.int64),
        obs_track_ids=np.concatenate(obs_ids) if obs_ids else np.zeros(0, np.int64),
        obs_uv=np.concatenate(obs_xy) if obs_xy else np.zeros((0, 2)),
        imu_t=np.zeros(0), imu_gyro=np.zeros((0, 3)), imu_accel=np.zeros((0, 3)),
    )
    return AgentShare(agent_id, seq, float(st.t), summary, keyframe, window)
