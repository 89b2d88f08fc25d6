"""Typed scenario configuration, composed per subsystem and loaded from TOML.

A scenario fixes the world, agents, trajectories, sensors, noise, frame mode and
duration (ARCHITECTURE.md "Scenarios"); a seed fixes every random draw. Built-in scenarios
live in ``sim/scenarios/*.toml``; any TOML file can be given by path.

Bad input raises ``ValueError`` naming the file and the key, e.g.
``ar_table.toml: camera.fps: expected > 0``.
"""
from __future__ import annotations

import copy
import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zenvio.config import coerce

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
BUILTIN_SCENARIOS = ("ar_table", "ar_session", "building", "room")

# EuRoC cam0 (shared/data/README.md): the default camera everywhere.
EUROC_R_CtoI = [
    [0.0148655429818, -0.999880929698, 0.00414029679422],
    [0.999557249008, 0.0149672133247, 0.025715529948],
    [-0.0257744366974, 0.00375618835797, 0.999660727178],
]
EUROC_P_CinI = [-0.0216401454975, -0.064676986768, 0.00981073058949]


@dataclass
class WorldConfig:
    """The landmark world.

    kind: "ar_table" (room with a central table), "building" (multi-floor Manhattan
    building, walls occlude) or "room" (box fitted around the trajectories).
    landmarks: "world" (persistent landmarks on surfaces + clutter) or "openvins"
    (points spawned at spawn_range_m along rays where too few are visible, one global map).
    Densities are landmarks per square metre of surface.
    """

    kind: str = "ar_table"
    landmarks: str = "world"
    # ar_table
    room_size_m: list[float] = field(default_factory=lambda: [8.0, 8.0, 3.0])
    table_size_m: list[float] = field(default_factory=lambda: [1.6, 1.0, 0.75])
    table_density: float = 150.0
    table_clutter: int = 400
    # building
    floors: int = 2
    floor_height_m: float = 3.0
    corridor_length_m: float = 30.0
    corridor_width_m: float = 2.4
    room_depth_m: float = 4.0
    rooms_per_side: int = 5
    door_width_m: float = 1.0
    # room (fitted around trajectories, ARCHITECTURE.md "Scenarios")
    margin_m: float = 2.0
    floor_below_m: float = 0.5
    ceiling_above_m: float = 1.5
    clutter_clearance_m: float = 1.0
    clutter_density: float = 0.3  # clutter points per cubic metre of free volume
    # all worlds
    wall_density: float = 3.0
    # openvins mode
    spawn_range_m: list[float] = field(default_factory=lambda: [5.0, 7.0])


@dataclass
class AgentsConfig:
    """count agents; start_times_s (per agent, default all 0) on the shared clock."""

    count: int = 3
    start_times_s: list[float] = field(default_factory=list)


@dataclass
class TrajectoryConfig:
    """Agent motion.

    kind "procedural": smooth human-like handheld/walking motion generated per agent;
    kind "file": one TUM or EuRoC ground-truth CSV per agent (``files``).
    speed_mps: mean walking speed; height_m: mean device height above the floor;
    look_jitter_deg: amplitude of the head/hand rotation wobble.
    knot_spacing_s: control-point spacing of the continuous-time spline fitted to file
    trajectories (real poses are noisy at 200 Hz; knots every 0.1–0.2 s keep
    accelerations physical; unused with imu.files, where the recorded poses themselves are
    followed). keep_clocks: do not rebase file trajectories to t = 0.
    """

    kind: str = "procedural"
    files: list[str] = field(default_factory=list)
    speed_mps: float = 0.6
    height_m: float = 1.5
    radius_m: list[float] = field(default_factory=lambda: [1.8, 3.2])
    look_jitter_deg: float = 8.0
    knot_spacing_s: float = 0.15
    keep_clocks: bool = False


@dataclass
class ImuConfig:
    """IMU synthesis (densities: Kalibr convention, defaults CI-VIO Table I).

    Discrete white noise sigma = density * sqrt(rate); bias random walk sigma per step
    = walk density * sqrt(dt). files: EuRoC ASL imu0 CSVs replayed instead of
    synthesis (real-IMU mode; the rate is then the file's). noise = false gives
    exact readings (tests). bias_init_*: sigma of the true initial bias draw.
    """

    rate_hz: float = 400.0
    gyro_white: float = 1.6968e-04
    gyro_walk: float = 1.9393e-05
    accel_white: float = 2.0e-3
    accel_walk: float = 3.0e-3
    gravity_mps2: float = 9.81
    noise: bool = True
    bias_init_gyro: float = 1.0e-3
    bias_init_accel: float = 1.0e-2
    files: list[str] = field(default_factory=list)
    # Noise densities handed to the estimator in real-IMU mode (files given), measured on
    # EuRoC MH_04/05 in flight: strapdown of the real IMU from the ground truth over 0.5-4 s
    # windows drifts as a velocity random walk of 0.030 m/s^2/sqrt(Hz) (15x the ADIS16448
    # datasheet's 2e-3: rotor vibration); the gyro matches its datasheet figure.
    real_gyro_white: float = 1.6968e-04
    real_gyro_walk: float = 1.9393e-05
    real_accel_white: float = 3.0e-2
    real_accel_walk: float = 3.0e-3


