"""Continuous-time trajectories: the one spline both IMU and camera are sampled from.

Position: a quintic interpolating B-spline (scipy ``make_interp_spline``, k = 5, so the
acceleration is C^3). Orientation: scipy ``RotationSpline`` (cubic in rotation vectors,
continuous angular rate and acceleration). IMU readings are the spline's exact
derivatives (gyro = body angular rate, accel = R_GtoI (a_G - g_G)), camera poses are the
same spline's values, so integrating noise-free IMU reproduces the camera motion.

Also: readers for TUM (``t x y z qx qy qz qw``, extra columns ignored) and EuRoC
ground-truth CSV (``ns, p, q_wxyz[, v, bg, ba]``) files, with errors naming file and line.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline, make_interp_spline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, RotationSpline, Slerp


class SplineTrajectory:
    """Smooth pose trajectory of the IMU frame in the world.

    t_knots (K,) s strictly increasing, p_knots (K, 3) p_IinG, R_knots Rotation (K)
    R_ItoG. Valid on [t_start, t_end] (the knot span).
    """

    def __init__(self, t_knots: np.ndarray, p_knots: np.ndarray, R_knots: Rotation):
        t_knots = np.asarray(t_knots, dtype=float)
        if len(t_knots) < 6:
            raise ValueError(f"a trajectory needs at least 6 knots, got {len(t_knots)}")
        self.t_start = float(t_knots[0])
        self.t_end = float(t_knots[-1])
        self._pos = make_interp_spline(t_knots, np.asarray(p_knots, dtype=float), k=5, axis=0)
        self._vel = self._pos.derivative(1)
        self._acc = self._pos.derivative(2)
        self._rot = RotationSpline(t_knots, R_knots)

    def position(self, t) -> np.ndarray:
        """p_IinG (N, 3) m."""
        return self._pos(t)

    def velocity(self, t) -> np.ndarray:
        """v_IinG (N, 3) m/s."""
        return self._vel(t)

    def acceleration(self, t) -> np.ndarray:
        """a_IinG (N, 3) m/s^2 (kinematic, gravity not included)."""
        return self._acc(t)

    def rotation(self, t) -> Rotation:
        """R_ItoG at t."""
        return self._rot(t)

    def angular_rate(self, t) -> np.ndarray:
        """Body-frame angular velocity omega_I (N, 3) rad/s (RotationSpline order 1)."""
        return self._rot(t, 1)


# ----------------------------------------------------------------------------- files


@dataclass
class PoseTrack:
    """A trajectory read from a file: t_ns (N,) int64 on the file's clock, p (N, 3),
    q_xyzw (N, 4); v, bg, ba (N, 3) or None when the file has no such columns."""

    path: str
    t_ns: np.ndarray
    p: np.ndarray
    q_xyzw: np.ndarray
    v: np.ndarray | None = None
    bg: np.ndarray | None = None
    ba: np.ndarray | None = None


def parse_time_ns(text: str, seconds: bool) -> int:
    """Exact decimal seconds (or integer ns) string -> int ns, no float rounding."""
    text = text.strip()
    if not seconds:
        return int(text)
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    whole, _, frac = text.partition(".")
    frac = (frac + "000000000")[:9]
    sign = -1 if whole.startswith("-") else 1
    return int(whole or "0") * 1_000_000_000 + sign * int(frac or "0")


def read_pose_file(path: str | Path) -> PoseTrack:
    """Read a TUM or EuRoC ground-truth CSV; the format is detected from the content.

    Raises ValueError naming file and line for malformed rows, too few rows, and
    timestamps that are not strictly increasing.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    rows_t: list[int] = []
    rows: list[list[float]] = []
    fmt = None
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#") or s.startswith("%"):
                continue
            parts = [x for x in s.replace(",", " ").split()]
            if fmt is None:
                # EuRoC: comma separated, integer nanoseconds in the first column.
                fmt = "euroc" if ("," in s and parts[0].lstrip("-").isdigit() and len(parts[0]) > 12) else "tum"
            need = 8
            if len(parts) < need:
                raise ValueError(
                    f"{path}:{lineno}: expected at least {need} columns "
                    + ("(ns, px py pz, qw qx qy qz)" if fmt == "euroc" else "(t x y z qx qy qz qw)")
                    + f", got {len(parts)}"
                )
            try:
                t_ns = parse_time_ns(parts[0], seconds=(fmt == "tum"))
                vals = [float(x) for x in parts[1:17 if fmt == "euroc" else 8]]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a number in {s[:80]!r}") from None
            if not np.all(np.isfinite(vals)):
                raise ValueError(f"{path}:{lineno}: non-finite value")
            if rows_t and t_ns <= rows_t[-1]:
                raise ValueError(
                    f"{path}:{lineno}: timestamps not strictly increasing ({parts[0]} after previous)"
                )
            rows_t.append(t_ns)
            rows.append(vals)
    if len(rows) < 10:
        raise ValueError(f"{path}: expected at least 10 poses, got {len(rows)}")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise ValueError(f"{path}: rows have different numbers of columns {sorted(widths)}")
    a = np.asarray(rows)
    t = np.asarray(rows_t, dtype=np.int64)
    if fmt == "euroc":
        q = np.column_stack([a[:, 4], a[:, 5], a[:, 6], a[:, 3]])  # wxyz -> xyzw
        track = PoseTrack(str(path), t, a[:, 0:3].copy(), q)
        if a.shape[1] >= 16:
            track.v, track.bg, track.ba = a[:, 7:10].copy(), a[:, 10:13].copy(), a[:, 13:16].copy()
    else:
        track = PoseTrack(str(path), t, a[:, 0:3].copy(), a[:, 3:7].copy())
    norms = np.linalg.norm(track.q_xyzw, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-2)
    if len(bad):
        raise ValueError(f"{path}: quaternion of pose {bad[0]} has norm {norms[bad[0]]:.4f}, expected 1")
    return track


