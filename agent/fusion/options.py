"""Typed options of cooperative fusion (CI-VIO §IV-C/D, §V), loadable from a TOML table."""
from __future__ import annotations

from dataclasses import dataclass, field

from zenvio.agent.fusion.peer_frames import PeerFrameOptions
from zenvio.config import from_mapping
from zenvio.places import PlacesOptions

WEIGHTS = ("fixed", "trace", "det", "naive")
# what --ci-weights offers (naive ignores the cross-correlations: comparisons only)
CLI_WEIGHTS = ("fixed", "trace", "det")
FRAMES = ("shared", "own")


def _default_places() -> PlacesOptions:
    # Only the window matters for common VIO features (tracks live a few seconds), so
    # keyframes older than that are useless: keep the database small.
    return PlacesOptions(max_age_s=3.0)


@dataclass
class FusionOptions:
    """w_other: fixed CI weight of each other robot (paper §V: 0.001); weights: "fixed", the
    optimal "trace" / "det" criterion ([24]: per update, the weights that minimize the
    trace / log-determinant of the posterior, searched from the fixed ones and never worse
    than them; zenvio.agent.fusion.ci.optimal_weights), or "naive" (plain EKF ignoring the unknown
    cross-correlations: inconsistent, for comparison only); w_other_constraint and
    constraint_sigma_m: CI weight and synthetic noise (m) of the SLAM-feature constraint
    update of dc-full-window (paper §V: 0.005, 2 cm); delay_frames: frames between an agent
    sharing and the others using it (the in-process model of the network, >= 0);
    keyframe_every / query_every: share a keyframe / query the database every N frames;
    keyframe_max_age_s: only keyframes this recent are queried; min_other_obs: a common
    feature needs this many observations in the other robot's window (>= 2: the split
    projection needs the other's observations to constrain the feature); gate_prob:
    chi-square probability of the joint-row gate (computed with the plain, un-intersected
    covariances, so a wrong association fails it); places: keyframe-database options.

    frames: "shared" (every agent in one world frame: the peers' data are used as sent) or
    "own" (each agent in its own gravity-aligned frame: the 4-dof transform to each peer
    is estimated from common features first, zenvio.agent.fusion.peer_frames, and a peer is fused
    only once aligned). align_*: that estimator's settings (PeerFrameOptions without the
    prefix: max_pairs, every, min_inliers, inlier_threshold_m, max_yaw_sigma_deg,
    max_pos_sigma_m, max_point_sigma_m); unused with frames = "shared".

    budget_ms: per-frame budget (ms) of the deferrable fusion work — the keyframe queries
    (descriptor matching and two-view verification) against the others' live keyframes and
    their history — (0: no budget, every query in its own frame, as before issue #27). The
    budget is a credit: each frame adds budget_ms (up to one frame's budget, or the next
    query's expected cost if larger), each query done takes its time off; a query whose
    expected cost (its kind's running mean) exceeds the credit waits in a queue, done oldest
    first in later frames before their common update; budget_queue bounds that queue (the
    oldest is dropped when a new one does not fit). The common updates of the tracks the
    estimator consumed are never deferred. What was deferred, dropped and how long it
    waited is counted (``budget_*``).
    """

    w_other: float = 0.001
    w_other_constraint: float = 0.005
    constraint_sigma_m: float = 0.02
    weights: str = "fixed"
    delay_frames: int = 1
    keyframe_every: int = 1
    query_every: int = 2
    keyframe_max_age_s: float = 3.0
    min_other_obs: int = 2
    gate_prob: float = 0.99
    places: PlacesOptions = field(default_factory=_default_places)
    share_every: int = 1
    history_keyframe_period_s: float = 1.0
    history_max_keyframes: int = 3000
    history_max_windows: int = 600
    history_min_age_s: float = 3.0
    history_windows_per_track: int = 3
    history_max_components: int = 12
    frames: str = "shared"
    align_max_pairs: int = 300
    align_every: int = 10
    align_min_inliers: int = 15
    align_inlier_threshold_m: float = 0.15
    align_max_yaw_sigma_deg: float = 2.0
    align_max_pos_sigma_m: float = 0.10
    align_max_point_sigma_m: float = 0.15
    budget_ms: float = 0.0
    budget_queue: int = 4

    def __post_init__(self) -> None:
        if not 0.0 < self.w_other < 0.5:
            raise ValueError(f"fusion option w_other must be in (0, 0.5), got {self.w_other}")
        if self.weights not in WEIGHTS:
            raise ValueError(f"fusion option weights must be one of {WEIGHTS}, got {self.weights!r}")
        if not 0.0 < self.w_other_constraint < 0.5:
            raise ValueError(f"fusion option w_other_constraint must be in (0, 0.5), got {self.w_other_constraint}")
        if not self.constraint_sigma_m > 0.0:
            raise ValueError(f"fusion option constraint_sigma_m must be > 0, got {self.constraint_sigma_m}")
        if self.delay_frames < 0:
            raise ValueError(f"fusion option delay_frames must be >= 0, got {self.delay_frames}")
        for name in ("keyframe_every", "query_every", "share_every", "history_max_keyframes",
                     "history_max_windows", "history_windows_per_track", "history_max_components"):
            if getattr(self, name) < 1:
                raise ValueError(f"fusion option {name} must be >= 1, got {getattr(self, name)}")
        if self.min_other_obs < 2:
            raise ValueError(f"fusion option min_other_obs must be >= 2, got {self.min_other_obs}")
        for name in ("history_keyframe_period_s", "history_min_age_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"fusion option {name} must be >= 0, got {getattr(self, name)}")
        if self.history_max_components * self.w_other >= 0.5:
            raise ValueError(f"fusion option history_max_components ({self.history_max_components}) times w_other "
                             f"({self.w_other}) must stay below 0.5 (the weight left to the own state)")
        if self.frames not in FRAMES:
            raise ValueError(f"fusion option frames must be one of {FRAMES}, got {self.frames!r}")
        for name in ("align_max_pairs", "align_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"fusion option {name} must be >= 1, got {getattr(self, name)}")
        if self.align_min_inliers < 3 or self.align_min_inliers > self.align_max_pairs:
            raise ValueError(f"fusion option align_min_inliers must be in [3, align_max_pairs], "
                             f"got {self.align_min_inliers}")
        for name in ("align_inlier_threshold_m", "align_max_yaw_sigma_deg", "align_max_pos_sigma_m",
                     "align_max_point_sigma_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"fusion option {name} must be > 0, got {getattr(self, name)}")
        if not self.budget_ms >= 0.0:
            raise ValueError(f"fusion option budget_ms must be >= 0 (0: no budget), got {self.budget_ms}")
        if self.budget_queue < 1:
            raise ValueError(f"fusion option budget_queue must be >= 1, got {self.budget_queue}")
        if not 0.0 < self.gate_prob < 1.0:
            raise ValueError(f"fusion option gate_prob must be in (0, 1), got {self.gate_prob}")

    def peer_frame_options(self):
        """The align_* settings as zenvio.agent.fusion.peer_frames.PeerFrameOptions."""

        return PeerFrameOptions(max_pairs=self.align_max_pairs, every=self.align_every,
                                min_inliers=self.align_min_inliers,
                                inlier_threshold_m=self.align_inlier_threshold_m,
                                max_yaw_sigma_deg=self.align_max_yaw_sigma_deg,
                                max_pos_sigma_m=self.align_max_pos_sigma_m,
                                max_point_sigma_m=self.align_max_point_sigma_m)

    @classmethod
    def from_dict(cls, data: dict, where: str = "fusion") -> "FusionOptions":
        """Build from a TOML table; an unknown key raises naming it."""
        data = dict(data)
        places = data.pop("places", None)
        if places is not None and not isinstance(places, PlacesOptions):
            # The places table names its own keys and runs its own range checks.
            places = PlacesOptions.from_dict(places, f"{where}.places")
        if places is not None:
            data["places"] = places
        return from_mapping(cls, data, where)