@dataclass
class CameraConfig:
    """Pinhole radial-tangential camera (default EuRoC cam0) and the track model.

    fps: frame rate (frames are placed on the IMU sample grid, so the rate must divide
    the IMU rate for synthetic IMU). max_features: cap on tracked features per frame
    (existing tracks kept first). track_life_s: mean of the geometric track lifetime.
    """

    width: int = 752
    height: int = 480
    fx: float = 458.654
    fy: float = 457.296
    cx: float = 367.215
    cy: float = 248.375
    distortion: list[float] = field(
        default_factory=lambda: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    )
    fps: float = 10.0
    real_imu_fps: float = 20.0  # EuRoC-like camera rate used with imu.files
    pixel_sigma: float = 1.0
    noise: bool = True
    min_depth_m: float = 0.2
    max_range_m: float = 20.0
    max_features: int = 25
    track_life_s: float = 3.0
    border_px: float = 2.0
    R_CtoI: list[list[float]] = field(default_factory=lambda: copy.deepcopy(EUROC_R_CtoI))
    p_CinI: list[float] = field(default_factory=lambda: list(EUROC_P_CinI))


@dataclass
class DescriptorConfig:
    """ORB-like 256-bit descriptors and outliers.

    Per-observation bit-flip probability = flip_base + flip_per_rad * angle +
    flip_per_log_scale * |log(d / d_ref)|, capped at flip_max; angle between the
    current viewing direction and the landmark's reference direction.
    lookalike_fraction of landmarks come in groups of lookalike_group_size sharing a
    base descriptor up to lookalike_bits differing bits. outlier_rate: fraction of
    observations moved to a random wrong pixel (same track id).
    """

    flip_base: float = 0.03
    flip_per_rad: float = 0.06
    flip_per_log_scale: float = 0.05
    flip_max: float = 0.3
    lookalike_fraction: float = 0.1
    lookalike_group_size: int = 4
    lookalike_bits: int = 12
    outlier_rate: float = 0.02


@dataclass
class InitConfig:
    """The estimator's initial state (AgentSensors.initial).

    Default: the exact true state at the first camera time with this (small) prior
    covariance; perturb = true draws the initial estimate from that covariance.
    sigma_theta rad, sigma_p m, sigma_v m/s, sigma_bg rad/s, sigma_ba m/s^2.
    """

    perturb: bool = False
    sigma_theta: float = 1.0e-4
    sigma_p: float = 1.0e-3
    sigma_v: float = 1.0e-2
    sigma_bg: float = 1.0e-3
    sigma_ba: float = 1.0e-2
    # Real-IMU mode, trajectory file without biases (TUM, e.g. MH_03): the gyro bias is
    # the mean gyro over the IMU samples recorded before the first frame when the device
    # sits still there (gyro std <= real_static_gyro_std rad/s over >= 0.5 s), with sigma
    # max(sigma_bg, real_static_sigma_bg); otherwise 0 with real_unknown_sigma_bg. The
    # accelerometer bias is unknown: 0 with real_unknown_sigma_ba (ADIS16448-class).
    real_static_gyro_std: float = 0.05
    real_static_sigma_bg: float = 3.0e-3
    real_unknown_sigma_bg: float = 0.1
    real_unknown_sigma_ba: float = 0.2