def fit_track(track: PoseTrack, knot_spacing_s: float, t_offset_ns: int) -> SplineTrajectory:
    """Smooth spline through a (noisy, e.g. 200 Hz) recorded trajectory.

    The poses are low-pass filtered (Gaussian, sigma = knot spacing / 2) and sampled
    at knots every ``knot_spacing_s`` so accelerations stay physical. Times become
    (t_ns - t_offset_ns) * 1e-9 s.
    """
    t = (track.t_ns - t_offset_ns) * 1e-9
    dt = float(np.median(np.diff(t)))
    sigma = max(0.5 * knot_spacing_s / dt, 0.0)
    q = track.q_xyzw / np.linalg.norm(track.q_xyzw, axis=1, keepdims=True)
    # Sign-consistent quaternions so component-wise smoothing is valid.
    flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    if sigma > 0.5:
        p_s = gaussian_filter1d(track.p, sigma, axis=0, mode="nearest")
        q_s = gaussian_filter1d(q, sigma, axis=0, mode="nearest")
    else:
        p_s, q_s = track.p, q
    n_knots = int(np.floor((t[-1] - t[0]) / knot_spacing_s)) + 1
    if n_knots < 6:
        raise ValueError(f"{track.path}: trajectory too short ({t[-1] - t[0]:.2f} s) for a spline")
    tk = t[0] + knot_spacing_s * np.arange(n_knots)
    pk = np.column_stack([np.interp(tk, t, p_s[:, i]) for i in range(3)])
    qk = np.column_stack([np.interp(tk, t, q_s[:, i]) for i in range(4)])
    return SplineTrajectory(tk, pk, Rotation.from_quat(qk))


class SampledTrajectory:
    """A recorded trajectory interpolated, not smoothed: it passes through every sample.

    For real-IMU replay the camera must see the motion the real IMU measured, i.e. the
    recorded ground truth itself (a smoothing spline departs from it by up to ~2-3 deg
    and ~7 cm on EuRoC MH_03-05, far above the IMU noise). Position: a cubic
    interpolating spline through the samples; velocity: the file's v (linearly
    interpolated) when present, else that spline's derivative; orientation: Slerp
    between samples (angular rate piecewise constant). Same interface as
    SplineTrajectory; times t (N,) s on the simulation clock.
    """

    def __init__(self, t: np.ndarray, p: np.ndarray, q_xyzw: np.ndarray, v: np.ndarray | None = None):
        t = np.asarray(t, dtype=float)
        self.t_start, self.t_end = float(t[0]), float(t[-1])
        self._t = t
        self._pos = CubicSpline(t, np.asarray(p, float), axis=0)
        self._v = None if v is None else np.asarray(v, float)
        R = Rotation.from_quat(q_xyzw)
        self._slerp = Slerp(t, R)
        # Body-frame rate of each interval: Log(R_k^T R_k+1) / dt.
        self._w = (R[:-1].inv() * R[1:]).as_rotvec() / np.diff(t)[:, None]

    def position(self, t) -> np.ndarray:
        return self._pos(t)

    def velocity(self, t) -> np.ndarray:
        if self._v is None:
            return self._pos(t, 1)
        t = np.atleast_1d(np.asarray(t, float))
        return np.column_stack([np.interp(t, self._t, self._v[:, i]) for i in range(3)])

    def acceleration(self, t) -> np.ndarray:
        return self._pos(t, 2)

    def rotation(self, t) -> Rotation:
        return self._slerp(np.clip(t, self.t_start, self.t_end))

    def angular_rate(self, t) -> np.ndarray:
        i = np.clip(np.searchsorted(self._t, np.atleast_1d(t), side="right") - 1, 0, len(self._w) - 1)
        return self._w[i]


