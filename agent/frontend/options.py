"""Typed options of the monocular image front-end, loadable from a TOML ``[frontend]`` table.

Bad values raise ``ValueError`` naming the field (``frontend: klt_window: expected ...``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from zenvio.config import from_mapping

DETECTORS = ("shi_tomasi", "fast")
RANSAC_MODELS = ("fundamental", "essential", "none")
EQUALIZERS = ("none", "global", "clahe")


@dataclass
class FrontendOptions:
    """Settings of ``Tracker`` (zenvio.agent.frontend.tracker). Pixels of the raw
    (distorted) image unless said otherwise; times in s.

    Detection (only when the live tracks fall below ``refill_fraction * num_features``):
      detector: "shi_tomasi" (cv2.goodFeaturesToTrack, minimum-eigenvalue score,
        ``quality_level`` relative to the strongest corner of the cell) or "fast"
        (cv2.FastFeatureDetector, intensity threshold ``fast_threshold``, strongest
        responses first).
      grid_cols x grid_rows cells; each cell is topped up to ceil(num_features / cells)
        tracks, so corners spread over the image instead of piling up on the strongest
        texture (EuRoC's checkerboard); a textureless cell leaves its share unfilled.
      min_distance_px: between new corners, and radius of the mask around live tracks.
      border_px: no corner is detected, and no track kept, closer than this to the edge.
    Tracking: pyramidal KLT (cv2.calcOpticalFlowPyrLK) with a ``klt_window`` x
      ``klt_window`` window on ``klt_levels`` pyramid levels above the image, at most
      ``klt_max_iters`` iterations / ``klt_epsilon`` px; then tracked back to the previous
      image, and a track whose round trip misses its start by more than
      ``fb_threshold_px`` is dropped (``math.inf`` turns the check off).
    Outliers: RANSAC of an epipolar model between the previous and the current frame on
      UNDISTORTED normalized coordinates (zenvio.geometry.camera.undistort; identity K):
      "fundamental" (7/8-point, cv2.findFundamentalMat), "essential" (5-point,
      cv2.findEssentialMat) or "none"; ``ransac_threshold_px`` is the point-to-epipolar-
      line distance in pixels, divided by the mean focal length before use; skipped with
      fewer than ``ransac_min_tracks`` tracks.
    Exposure: ``equalize`` every image before detection, tracking and description:
      "global" (cv2.equalizeHist), "clahe" (cv2.createCLAHE, ``clahe_clip`` clip limit,
      ``clahe_tiles`` x ``clahe_tiles`` tiles) or "none".
    Descriptors: ORB (cv2.ORB_create) at every track, refreshed every ``describe_every``-th
      frame (a new track is described at once; between refreshes a track carries its last
      descriptor, which a frame changes by a median 4 bits); ``orb_oriented``
      steers each one by ORB's intensity-centroid angle (cv2.ORB.compute keeps the angle
      of the keypoint it is given, so the tracker computes it); tracks closer than
      ``orb_edge_px`` to the edge (ORB's edgeThreshold: ORB drops those keypoints) carry
      an all-zero descriptor (zenvio.agent.frontend.tracker says why that is safe).

    Stereo is out of scope: one camera, one Tracker, no cross-camera tracks.

    Why these defaults: measured by bench/frontend_speed.py (bench/results/frontend.md,
    one option changed at a time) on EuRoC V1_01's 95 real 752x480 cam0 frames (static:
    203 tracks every frame, survival 1.000), on pans made from them (known rotations,
    peak 20 and 40 px/frame) and a per-frame gain flicker of +-15 %:
      - shi_tomasi: 76 cam0-cam1 matches on their epipolar line per pair, against 68-69
        with FAST (threshold 20 or 10), and at 40 px/frame at least 145 tracks per frame
        against 103-121; FAST's detection is cheaper (6.9-7.2 vs 8.0 ms/frame on that pan).
      - num_features 200, refill_fraction 0.8: 150 leaves 116 tracks at worst at 40
        px/frame; 300 costs +31 % (6.1 vs 4.7 ms/frame) and survives less (0.861 vs
        0.878); refilling at 0.5 drops to 100 tracks at 20 px/frame, at 1.0 (every frame)
        costs +20 % at 40 px/frame.
      - grid 4x3, min_distance_px 10: against 8x5 (perfectly even, spread 39.9 of 40 grid
        cells vs 31.1), 76 instead of 57 verified cam0-cam1 matches per pair and survival
        0.878 instead of 0.859 at 40 px/frame (a fine grid forces weak corners into bland
        cells); 15 / 25 px spacing: 59 / 36 matches and lower survival.
      - klt_window 15, klt_levels 3 (OpenVINS' window too): against 21 px, 18 % faster
        (4.69 vs 5.70 ms/frame on the real slice, 7.99 vs 8.81 at 40 px/frame) and less
        drift (p95 1.80 / 2.16 vs 1.91 / 2.32 px from the true warp at 20 / 40 px/frame),
        for survival 0.878 instead of 0.892 at 40 px/frame (0.967 vs 0.970 at 20): chosen
        for the whole agent's per-frame budget (bench/results/agent_speed.md); 31 px
        survives more (0.914) at twice the time and 30 % more drift. 2 levels lose survival
        at 40 px/frame (0.672); 4 levels gain some (0.897) for +15 % time on the real slice.
      - fb_threshold_px 0.5: without the check the p95 drift at 40 px/frame doubles (4.90 px);
        0.25 / 1.0 change it by < 3 %.
      - ransac fundamental, 1 px: as good as essential on the tests' two-depth pair and the
        sequences, and cheaper (7/8-point); 1 px leaves room for the lens model (85 % of
        cam0-cam1 matches lie within 1 px of their calibrated epipolar line) above KLT's
        error (the 0.5 px round trip). With no parallax (a still or purely rotating camera,
        one plane) no epipolar model can tell a wrongly moved patch from a near object:
        then the forward-backward check is the guard.
      - equalize global: under the flicker 1.000 survival, against 0.959 with CLAHE and
        0.675 without (KLT assumes constant brightness: after a 30 % exposure step 12 % of
        the tracks survive unequalized, all of them equalized); +0.35 ms per frame against
        CLAHE's +2 ms. CLAHE is for locally lit scenes; both keep tracks in a 10x
        darkened copy (tests).
      - orb_oriented: with cam1's image rolled 30 deg, 57 verified matches per pair against
        0 upright (84 vs 76 without roll); frame to frame a track's descriptor changes by
        a median of 4-9 bits, within the database's 80-bit gate for > 97 %.
      - describe_every 3: ORB at every track costs 5.51 ms/frame on the real slice against
        4.69 (every second frame: 5.03); refreshing every third frame (new tracks at once)
        keeps the overhead over the raw detection + KLT calls at 1.21-1.27x; a carried
        descriptor is at most two frames old (a few bits, within the 80-bit gate), and the
        cam0-cam1 matches of the sequence (first table) stay 88 per pair.
      - orb_edge_px 31 (ORB's default): 16 describes more tracks (+4 % verified matches) on
        reflected image borders, at a lower verified share (0.83 vs 0.85); 17 % of the real
        slice's tracks carry zero descriptors.
    """

    detector: str = "shi_tomasi"
    num_features: int = 200
    refill_fraction: float = 0.8
    grid_cols: int = 4
    grid_rows: int = 3
    min_distance_px: float = 10.0
    border_px: int = 4
    quality_level: float = 0.01
    fast_threshold: int = 20
    klt_window: int = 15
    klt_levels: int = 3
    klt_max_iters: int = 30
    klt_epsilon: float = 0.01
    fb_threshold_px: float = 0.5
    ransac: str = "fundamental"
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 1000
    ransac_min_tracks: int = 12
    equalize: str = "global"
    clahe_clip: float = 2.0
    clahe_tiles: int = 8
    orb_oriented: bool = True
    orb_edge_px: int = 31
    describe_every: int = 3

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Range checks; raises ValueError('<field>: expected ..., got ...')."""

        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise ValueError(f"{key}: expected {what}, got {getattr(self, key)!r}")

        need(self.detector in DETECTORS, "detector", f"one of {DETECTORS}")
        need(self.num_features >= 1, "num_features", ">= 1")
        need(0.0 < self.refill_fraction <= 1.0, "refill_fraction", "in (0, 1]")
        need(self.grid_cols >= 1, "grid_cols", ">= 1")
        need(self.grid_rows >= 1, "grid_rows", ">= 1")
        need(self.min_distance_px >= 1.0, "min_distance_px", ">= 1")
        need(self.border_px >= 0, "border_px", ">= 0")
        need(0.0 < self.quality_level < 1.0, "quality_level", "in (0, 1)")
        need(1 <= self.fast_threshold <= 255, "fast_threshold", "in [1, 255]")
        need(self.klt_window >= 5 and self.klt_window % 2 == 1, "klt_window", "an odd integer >= 5")
        need(0 <= self.klt_levels <= 8, "klt_levels", "in [0, 8]")
        need(self.klt_max_iters >= 1, "klt_max_iters", ">= 1")
        need(self.klt_epsilon > 0.0, "klt_epsilon", "> 0")
        need(self.fb_threshold_px > 0.0, "fb_threshold_px", "> 0 (math.inf: no check)")
        need(self.ransac in RANSAC_MODELS, "ransac", f"one of {RANSAC_MODELS}")
        need(math.isfinite(self.ransac_threshold_px) and self.ransac_threshold_px > 0.0,
             "ransac_threshold_px", "a finite number > 0")
        need(0.0 < self.ransac_confidence < 1.0, "ransac_confidence", "in (0, 1)")
        need(self.ransac_max_iters >= 1, "ransac_max_iters", ">= 1")
        need(self.ransac_min_tracks >= 8, "ransac_min_tracks", ">= 8 (the 8-point model needs them)")
        need(self.equalize in EQUALIZERS, "equalize", f"one of {EQUALIZERS}")
        need(self.clahe_clip > 0.0, "clahe_clip", "> 0")
        need(1 <= self.clahe_tiles <= 64, "clahe_tiles", "in [1, 64]")
        need(self.describe_every >= 1, "describe_every", ">= 1")
        need(self.orb_edge_px >= 16, "orb_edge_px",
             ">= 16 (ORB's 31 px patch, rotated, must fit inside the image)")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "frontend") -> FrontendOptions:
        """Options from a mapping (a TOML table, zenvio.config): an unknown key or a wrongly
        typed value raises ValueError naming ``where.key``."""
        return from_mapping(cls, data, where)

    def replace(self, **changes: Any) -> FrontendOptions:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)