@dataclass
class ScenarioConfig:
    """One whole scenario. frames: "shared" or "own" (ARCHITECTURE.md "Frames, time and ground truth")."""

    name: str = "ar_table"
    frames: str = "shared"
    duration_s: float = 60.0
    layout_seed: int = 0  # world + trajectories; -1: use the run seed
    world: WorldConfig = field(default_factory=WorldConfig)
    agents: AgentsConfig = field(default_factory=AgentsConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    init: InitConfig = field(default_factory=InitConfig)
    source: str = ""  # file the scenario came from (set by load_scenario)

    def to_dict(self) -> dict:
        """Plain nested dict (JSON/TOML friendly)."""
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------- loading


def _fill(obj, data: dict, prefix: str, src: str) -> None:
    """Set fields of dataclass ``obj`` from ``data``, rejecting unknown keys."""
    hints = typing.get_type_hints(type(obj))
    for key, value in data.items():
        where = f"{src}: {prefix}{key}"
        if key not in hints or key == "source":
            known = ", ".join(k for k in hints if k != "source")
            raise ValueError(f"{where}: unknown key (known: {known})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ValueError(f"{where}: expected a table")
            _fill(getattr(obj, key), value, f"{prefix}{key}.", src)
        else:
            setattr(obj, key, coerce(value, tp, where))


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _overrides_to_dict(overrides: dict) -> dict:
    """``camera__fps=20`` or ``camera={"fps": 20}`` -> nested dict."""
    out: dict = {}
    for key, value in overrides.items():
        parts = key.split("__")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = _merge(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return out


def resolve_scenario_path(name_or_path: str) -> Path:
    """Built-in name -> packaged TOML; otherwise a path that must exist."""
    if name_or_path in BUILTIN_SCENARIOS:
        return SCENARIO_DIR / f"{name_or_path}.toml"
    path = Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(
            f"scenario {name_or_path!r}: not a built-in ({', '.join(BUILTIN_SCENARIOS)}) "
            "and no such file"
        )
    return path


def load_scenario(name_or_path: str, **overrides) -> ScenarioConfig:
    """Load a built-in scenario (``ar_table``, ``building``, ``room``) or a TOML file.

    ``overrides`` replace keys after loading: top-level (``duration_s=30``,
    ``frames="own"``), nested tables (``camera={"fps": 20}``) or ``camera__fps=20``.
    Raises ValueError naming file and key for unknown keys, wrong types, bad values.
    """
    path = resolve_scenario_path(name_or_path)
    src = path.name
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{src}: invalid TOML: {exc}") from None
    data = _merge(data, _overrides_to_dict(overrides))
    cfg = ScenarioConfig()
    cfg.name = path.stem
    _fill(cfg, data, "", src)
    cfg.source = str(path)
    validate(cfg, src)
    return cfg


def config_from_dict(data: dict, src: str = "scenario") -> ScenarioConfig:
    """ScenarioConfig from a nested dict (e.g. ``ScenarioConfig.to_dict()`` stored in a
    recording's /world/scenario message); validated like a TOML file."""
    data = dict(data)
    source = data.pop("source", "")
    cfg = ScenarioConfig()
    _fill(cfg, data, "", src)
    cfg.source = source
    validate(cfg, src)
    return cfg


def validate(cfg: ScenarioConfig, src: str = "scenario") -> None:
    """Range checks; raises ValueError('<src>: <key>: expected ...')."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ValueError(f"{src}: {key}: expected {what}")

    need(cfg.frames in ("shared", "own"), "frames", '"shared" or "own"')
    need(cfg.duration_s > 0, "duration_s", "> 0")
    need(cfg.layout_seed >= -1, "layout_seed", ">= -1")
    w = cfg.world
    need(w.kind in ("ar_table", "building", "room"), "world.kind", '"ar_table", "building" or "room"')
    need(w.landmarks in ("world", "openvins"), "world.landmarks", '"world" or "openvins"')
    need(len(w.room_size_m) == 3 and min(w.room_size_m) > 0, "world.room_size_m", "3 positive numbers")
    need(len(w.table_size_m) == 3 and min(w.table_size_m) > 0, "world.table_size_m", "3 positive numbers")
    need(w.table_size_m[0] < w.room_size_m[0] and w.table_size_m[1] < w.room_size_m[1],
         "world.table_size_m", "a table smaller than the room")
    need(w.floors >= 1, "world.floors", ">= 1")
    for key in ("floor_height_m", "corridor_length_m", "corridor_width_m", "room_depth_m",
                "door_width_m", "margin_m", "floor_below_m", "ceiling_above_m"):
        need(getattr(w, key) > 0, f"world.{key}", "> 0")
    need(w.rooms_per_side >= 1, "world.rooms_per_side", ">= 1")
    need(w.door_width_m < w.corridor_length_m / w.rooms_per_side, "world.door_width_m",
         "< corridor_length_m / rooms_per_side")
    for key in ("wall_density", "table_density", "clutter_density", "clutter_clearance_m"):
        need(getattr(w, key) >= 0, f"world.{key}", ">= 0")
    need(w.table_clutter >= 0, "world.table_clutter", ">= 0")
    need(len(w.spawn_range_m) == 2 and 0 < w.spawn_range_m[0] <= w.spawn_range_m[1],
         "world.spawn_range_m", "[min, max] with 0 < min <= max")
    a = cfg.agents
    need(a.count >= 1, "agents.count", ">= 1")
    need(len(a.start_times_s) in (0, a.count), "agents.start_times_s",
         f"empty or one start time per agent ({a.count})")
    need(all(0 <= s < cfg.duration_s for s in a.start_times_s), "agents.start_times_s",
         "start times in [0, duration_s)")
    t = cfg.trajectory
    need(t.kind in ("procedural", "file"), "trajectory.kind", '"procedural" or "file"')
    if t.kind == "file":
        need(len(t.files) == a.count, "trajectory.files", f"one file per agent ({a.count})")
    need(t.speed_mps > 0, "trajectory.speed_mps", "> 0")
    need(t.height_m > 0, "trajectory.height_m", "> 0")
    need(len(t.radius_m) == 2 and 0 < t.radius_m[0] <= t.radius_m[1], "trajectory.radius_m",
         "[min, max] with 0 < min <= max")
    need(0 <= t.look_jitter_deg < 60, "trajectory.look_jitter_deg", "in [0, 60)")
    need(0.01 <= t.knot_spacing_s <= 2.0, "trajectory.knot_spacing_s", "in [0.01, 2]")
    i = cfg.imu
    need(i.rate_hz > 0, "imu.rate_hz", "> 0")
    for key in ("gyro_white", "gyro_walk", "accel_white", "accel_walk", "bias_init_gyro",
                "bias_init_accel", "real_gyro_white", "real_gyro_walk", "real_accel_white",
                "real_accel_walk"):
        need(getattr(i, key) >= 0, f"imu.{key}", ">= 0")
    need(i.gravity_mps2 > 0, "imu.gravity_mps2", "> 0")
    need(len(i.files) in (0, a.count), "imu.files", f"empty or one file per agent ({a.count})")
    if i.files:
        need(t.kind == "file", "imu.files", "trajectory.kind = \"file\" (real IMU needs real poses)")
    c = cfg.camera
    need(c.width > 0, "camera.width", "> 0")
    need(c.height > 0, "camera.height", "> 0")
    for key in ("fx", "fy", "fps", "real_imu_fps", "min_depth_m", "track_life_s"):
        need(getattr(c, key) > 0, f"camera.{key}", "> 0")
    need(c.pixel_sigma >= 0, "camera.pixel_sigma", ">= 0")
    need(c.max_range_m > c.min_depth_m, "camera.max_range_m", "> camera.min_depth_m")
    need(len(c.distortion) == 4, "camera.distortion", "4 numbers k1 k2 p1 p2")
    need(c.max_features >= 1, "camera.max_features", ">= 1")
    need(c.fps <= i.rate_hz, "camera.fps", "<= imu.rate_hz")
    if not i.files:
        ratio = i.rate_hz / c.fps
        need(abs(ratio - round(ratio)) < 1e-9, "camera.fps",
             f"a divisor of imu.rate_hz ({i.rate_hz}) so frames lie on the IMU grid")
    need(len(c.R_CtoI) == 3 and all(len(r) == 3 for r in c.R_CtoI), "camera.R_CtoI", "a 3x3 matrix")

    R = np.asarray(c.R_CtoI)
    need(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0, "camera.R_CtoI",
         "a rotation matrix")
    need(len(c.p_CinI) == 3, "camera.p_CinI", "3 numbers")
    d = cfg.descriptors
    for key in ("flip_base", "flip_per_rad", "flip_per_log_scale"):
        need(getattr(d, key) >= 0, f"descriptors.{key}", ">= 0")
    need(0 <= d.flip_max <= 0.5, "descriptors.flip_max", "in [0, 0.5]")
    need(0 <= d.lookalike_fraction <= 1, "descriptors.lookalike_fraction", "in [0, 1]")
    need(d.lookalike_group_size >= 2, "descriptors.lookalike_group_size", ">= 2")
    need(0 <= d.lookalike_bits <= 256, "descriptors.lookalike_bits", "in [0, 256]")
    need(0 <= d.outlier_rate < 1, "descriptors.outlier_rate", "in [0, 1)")
    n = cfg.init
    for key in ("sigma_theta", "sigma_p", "sigma_v", "sigma_bg", "sigma_ba", "real_static_gyro_std",
                "real_static_sigma_bg", "real_unknown_sigma_bg", "real_unknown_sigma_ba"):
        need(getattr(n, key) > 0, f"init.{key}", "> 0")