STEP_THRESHOLD_M = 1.0e-3


def remove_position_steps(p: np.ndarray, threshold_m: float = STEP_THRESHOLD_M) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth with its one-sample position steps removed, and the steps (S, 3).

    EuRoC's 200 Hz ground truth has ~25-50 steps of 5 mm-13 cm between two samples per
    sequence (tens of m/s, not motion: the IMU measured none of them). A step at sample
    i is the increment p_i - p_i-1 minus the mean of its neighbouring increments; where
    its norm exceeds threshold_m (smooth motion gives < 1e-5 m at 200 Hz) it is
    subtracted from every later sample, so the track stays continuous.
    """
    p = np.array(p, dtype=float)
    steps = []
    if len(p) < 4:
        return p, np.zeros((0, 3))
    for _ in range(3):  # a step next to another needs a second pass
        inc = np.diff(p, axis=0)
        s = inc[1:-1] - 0.5 * (inc[:-2] + inc[2:])
        big = np.flatnonzero(np.linalg.norm(s, axis=1) > threshold_m)
        if not len(big):
            break
        # Of two adjacent candidates keep the larger (a step also disturbs its neighbours' test).
        keep = [i for i in big if np.linalg.norm(s[i]) >= max(np.linalg.norm(s[j]) for j in (i - 1, i + 1)
                                                                  if 0 <= j < len(s))]
        corr = np.zeros_like(p)
        for i in keep:
            corr[i + 2:] += s[i]  # increment index i+1 goes from sample i+1 to i+2
            steps.append(s[i])
        p -= corr
    return p, np.array(steps).reshape(-1, 3)


def sample_track(track: PoseTrack, t_offset_ns: int,
                 step_threshold_m: float = STEP_THRESHOLD_M) -> SampledTrajectory:
    """Interpolating trajectory through a recorded track (position steps removed, see
    remove_position_steps); times (t_ns - offset) * 1e-9 s."""
    t = (track.t_ns - t_offset_ns) * 1e-9
    p, _ = remove_position_steps(track.p, step_threshold_m)
    return SampledTrajectory(t, p, track.q_xyzw / np.linalg.norm(track.q_xyzw, axis=1, keepdims=True),
                             track.v)


# ----------------------------------------------------------------------------- procedural


def look_at(p_CinG: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_CtoG (N, 3, 3) of cameras (z forward, y down) at p looking at target, x level."""
    fwd = target - p_CinG
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=-1)


def _wobble(rng: np.random.Generator, t: np.ndarray, amp: float, n: int = 3,
            f_hz: tuple[float, float] = (0.05, 0.5)) -> np.ndarray:
    """Sum of n random sinusoids (frequencies in f_hz) of total amplitude ~amp, (len(t),)."""
    out = np.zeros_like(t)
    for _ in range(n):
        f = rng.uniform(*f_hz)
        out += (amp / n) * rng.uniform(0.5, 1.5) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


def camera_to_imu_spline(t: np.ndarray, p_CinG: np.ndarray, R_CtoG: np.ndarray,
                         R_CtoI: np.ndarray, p_CinI: np.ndarray) -> SplineTrajectory:
    """Spline of the IMU pose from sampled camera poses (R_ItoG = R_CtoG R_CtoI^T)."""
    R_ItoG = R_CtoG @ R_CtoI.T
    p_IinG = p_CinG - np.einsum("nij,j->ni", R_ItoG, p_CinI)
    return SplineTrajectory(t, p_IinG, Rotation.from_matrix(R_ItoG))


