"""Drive one agent's estimator over its sensor stream, frame by frame.

The same stepping is used in-process (``zenvio run``) and inside the agent's Zenoh node,
so both give identical trajectories for a given input.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from zenvio.agent.variants import make_estimator
from zenvio.sensors import AgentSensors, Calibration, CameraFrame, ImuData, InitialState, PoseEstimates


@dataclass
class AgentRun:
    """The outcome of running one agent: estimates plus timing.

    frame_time_s (F,): compute time per frame (propagate + update), s;
    wall_s: total wall time; sim_duration_s: sensor time covered;
    frame_profile_s: per stage (zenvio.agent.fusion.cooperative.PROFILE_STAGES; a single
    agent: propagation, own_update) its seconds in each frame (F,);
    outside_frame_s: seconds spent outside the frames (a cooperative agent's receive, share).
    """

    agent_id: int
    variant: str
    estimates: PoseEstimates
    frame_time_s: np.ndarray
    wall_s: float
    sim_duration_s: float
    counters: dict = field(default_factory=dict)
    frame_profile_s: dict = field(default_factory=dict)
    outside_frame_s: dict = field(default_factory=dict)


class AgentPipeline:
    """Feeds IMU samples and camera frames to one estimator and keeps its pose history."""

    def __init__(self, variant: str, calibration: Calibration, initial: InitialState, options=None):
        self.variant = variant
        self.estimator = make_estimator(variant, calibration, initial, options)
        self._t: list[float] = []
        self._q: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._cov: list[np.ndarray] = []
        self.frame_time_s: list[float] = []
        self.frame_profile_s: dict[str, list[float]] = {"propagation": [], "own_update": []}
        self.counters: dict[str, float] = {}

    def process_frame(self, imu: ImuData, frame: CameraFrame) -> dict:
        """Feed ``imu`` (all samples after the previous frame up to ``frame.t``), then ``frame``.

        Returns the estimator's per-frame result as a dict plus ``compute_s``.
        """
        t0 = time.perf_counter()
        if len(imu):
            self.estimator.feed_imu_batch(imu.t, imu.gyro, imu.accel)
        t1 = time.perf_counter()
        result = self.estimator.feed_frame(frame)
        t2 = time.perf_counter()
        compute_s = t2 - t0
        self.frame_time_s.append(compute_s)
        prop_s = min(float(getattr(result, "propagate_s", 0.0)), t2 - t1)
        self.frame_profile_s["propagation"].append(t1 - t0 + prop_s)
        self.frame_profile_s["own_update"].append(t2 - t1 - prop_s)
        info = _as_dict(result)
        # A static initialization has no pose until the device has been still long enough.
        if info.get("initialized", True):
            t, q, p, cov = self.estimator.pose()
            self._t.append(float(t))
            self._q.append(np.asarray(q, dtype=float))
            self._p.append(np.asarray(p, dtype=float))
            self._cov.append(np.asarray(cov, dtype=float))
        for key, value in info.items():
            if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
                self.counters[key] = self.counters.get(key, 0.0) + float(value)
        info["compute_s"] = compute_s
        return info

    def __len__(self) -> int:
        """Number of poses recorded (frames processed since initialization)."""
        return len(self._t)

    def pose_at(self, k: int):
        """(t, q_ItoG (4,), p_IinG (3,), cov (6, 6)) after frame ``k`` (negative counts back)."""
        if not self._t:
            raise RuntimeError("no frame processed yet")
        return self._t[k], self._q[k], self._p[k], self._cov[k]

    def last_pose(self):
        """The pose after the latest frame, as ``pose_at``."""
        return self.pose_at(-1)

    def estimates(self) -> PoseEstimates:
        """All poses so far, one per processed frame."""
        if not self._t:
            return PoseEstimates(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 6, 6)))
        return PoseEstimates(
            np.asarray(self._t), np.stack(self._q), np.stack(self._p), np.stack(self._cov)
        )


def _as_dict(result) -> dict:
    if result is None:
        return {}
    if isinstance(result, dict):
        return dict(result)
    if hasattr(result, "__dataclass_fields__"):
        return {k: getattr(result, k) for k in result.__dataclass_fields__}
    return dict(vars(result))


def imu_slices(imu: ImuData, frame_times: np.ndarray):
    """Yield, per frame time, the IMU samples after the previous frame up to and at it."""
    ends = np.searchsorted(imu.t, frame_times, side="right")
    start = 0
    for end in ends:
        yield ImuData(imu.t[start:end], imu.gyro[start:end], imu.accel[start:end])
        start = max(start, end)


def run_agent(variant: str, sensors: AgentSensors, options=None, progress=None) -> AgentRun:
    """Run one agent's estimator over its whole stream, deterministically.

    progress: optional callable(frame_index, n_frames) for long runs.
    """
    pipeline = AgentPipeline(variant, sensors.calibration, sensors.initial, options)
    frames = sensors.frames
    frame_times = np.array([f.t for f in frames])
    wall0 = time.perf_counter()
    for k, (imu, frame) in enumerate(zip(imu_slices(sensors.imu, frame_times), frames)):
        pipeline.process_frame(imu, frame)
        if progress is not None:
            progress(k + 1, len(frames))
    wall_s = time.perf_counter() - wall0
    duration = float(frame_times[-1] - frame_times[0]) if len(frames) > 1 else 0.0
    return AgentRun(
        agent_id=sensors.agent_id,
        variant=variant,
        estimates=pipeline.estimates(),
        frame_time_s=np.asarray(pipeline.frame_time_s),
        wall_s=wall_s,
        sim_duration_s=duration,
        counters=pipeline.counters,
        frame_profile_s={k: np.asarray(v) for k, v in pipeline.frame_profile_s.items()},
    )
