"""Plain in-process data types for sensor streams, calibration and pose estimates.

These are what an agent's estimator consumes and produces; the simulator and the MCAP
recording reader produce them. No ground truth lives here (see ``sim.types``).

Conventions (ARCHITECTURE.md): SI units, time in float seconds, quaternions Hamilton scalar
last (x, y, z, w) as ``scipy.spatial.transform.Rotation``. ``q_ItoG`` is the orientation
of the IMU frame I in the world frame G (it rotates vectors from I into G, like the TUM
file format).

Orientation error convention, fixed here once for the whole project: the rotation error
is a *left* (global-frame) perturbation, ``R_ItoG = Exp(dtheta) @ R_ItoG_hat``, so
``dtheta`` is expressed in G. Every 6x6 pose covariance in zenvio orders its error as
``[dtheta (3), dp_IinG (3)]`` and every 15x15 IMU-state covariance as
``[dtheta, dp, dv, dbg, dba]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DESCRIPTOR_BYTES = 32  # 256-bit ORB-like binary descriptors


CAMERA_MODELS = ("radtan", "equidistant")


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with lens distortion (the math: zenvio.geometry.camera).

    Intrinsics in pixels. ``model`` "radtan": radial-tangential, ``distortion`` =
    (k1, k2, p1, p2) as OpenCV (EuRoC); "equidistant": Kannala-Brandt fisheye,
    ``distortion`` = (k1, k2, k3, k4) as OpenCV's fisheye module and Kalibr (TUM-VI).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    model: str = "radtan"

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"camera model {self.model!r}: expected one of {', '.join(CAMERA_MODELS)}")
        if len(self.distortion) != 4:
            raise ValueError(f"camera distortion: expected 4 coefficients for {self.model}, got {self.distortion!r}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(4,) OpenCV distortion vector."""
        return np.asarray(self.distortion, dtype=float)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (Kalibr convention).

    gyro_white rad/s/sqrt(Hz), gyro_walk rad/s^2/sqrt(Hz),
    accel_white m/s^2/sqrt(Hz), accel_walk m/s^3/sqrt(Hz).
    Defaults: CI-VIO paper Table I (= EuRoC ADIS16448).
    """

    gyro_white: float = 1.6968e-04
    gyro_walk: float = 1.9393e-05
    accel_white: float = 2.0e-3
    accel_walk: float = 3.0e-3


@dataclass(frozen=True)
class Calibration:
    """Everything an estimator knows about one device's sensors.

    R_CtoI (3, 3) and p_CinI (3,) give the camera pose in the IMU frame.
    time_offset_s: t_imu = t_camera + time_offset_s.
    """

    camera: CameraModel
    R_CtoI: np.ndarray
    p_CinI: np.ndarray
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    pixel_sigma: float = 1.0
    imu_rate_hz: float = 400.0
    camera_rate_hz: float = 10.0
    time_offset_s: float = 0.0
    gravity_mps2: float = 9.81


@dataclass
class ImuData:
    """A stream of IMU samples: t (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s^2."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class CameraFrame:
    """One camera frame's feature observations.

    t s; track_ids (M,) int64, local to the agent (no landmark identity);
    uv (M, 2) distorted pixel coordinates; descriptors (M, 32) uint8.
    """

    t: float
    track_ids: np.ndarray
    uv: np.ndarray
    descriptors: np.ndarray


@dataclass
class InitialState:
    """The estimator's initial IMU state and its prior covariance.

    q_ItoG (4,) xyzw, p_IinG (3,), v_IinG (3,), bg (3,) rad/s, ba (3,) m/s^2,
    covariance (15, 15) over [dtheta, dp, dv, dbg, dba] (module docstring).
    """

    t: float
    q_ItoG: np.ndarray
    p_IinG: np.ndarray
    v_IinG: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    covariance: np.ndarray


@dataclass
class AgentSensors:
    """One agent's complete sensor input, as read from a recording or simulated.

    initial: None for a source without an initial state (the estimator then initializes
    from the IMU at rest). frame_mode: "shared" or "own" (ARCHITECTURE.md "Frames, time and
    ground truth"). t0_ns: the source's clock (int epoch ns) at this process's t = 0
    (sources are rebased to start near 0 in process; every time written to a file is
    t0_ns + round(t * 1e9), on the source's clock); 0 for the simulator.
    """

    agent_id: int
    calibration: Calibration
    initial: InitialState | None
    imu: ImuData
    frames: list[CameraFrame]
    frame_mode: str = "shared"
    t0_ns: int = 0


@dataclass
class PoseEstimates:
    """An estimated trajectory with its pose covariance.

    t (N,) s, q_ItoG (N, 4) xyzw, p_IinG (N, 3) m,
    covariance (N, 6, 6) over [dtheta (global), dp] (module docstring).
    """

    t: np.ndarray
    q_ItoG: np.ndarray
    p_IinG: np.ndarray
    covariance: np.ndarray

    def __len__(self) -> int:
        return len(self.t)
