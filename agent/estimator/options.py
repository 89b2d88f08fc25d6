"""Typed estimator options, loadable from a dict / TOML section (unknown keys rejected)."""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zenvio.config import from_mapping

INIT_MODES = ("given", "static", "dynamic", "auto")


@dataclass
class EstimatorOptions:
    """Options of the MSCKF + FEJ-SLAM estimator (defaults: CI-VIO paper Table I).

    num_clones: sliding-window size; max_slam: SLAM features kept in the state (3 AR, 5 ETH);
    max_msckf_per_update: cap on MSCKF features per frame (longest tracks first);
    chi2_multiplier: scales the 95 % chi-square gate; slam_init_track_length: clones a
    track must span before it may become a SLAM feature (0 = num_clones);
    min_track_length: observations an MSCKF feature needs; use_fej: first-estimate
    Jacobians for propagation and SLAM features; calib_extrinsics / calib_time_offset:
    online camera-IMU calibration (off by default); init_mode: "given" (the source's
    InitialState) | "static" (wait for the IMU at rest) | "dynamic" (visual-inertial
    initialization in motion, dynamic_init.py) | "auto" (static when the window is still,
    else dynamic: what a source without an InitialState gets, agent.variants);
    static_window_s / static_gyro_thresh: static-initialization window and motion
    threshold (rad/s); dynamic_window_s: the dynamic initialization's window of frames
    and IMU (s); dynamic_min_tracks / dynamic_min_parallax_deg: tracks (seen in >= 3 of
    its frames) and median rotation-compensated parallax it needs; dynamic_sigma_bg /
    dynamic_sigma_ba: its bias priors about 0 (rad/s, m/s^2); dynamic_max_sigma_tilt_deg /
    dynamic_max_sigma_v_mps: the widest roll/pitch and velocity sigma it accepts;
    dynamic_cov_inflation: factor on its covariance (2: the refinement leaves out the IMU
    noise between frames and the biases' nonlinearity; measured in bench/results/vi_init.md,
    init NEES ~3 of 5 against ~6 with 1); triangulation_min_depth_m / max_depth_m: accepted depths;
    max_triangulation_iters: Gauss-Newton iterations; max_baseline_ratio: reject a
    triangulated feature whose depth exceeds this many times the longest camera baseline
    of its track (low parallax: the linearization is poor and the update overconfident,
    OpenVINS' max_baseline check; with it the room/EuRoC NEES drops from ~6 to ~2-4);
    zupt: zero-velocity update when the median feature disparity over the last
    zupt_window frames is below zupt_max_disparity_px (static device: MSCKF features
    then have no parallax and the window drifts), velocity noise zupt_sigma_mps; sigma_* : priors of calibration
    states when calibrated online; calib_intrinsics: online camera intrinsics zeta =
    (fx, fy, cx, cy, k1, k2, p1, p2) (off by default) with prior sigmas
    sigma_intrinsic_focal_px, sigma_intrinsic_center_px, sigma_intrinsic_radial (k1, k2),
    sigma_intrinsic_tangential (p1, p2).
    """

    num_clones: int = 11
    max_slam: int = 5
    max_msckf_per_update: int = 40
    chi2_multiplier: float = 1.0
    slam_init_track_length: int = 0
    min_track_length: int = 3
    use_fej: bool = True
    calib_extrinsics: bool = False
    calib_time_offset: bool = False
    init_mode: str = "given"
    static_window_s: float = 1.0
    static_gyro_thresh: float = 0.05
    dynamic_window_s: float = 1.5
    dynamic_min_tracks: int = 15
    dynamic_min_parallax_deg: float = 2.0
    dynamic_sigma_bg: float = 0.02
    dynamic_sigma_ba: float = 0.1
    dynamic_max_sigma_tilt_deg: float = 2.0
    dynamic_max_sigma_v_mps: float = 0.15
    dynamic_cov_inflation: float = 2.0
    triangulation_min_depth_m: float = 0.1
    triangulation_max_depth_m: float = 60.0
    max_triangulation_iters: int = 8
    max_baseline_ratio: float = 30.0
    zupt: bool = True
    zupt_max_disparity_px: float = 2.0
    zupt_window: int = 5
    zupt_sigma_mps: float = 0.03
    sigma_extrinsic_rot_rad: float = 0.005
    sigma_extrinsic_pos_m: float = 0.01
    sigma_time_offset_s: float = 0.005
    calib_intrinsics: bool = False
    sigma_intrinsic_focal_px: float = 1.0
    sigma_intrinsic_center_px: float = 1.0
    sigma_intrinsic_radial: float = 0.005
    sigma_intrinsic_tangential: float = 0.001

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the offending field."""
        if self.num_clones < 3:
            raise ValueError(f"estimator option num_clones must be >= 3, got {self.num_clones}")
        if self.max_slam < 0:
            raise ValueError(f"estimator option max_slam must be >= 0, got {self.max_slam}")
        if self.max_msckf_per_update < 1:
            raise ValueError("estimator option max_msckf_per_update must be >= 1")
        if not self.chi2_multiplier > 0:
            raise ValueError("estimator option chi2_multiplier must be > 0")
        if self.min_track_length < 2:
            raise ValueError("estimator option min_track_length must be >= 2")
        if self.init_mode not in INIT_MODES:
            raise ValueError(
                f"estimator option init_mode must be one of {INIT_MODES}, got {self.init_mode!r}")
        if not self.dynamic_window_s > 0:
            raise ValueError(f"estimator option dynamic_window_s must be > 0, got {self.dynamic_window_s}")
        if self.dynamic_min_tracks < 3:
            raise ValueError(f"estimator option dynamic_min_tracks must be >= 3, got {self.dynamic_min_tracks}")
        for name in ("dynamic_sigma_bg", "dynamic_sigma_ba", "dynamic_max_sigma_tilt_deg", "dynamic_max_sigma_v_mps",
                     "dynamic_cov_inflation"):
            if not getattr(self, name) > 0:
                raise ValueError(f"estimator option {name} must be > 0, got {getattr(self, name)}")
        for name in ("sigma_intrinsic_focal_px", "sigma_intrinsic_center_px",
                     "sigma_intrinsic_radial", "sigma_intrinsic_tangential"):
            if not getattr(self, name) > 0:
                raise ValueError(f"estimator option {name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.triangulation_min_depth_m < self.triangulation_max_depth_m:
            raise ValueError("estimator options triangulation_min_depth_m/max_depth_m invalid")

    @property
    def slam_track_length(self) -> int:
        return self.slam_init_track_length or self.num_clones

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "estimator") -> "EstimatorOptions":
        """Build from a mapping (zenvio.config): an unknown key or a wrongly typed value
        raises ValueError naming ``where.key``."""
        return from_mapping(cls, data, where)

    @classmethod
    def from_toml(cls, path: str | Path, section: str = "estimator") -> "EstimatorOptions":
        """Load the ``[section]`` table of a TOML file (missing section = defaults)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"estimator options file not found: {path}")
        with path.open("rb") as fh:
            data = tomllib.load(fh)
        table = data
        for part in section.split("."):
            table = table.get(part, {}) if isinstance(table, dict) else {}
        return cls.from_dict(table, where=f"{path}:{section}")

    @property
    def sigma_intrinsics(self) -> tuple[float, ...]:
        """(8,) prior sigmas of zeta = (fx, fy, cx, cy, k1, k2, p1, p2)."""
        f, c = self.sigma_intrinsic_focal_px, self.sigma_intrinsic_center_px
        k, p = self.sigma_intrinsic_radial, self.sigma_intrinsic_tangential
        return (f, f, c, c, k, k, p, p)

    def replace(self, **changes: Any) -> "EstimatorOptions":
        return dataclasses.replace(self, **changes)
