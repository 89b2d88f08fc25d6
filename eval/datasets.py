"""Ground truth of real datasets in ASL's folder layout (EuRoC, TUM-VI), for evaluation only.

ARCHITECTURE.md "Floors": only sim/ and eval/ read ground truth; zenvio.sources reads a
dataset's sensors, this module its truth. Files, tried in this order::

    mav0/state_groundtruth_estimate0/data.csv   EuRoC: #timestamp [ns], p_RS_R_x,y,z [m],
        q_RS_w,x,y,z, v_RS_R_x,y,z [m/s], b_w_RS_S_x,y,z [rad/s], b_a_RS_S_x,y,z [m/s^2]
    mav0/mocap0/data.csv                        TUM-VI: #timestamp [ns], p_RS_R_x,y,z, q_RS_w,x,y,z

Both give the IMU (S) in the dataset's world (R = W) on the IMU's clock. Quaternions are
written w first there and converted to zenvio's xyzw here.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from zenvio.sim.types import AgentTruth
from zenvio.sources.asl import csv_rows, resolve_mav0, stamp

# A quaternion this far from unit length is a wrong file, not rounding (as zenvio.eval.tum).
_QUAT_NORM_TOL = 1e-2
_FILES = (("state_groundtruth_estimate0", 17), ("mocap0", 8))


@dataclass
class DatasetTruth:
    """A dataset's true IMU trajectory in its own world frame W.

    t_ns (N,) int64 on the dataset's clock; q_ItoW (N, 4) xyzw; p_IinW (N, 3) m;
    v_IinW (N, 3) m/s, bg (N, 3) rad/s, ba (N, 3) m/s^2 (NaN where the file has none:
    TUM-VI's mocap0). source: the file read.
    """

    t_ns: np.ndarray
    q_ItoW: np.ndarray
    p_IinW: np.ndarray
    v_IinW: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    source: Path

    def __len__(self) -> int:
        return len(self.t_ns)


def _read_csv(path: Path, n_cols: int) -> DatasetTruth:
    t_ns, rows = [], []
    prev, prev_line = None, 0
    columns = "timestamp [ns], p_RS_R xyz, q_RS wxyz" + (", v, b_w, b_a" if n_cols == 17 else "")
    for lineno, fields in csv_rows(path, n_cols, columns, extra_ok=True):
        t = stamp(fields[0], path, lineno)
        try:
            vals = [float(f) for f in fields[1:]]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value in {','.join(fields)[:80]!r}") from None
        if not all(np.isfinite(vals)):
            raise ValueError(f"{path}:{lineno}: non-finite value (nan/inf)")
        qn = float(np.linalg.norm(vals[3:7]))
        if abs(qn - 1.0) > _QUAT_NORM_TOL:
            raise ValueError(f"{path}:{lineno}: quaternion (qw qx qy qz) has norm {qn:.4g}, expected 1")
        if prev is not None and t <= prev:
            raise ValueError(f"{path}:{lineno}: timestamp {t} is not after line {prev_line}'s {prev} "
                             f"(rows must be sorted by strictly increasing time)")
        prev, prev_line = t, lineno
        t_ns.append(t)
        rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no poses (empty file or only comments)")
    a = np.asarray(rows, dtype=float)
    q_wxyz = a[:, 3:7] / np.linalg.norm(a[:, 3:7], axis=1, keepdims=True)
    nan = np.full((len(a), 3), np.nan)
    extra = n_cols == 17
    return DatasetTruth(np.asarray(t_ns, dtype=np.int64), np.ascontiguousarray(q_wxyz[:, [1, 2, 3, 0]]),
                        a[:, 0:3].copy(), a[:, 7:10].copy() if extra else nan,
                        a[:, 10:13].copy() if extra else nan.copy(), a[:, 13:16].copy() if extra else nan.copy(),
                        path)


def read_asl_truth(path: str | Path) -> DatasetTruth | None:
    """The ground truth of an ASL dataset (root holding mav0/, or mav0 itself), None if it
    has none. state_groundtruth_estimate0 is preferred to mocap0 (it has v and biases).

    Raises FileNotFoundError if ``path`` is not a dataset folder, ValueError naming file and
    line for a malformed row, a far-from-unit quaternion or a time not after the previous row's.
    """
    if Path(path).suffix.lower() == ".mcap":  # an MCAP source (zenvio.sources.mcap_bag): no ASL truth
        return None
    mav0 = resolve_mav0(path)
    for folder, n_cols in _FILES:
        f = mav0 / folder / "data.csv"
        if f.is_file():
            return _read_csv(f, n_cols)
    return None


def own_frame_transform(q_ItoW: np.ndarray, p_IinW: np.ndarray) -> np.ndarray:
    """T_ownToWorld (4, 4) of an own frame started at pose (q_ItoW xyzw, p_IinW): that pose
    with roll and pitch removed, yaw and position kept; yaw = atan2(R[1, 0], R[0, 0]), the
    heading of the IMU's x axis, exactly as the simulator's own frames (zenvio.sim.simulate)."""
    R = Rotation.from_quat(q_ItoW).as_matrix()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", np.arctan2(R[1, 0], R[0, 0])).as_matrix()
    T[:3, 3] = p_IinW
    return T


def truth_in_own_frame(truth: DatasetTruth, t0_ns: int, t_start: float, agent_id: int) -> AgentTruth:
    """The truth as zenvio's own-frame mode sees it: an AgentTruth for ``agent_id``.

    t (N,) s since t0_ns (the source's t0, zenvio.sources); the own frame is the true pose
    at t_start (s since t0_ns; slerp / linear between samples) with yaw and position zeroed
    (ARCHITECTURE.md "Frames, time and ground truth"); every sample maps into it (biases,
    body-frame, stay), and T_ownToWorld maps it back into the dataset's world.
    Gravity-aligned as far as the dataset's world z is vertical. Raises ValueError if
    t_start is outside the truth.
    """
    t = (np.asarray(truth.t_ns, dtype=np.int64) - int(t0_ns)) * 1e-9
    if not t[0] <= t_start <= t[-1]:
        raise ValueError(f"{truth.source}: t_start {t_start:.6f} s is outside the ground truth's "
                         f"{t[0]:.6f} .. {t[-1]:.6f} s (since t0_ns = {t0_ns})")
    R_all = Rotation.from_quat(truth.q_ItoW)
    if len(t) == 1:
        R0, p0 = R_all[0], truth.p_IinW[0]
    else:
        R0 = Slerp(t, R_all)([t_start])[0]
        p0 = np.array([np.interp(t_start, t, truth.p_IinW[:, k]) for k in range(3)])
    # the frame the estimator defines when it starts itself (a dataset has no initial state):
    # gravity_aligned_rotation's yaw rule -- the heading of the IMU's x axis, of its y axis when x
    # is near vertical (EuRoC's IMU: x up; the sim's own_frame_transform would differ by ~90 deg)
    T = np.eye(4)
    T[:3, :3] = _estimator_own_rotation(R0.as_matrix())
    T[:3, 3] = p0
    R_wo = T[:3, :3]
    # Row vectors: x_own = R_wo^T (x_W - p0) is x_W - p0 times R_wo.
    return AgentTruth(
        agent_id=agent_id, t=t, q_ItoG=(Rotation.from_matrix(R_wo.T) * R_all).as_quat(),
        p_IinG=(truth.p_IinW - T[:3, 3]) @ R_wo, v_IinG=truth.v_IinW @ R_wo,
        bg=truth.bg.copy(), ba=truth.ba.copy(), T_ownToWorld=T)


def _estimator_own_rotation(R_ItoW: np.ndarray) -> np.ndarray:
    """R_ownToWorld (3, 3), a yaw, of the frame a self-initialized estimator starts in at the
    true orientation R_ItoW: gravity along z and the yaw rule of the estimator's
    gravity_aligned_rotation (zenvio.agent.estimator.static_init; eval may not import the
    estimator, so the rule is repeated here): G's x axis is the horizontal projection of
    the IMU's x axis, or of its y axis when x is within ~26 deg of vertical."""
    z = R_ItoW.T @ np.array([0.0, 0.0, 1.0])            # up, in I
    e = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = e - z * (e @ z)
    x /= np.linalg.norm(x)
    R_GtoI = np.stack([x, np.cross(z, x), z], axis=1)
    return R_ItoW @ R_GtoI                              # R_ownToWorld = R_ItoW R_ItoG^T


def agent_truth_from(truth: AgentTruth, t_start: float) -> AgentTruth:
    """A simulated agent's truth in the own frame of an estimator that started itself at
    ``t_start`` (s, the truth's clock): the true pose then with position and yaw zeroed by
    the estimator's rule (_estimator_own_rotation), every sample mapped into it;
    T_ownToWorld composes with the truth's own. Samples before t_start stay (ATE is taken
    over the estimates' times). Raises ValueError if t_start is outside the truth."""
    t = np.asarray(truth.t, dtype=float)
    if not t[0] <= t_start <= t[-1]:
        raise ValueError(f"t_start {t_start:.6f} s is outside the truth's {t[0]:.6f} .. {t[-1]:.6f} s")
    R_all = Rotation.from_quat(truth.q_ItoG)
    R0 = Slerp(t, R_all)([t_start])[0] if len(t) > 1 else R_all[0]
    p0 = np.array([np.interp(t_start, t, truth.p_IinG[:, k]) for k in range(3)])
    T = np.eye(4)
    T[:3, :3] = _estimator_own_rotation(R0.as_matrix())
    T[:3, 3] = p0
    R_wo = T[:3, :3]
    return AgentTruth(agent_id=truth.agent_id, t=t.copy(), q_ItoG=(Rotation.from_matrix(R_wo.T) * R_all).as_quat(),
                      p_IinG=(truth.p_IinG - T[:3, 3]) @ R_wo, v_IinG=truth.v_IinG @ R_wo, bg=truth.bg.copy(),
                      ba=truth.ba.copy(), T_ownToWorld=np.asarray(truth.T_ownToWorld) @ T)
