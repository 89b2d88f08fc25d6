"""zenvio's wire messages as dataclasses (the schemas: protocol/proto/messages.proto).

What every sender fills and every receiver reads; encoding, decoding and their checks are
in zenvio.protocol.codec. Arrays are numpy, times float seconds, frames spelled in the
field names (ARCHITECTURE.md "Conventions").
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from zenvio.sensors import DESCRIPTOR_BYTES, Calibration, CameraFrame, ImuData, InitialState


def new_epoch() -> int:
    """A session epoch: picked once when an agent process starts, carried in its AgentInfo
    and every StateSummary, Keyframe and HistoryWindow. The wall clock in ns since 1970
    (a uint64, never 0, larger after a restart), so that receivers keep sequence numbers per
    (agent, epoch) and tell a restarted agent's new run from its old one."""
    return max(1, time.time_ns())


@dataclass
class AgentInfo:
    """Identity and sensor models of an agent (or the hub, role="hub")."""

    agent_id: str
    role: str = "agent"
    software_version: str = ""
    capabilities: list[str] = field(default_factory=list)
    calibration: Calibration | None = None
    variant: str = ""
    frame_mode: str = "shared"
    epoch: int = 0  # the sender's session epoch (new_epoch); 0: unknown (schema < 4)


@dataclass
class StateSummary:
    """Filter state: t s; imu_state (16,) = q_ItoG, p_IinG, v_IinG, bg, ba;
    clone_t (K,) s, clone_q_ItoG (K, 4), clone_p_IinG (K, 3); slam_ids (S,),
    slam_p_FinG (S, 3); covariance (15+6K+3S, 15+6K+3S) in that order."""

    agent_id: str
    seq: int
    t: float
    imu_state: np.ndarray
    clone_t: np.ndarray
    clone_q_ItoG: np.ndarray
    clone_p_IinG: np.ndarray
    slam_ids: np.ndarray
    slam_p_FinG: np.ndarray
    covariance: np.ndarray
    epoch: int = 0  # the sender's session epoch (new_epoch); 0: unknown (schema < 4)

    @property
    def dim(self) -> int:
        return 15 + 6 * len(self.clone_t) + 3 * len(self.slam_ids)


def _get_state_cov(self: StateSummary) -> np.ndarray:
    # Stored under the field's own name in __dict__ (the property, a data descriptor, wins
    # the lookup), so vars(msg) / msg.__dict__ keep exactly the dataclass fields.
    v = self.__dict__["covariance"]
    if not isinstance(v, np.ndarray):  # the codec's wire factor (codec._CovFactor): build P once
        v = self.__dict__["covariance"] = v.matrix()
    return v


def _set_state_cov(self: StateSummary, value) -> None:
    self.__dict__["covariance"] = value


# Installed after @dataclass so that the dataclass sees a plain required field.
StateSummary.covariance = property(_get_state_cov, _set_state_cov,
                                   doc="(dim, dim) joint covariance; built from the wire factor on first read")


@dataclass
class Keyframe:
    """t s; q_ItoG (4,), p_IinG (3,), pose_covariance (6, 6) [dtheta, dp]; track_ids (M,),
    keypoints (M, 2) normalized image coordinates, descriptors (M, 32) uint8."""

    agent_id: str
    frame_id: int
    t: float
    q_ItoG: np.ndarray
    p_IinG: np.ndarray
    pose_covariance: np.ndarray
    track_ids: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    epoch: int = 0  # the sender's session epoch (new_epoch); 0: unknown (schema < 4)


@dataclass
class HistoryWindow:
    """Clones in (t_start, t_end] with their (6K, 6K) covariance, SLAM features,
    observations (clone index, track id, normalized uv, optional descriptors), IMU."""

    agent_id: str
    window_id: int
    t_start: float
    t_end: float
    clone_t: np.ndarray
    clone_q_ItoG: np.ndarray
    clone_p_IinG: np.ndarray
    clone_covariance: np.ndarray
    slam_ids: np.ndarray
    slam_p_FinG: np.ndarray
    obs_clone: np.ndarray
    obs_track_ids: np.ndarray
    obs_uv: np.ndarray
    imu_t: np.ndarray
    imu_gyro: np.ndarray
    imu_accel: np.ndarray
    obs_descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, DESCRIPTOR_BYTES), np.uint8))
    epoch: int = 0  # the sender's session epoch (new_epoch); 0: unknown (schema < 4)


@dataclass
class AgentTransform:
    """q_AtoRoot (4,), p_AinRoot (3,), covariance (6, 6) [dtheta, dp]."""

    agent_id: str
    q_AtoRoot: np.ndarray
    p_AinRoot: np.ndarray
    covariance: np.ndarray


@dataclass
class SessionAnchor:
    """T_AtoSession at the agent's newest merged keyframe (time t s): q_AtoSession (4,) xyzw,
    p_AinSession (3,) m, covariance (6, 6) [dtheta, dp]; epoch: the agent's session epoch."""

    agent_id: str
    t: float
    q_AtoSession: np.ndarray
    p_AinSession: np.ndarray
    covariance: np.ndarray
    epoch: int = 0


@dataclass
class MergeResult:
    hub_id: str
    seq: int
    t: float
    root_agent: str
    transforms: list[AgentTransform]
    iterations: int = 0
    constraint_dim: int = 0
    common_features: int = 0
    solve_time_s: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)
    anchors: list[SessionAnchor] = field(default_factory=list)


@dataclass
class FeatureHistoryRequest:
    """track_ids (T,) of the answering agent (empty = all) seen in [t_start, t_end] s."""

    requester_id: str
    request_id: int
    track_ids: np.ndarray
    t_start: float
    t_end: float


@dataclass
class FeatureHistoryResponse:
    """obs_t (N,) s, obs_track_ids (N,), obs_uv (N, 2) normalized; error non-empty on failure."""

    agent_id: str
    request_id: int
    obs_t: np.ndarray
    obs_track_ids: np.ndarray
    obs_uv: np.ndarray
    error: str = ""


@dataclass
class HistoryRequest:
    """Windows overlapping [t_start, t_end] s; agent_id empty = the answering agent."""

    requester_id: str
    request_id: int
    t_start: float
    t_end: float
    agent_id: str = ""


@dataclass
class SensorInit:
    """A device's calibration and the estimator's initial state (exact covariance)."""

    agent_id: str
    calibration: Calibration
    initial: InitialState
    frame_mode: str = "shared"


@dataclass
class SensorCalibration:
    """A device's calibration alone (sensors/calibration): no initial state, the estimator
    initializes from the IMU at rest. Re-sent periodically so a late agent gets it."""

    agent_id: str
    calibration: Calibration
    frame_mode: str = "own"


@dataclass
class ImuSamples:
    """IMU samples (after the previous frame up to and at the next one)."""

    agent_id: str
    seq: int
    imu: ImuData


@dataclass
class CameraObservations:
    """One camera frame's observations."""

    agent_id: str
    frame_id: int
    frame: CameraFrame
