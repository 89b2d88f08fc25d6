"""What the keyframe database stores (PlaceKeyframe) and what a query returns (PlaceMatch)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenvio.geometry.camera import undistort
from zenvio.sensors import DESCRIPTOR_BYTES, CameraFrame, CameraModel


def _as_features(xy_n, descriptors, track_ids, where: str):
    """Validated contiguous (M,2) float64, (M,32) uint8, (M,) int64 arrays."""
    xy_n = np.ascontiguousarray(xy_n, dtype=np.float64)
    descriptors = np.ascontiguousarray(descriptors)
    track_ids = np.ascontiguousarray(track_ids, dtype=np.int64).reshape(-1)
    m = len(track_ids)
    if xy_n.shape != (m, 2):
        raise ValueError(f"{where}: xy_n has shape {xy_n.shape}, expected ({m}, 2)")
    if descriptors.dtype != np.uint8 or descriptors.shape != (m, DESCRIPTOR_BYTES):
        raise ValueError(
            f"{where}: descriptors are {descriptors.dtype}{descriptors.shape}, "
            f"expected uint8({m}, {DESCRIPTOR_BYTES})"
        )
    if not np.all(np.isfinite(xy_n)):
        raise ValueError(f"{where}: xy_n holds non-finite values")
    return xy_n, descriptors, track_ids


@dataclass
class PlaceKeyframe:
    """One stored keyframe.

    agent_id, frame_id identify it ((agent_id, frame_id) is unique in a database);
    t s; xy_n (M, 2) normalized undistorted keypoints (x/z, y/z in the camera frame);
    descriptors (M, 32) uint8; track_ids (M,) int64, local to the agent.
    Optional q_ItoG (4,) xyzw and p_IinG (3,) m: the agent's estimate of the IMU pose at t
    (carried for callers, e.g. the hub's 4-dof initialisation; never used for matching).
    """

    agent_id: int
    frame_id: int
    t: float
    xy_n: np.ndarray
    descriptors: np.ndarray
    track_ids: np.ndarray
    q_ItoG: np.ndarray | None = None
    p_IinG: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = f"keyframe (agent {self.agent_id}, frame {self.frame_id})"
        self.agent_id = int(self.agent_id)
        self.frame_id = int(self.frame_id)
        self.t = float(self.t)
        self.xy_n, self.descriptors, self.track_ids = _as_features(
            self.xy_n, self.descriptors, self.track_ids, where
        )
        if self.q_ItoG is not None:
            self.q_ItoG = np.asarray(self.q_ItoG, dtype=float).reshape(4)
        if self.p_IinG is not None:
            self.p_IinG = np.asarray(self.p_IinG, dtype=float).reshape(3)

    @property
    def key(self) -> tuple[int, int]:
        return (self.agent_id, self.frame_id)

    def __len__(self) -> int:
        return len(self.track_ids)


@dataclass
class PlaceMatch:
    """A verified match between a query frame and a stored keyframe.

    pairs (K, 2) int64: [query_track_id, keyframe_track_id] of the geometric inliers
    (CI-VIO Fig. 1: the correspondence of features through track ids).
    query_index, keyframe_index (K,) int64: rows of those features in the query arrays
    and in keyframe.xy_n / descriptors / track_ids.
    n_votes: query descriptors whose database-wide nearest neighbours hit this keyframe;
    n_matches: one-to-one descriptor matches (ratio + mutual); n_inliers = K;
    inlier_ratio = n_inliers / n_matches; score = n_inliers * inlier_ratio (ranking).
    R_QtoK (3, 3), p_QinK_unit (3,): relative camera pose from the essential matrix
    (x_K = R_QtoK x_Q + s p_QinK_unit, scale s unknown); None with verify="fundamental".
    """

    keyframe: PlaceKeyframe
    n_votes: int
    n_matches: int
    n_inliers: int
    inlier_ratio: float
    score: float
    pairs: np.ndarray
    query_index: np.ndarray
    keyframe_index: np.ndarray
    R_QtoK: np.ndarray | None = None
    p_QinK_unit: np.ndarray | None = None

    @property
    def agent_id(self) -> int:
        return self.keyframe.agent_id

    @property
    def frame_id(self) -> int:
        return self.keyframe.frame_id

    @property
    def t(self) -> float:
        return self.keyframe.t


def pixels_to_normalized(threshold_px: float, camera: CameraModel) -> float:
    """A pixel distance expressed in normalized units (divided by the mean focal length)."""
    return float(threshold_px) / (0.5 * (camera.fx + camera.fy))


def keyframe_from_frame(
    agent_id: int,
    frame_id: int,
    frame: CameraFrame,
    camera: CameraModel,
    q_ItoG: np.ndarray | None = None,
    p_IinG: np.ndarray | None = None,
) -> PlaceKeyframe:
    """A PlaceKeyframe from one CameraFrame (undistorting its pixel observations)."""
    return PlaceKeyframe(
        agent_id=agent_id,
        frame_id=frame_id,
        t=frame.t,
        xy_n=undistort(camera, frame.uv),
        descriptors=frame.descriptors,
        track_ids=frame.track_ids,
        q_ItoG=q_ItoG,
        p_IinG=p_IinG,
    )