def table_orbit(rng: np.random.Generator, t0: float, t1: float, center: np.ndarray,
                table_half: np.ndarray, radius_m: tuple[float, float], speed_mps: float,
                height_m: float, jitter_deg: float, R_CtoI: np.ndarray, p_CinI: np.ndarray,
                knot_dt: float = 0.1) -> SplineTrajectory:
    """Handheld AR user walking around a central table while looking at it.

    Radius wanders in radius_m, walking speed varies +-40% around speed_mps (with
    slow-downs), direction of travel random, the look target wanders over the table top,
    plus hand wobble (jitter_deg). Knots every knot_dt over [t0 - 1, t1 + 1].
    """
    tk = np.arange(t0 - 1.0, t1 + 1.0 + knot_dt, knot_dt)
    fine = np.linspace(tk[0], tk[-1], 20 * len(tk))
    r_mid, r_amp = 0.5 * (radius_m[0] + radius_m[1]), 0.5 * (radius_m[1] - radius_m[0])
    radius = r_mid + r_amp * np.clip(_wobble(rng, fine, 1.0, 2, (0.01, 0.04)) * 1.2, -1, 1)
    speed = speed_mps * (1.0 + 0.4 * np.clip(_wobble(rng, fine, 1.0, 3, (0.03, 0.15)), -1.2, 1.2))
    speed = np.maximum(speed, 0.15 * speed_mps)
    direction = rng.choice([-1.0, 1.0])
    dtheta = direction * speed / radius * np.gradient(fine)
    theta = rng.uniform(0, 2 * np.pi) + np.cumsum(dtheta)
    theta_k = np.interp(tk, fine, theta)
    radius_k = np.interp(tk, fine, radius)
    height = height_m + _wobble(rng, tk, 0.12, 2, (0.02, 0.1)) + 0.01 * np.sin(2 * np.pi * 1.8 * tk)
    p_CinG = np.column_stack([
        center[0] + radius_k * np.cos(theta_k) * (1 + table_half[0] / max(r_mid, 1e-6) * 0.3),
        center[1] + radius_k * np.sin(theta_k),
        center[2] + height,
    ])
    target = np.column_stack([
        center[0] + 0.7 * table_half[0] * np.clip(_wobble(rng, tk, 1.0, 2, (0.03, 0.2)), -1, 1),
        center[1] + 0.7 * table_half[1] * np.clip(_wobble(rng, tk, 1.0, 2, (0.03, 0.2)), -1, 1),
        center[2] + np.full_like(tk, 2 * table_half[2]),
    ])
    R_CtoG = look_at(p_CinG, target)
    jit = np.deg2rad(jitter_deg)
    wob = np.column_stack([_wobble(rng, tk, jit, 3, (0.1, 0.6)) for _ in range(3)])
    R_CtoG = R_CtoG @ Rotation.from_rotvec(wob).as_matrix()
    return camera_to_imu_spline(tk, p_CinG, R_CtoG, R_CtoI, p_CinI)


def walk_path(rng: np.random.Generator, t0: float, t1: float, waypoints: np.ndarray,
              speed_mps: float, jitter_deg: float, R_CtoI: np.ndarray, p_CinI: np.ndarray,
              knot_dt: float = 0.1, corner_m: float = 0.5) -> SplineTrajectory:
    """Walking through a polyline of head positions (M, 3) at speed_mps.

    Corners are rounded (Gaussian smoothing of arc-length samples over ~corner_m), the
    camera looks along the direction of travel with a slight downward pitch, head bob
    and wobble. If the path is shorter than needed the walker turns back along it.
    """
    tk = np.arange(t0 - 1.0, t1 + 1.0 + knot_dt, knot_dt)
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s_way = np.concatenate([[0.0], np.cumsum(seg)])
    speed = speed_mps * (1.0 + 0.25 * np.clip(_wobble(rng, tk, 1.0, 3, (0.03, 0.15)), -1.5, 1.5))
    s = np.cumsum(speed * knot_dt)
    s -= s[0]
    total = s_way[-1]
    s = np.abs(((s + total) % (2 * total)) - total)  # ping-pong along the path
    p = np.column_stack([np.interp(s, s_way, waypoints[:, i]) for i in range(3)])
    sigma = corner_m / (speed_mps * knot_dt)
    p = gaussian_filter1d(p, sigma, axis=0, mode="nearest")
    p[:, 2] += 0.01 * np.sin(2 * np.pi * 1.8 * tk)
    vel = np.gradient(p, knot_dt, axis=0)
    heading = vel[:, :2] / np.maximum(np.linalg.norm(vel[:, :2], axis=1, keepdims=True), 1e-6)
    # Smooth heading (turn-backs) and look slightly down.
    heading = gaussian_filter1d(heading, 5.0, axis=0, mode="nearest")
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
    look = np.column_stack([heading, np.full(len(tk), -0.25)])
    R_CtoG = look_at(p, p + look)
    jit = np.deg2rad(jitter_deg)
    wob = np.column_stack([_wobble(rng, tk, jit, 3, (0.1, 0.6)) for _ in range(3)])
    R_CtoG = R_CtoG @ Rotation.from_rotvec(wob).as_matrix()
    return camera_to_imu_spline(tk, p, R_CtoG, R_CtoI, p_CinI)
