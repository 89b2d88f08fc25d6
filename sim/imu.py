"""IMU synthesis from a spline trajectory, and real-IMU replay (EuRoC ASL imu0 CSV).

Measurement model (CI-VIO paper Sec. III, OpenVINS convention):
  gyro  = omega_I + bg + n_g,          n_g ~ N(0, (gyro_white * sqrt(rate))^2)
  accel = R_GtoI (a_G - g_G) + ba + n_a, g_G = [0, 0, -gravity]
  bg, ba random walks with per-step sigma = walk density * sqrt(dt).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zenvio.sim.scenario import ImuConfig
from zenvio.sim.trajectory import SplineTrajectory, parse_time_ns


@dataclass
class ImuSynth:
    """Synthetic IMU stream with the true biases it contains."""

    gyro: np.ndarray
    accel: np.ndarray
    bg: np.ndarray
    ba: np.ndarray


def true_imu(traj: SplineTrajectory, t: np.ndarray, gravity: float) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free, bias-free gyro (N, 3) rad/s and accel (N, 3) m/s^2 at times t."""
    R_ItoG = traj.rotation(t).as_matrix()
    omega_I = traj.angular_rate(t)
    a_G = traj.acceleration(t)
    a_G[:, 2] += gravity  # a_G - g_G with g_G = [0, 0, -gravity]
    accel = np.einsum("nji,nj->ni", R_ItoG, a_G)  # R_GtoI (a_G - g_G)
    return omega_I, accel


def synthesize(traj: SplineTrajectory, t: np.ndarray, cfg: ImuConfig,
               rng: np.random.Generator) -> ImuSynth:
    """Noisy IMU at times t (uniform grid at cfg.rate_hz) with random-walk biases."""
    gyro, accel = true_imu(traj, t, cfg.gravity_mps2)
    n = len(t)
    if not cfg.noise:
        z = np.zeros((n, 3))
        return ImuSynth(gyro, accel, z, z.copy())
    dt = 1.0 / cfg.rate_hz
    bg0 = rng.normal(0.0, cfg.bias_init_gyro, 3)
    ba0 = rng.normal(0.0, cfg.bias_init_accel, 3)
    steps_g = rng.normal(0.0, cfg.gyro_walk * np.sqrt(dt), (n, 3))
    steps_a = rng.normal(0.0, cfg.accel_walk * np.sqrt(dt), (n, 3))
    steps_g[0] = 0.0
    steps_a[0] = 0.0
    bg = bg0 + np.cumsum(steps_g, axis=0)
    ba = ba0 + np.cumsum(steps_a, axis=0)
    sg = cfg.gyro_white * np.sqrt(cfg.rate_hz)
    sa = cfg.accel_white * np.sqrt(cfg.rate_hz)
    gyro = gyro + bg + rng.normal(0.0, sg, (n, 3))
    accel = accel + ba + rng.normal(0.0, sa, (n, 3))
    return ImuSynth(gyro, accel, bg, ba)


@dataclass
class RealImu:
    """A recorded IMU stream: t_ns (N,) int64 on the file's clock, gyro, accel (N, 3)."""

    path: str
    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    @property
    def rate_hz(self) -> float:
        return 1e9 / float(np.median(np.diff(self.t_ns)))


def read_euroc_imu(path: str | Path) -> RealImu:
    """Read an EuRoC ASL ``imu0`` CSV (``ns, wx, wy, wz, ax, ay, az``).

    Raises ValueError naming file and line for malformed rows or unsorted timestamps.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"IMU file not found: {path}")
    ts: list[int] = []
    rows: list[list[float]] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split(",")
            if len(parts) < 7:
                raise ValueError(f"{path}:{lineno}: expected 7 columns (ns, wx wy wz, ax ay az), got {len(parts)}")
            try:
                t = parse_time_ns(parts[0], seconds=False)
                vals = [float(x) for x in parts[1:7]]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a number in {s[:80]!r}") from None
            if ts and t <= ts[-1]:
                raise ValueError(f"{path}:{lineno}: timestamps not strictly increasing")
            ts.append(t)
            rows.append(vals)
    if len(rows) < 10:
        raise ValueError(f"{path}: expected at least 10 IMU samples, got {len(rows)}")
    a = np.asarray(rows)
    return RealImu(str(path), np.asarray(ts, dtype=np.int64), a[:, :3].copy(), a[:, 3:6].copy())
