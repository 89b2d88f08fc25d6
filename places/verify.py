"""Two-view geometric verification of descriptor matches (OpenCV RANSAC).

Keypoints are normalized (undistorted, identity intrinsics), so the calibrated model
applies: the essential matrix E = [t]x R with x_K^T E x_Q = 0 (5 dof, 5-point minimal
solver). It is the better check than the fundamental matrix here: fewer degrees of
freedom leave wrong correspondences less room to fit by chance, a planar scene (a
table top, a wall) is not degenerate for it, and it yields the relative pose. The
fundamental matrix (7 dof) is kept as an option for comparison. The threshold is a
Sampson distance in normalized units (pixels / focal length).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Verification:
    """inliers (K,) bool mask over the input pairs; R_QtoK (3,3), p_QinK_unit (3,) or None."""

    inliers: np.ndarray
    R_QtoK: np.ndarray | None = None
    p_QinK_unit: np.ndarray | None = None

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def iterations_needed(inlier_ratio: float, sample_size: int, confidence: float) -> int:
    """RANSAC iterations that draw one all-inlier sample with probability ``confidence``
    when a fraction ``inlier_ratio`` of the pairs are inliers: log(1-c) / log(1-w^s)."""
    w_s = float(inlier_ratio) ** sample_size
    if w_s >= 1.0:
        return 1
    if w_s <= 0.0:
        return 10**6
    return int(np.ceil(np.log(1.0 - confidence) / np.log(1.0 - w_s)))


def _usac_params(threshold: float, confidence: float, max_iters: int, seed: int):
    params = cv2.UsacParams()
    params.threshold = float(threshold)
    params.confidence = float(confidence)
    params.maxIterations = int(max_iters)
    params.randomGeneratorState = int(seed) & 0x7FFFFFFF  # seeded: same input, same result
    return params


def verify_two_view(
    xy_q: np.ndarray,
    xy_k: np.ndarray,
    *,
    model: str = "essential",
    threshold: float = 0.006,
    confidence: float = 0.999,
    max_iters: int = 1000,
    seed: int = 0,
    relative_pose: bool = True,
) -> Verification:
    """RANSAC inliers of matched normalized points xy_q, xy_k (K, 2) under ``model``.

    OpenCV's USAC (SPRT early termination, local optimisation) with a seeded random
    state, so the same input always gives the same result. relative_pose False: skip the
    essential matrix's decomposition (R_QtoK, p_QinK_unit stay None; the inliers are the
    same), for callers that use the inliers only.
    """
    xy_q = np.ascontiguousarray(xy_q, dtype=np.float64).reshape(-1, 2)
    xy_k = np.ascontiguousarray(xy_k, dtype=np.float64).reshape(-1, 2)
    n = len(xy_q)
    none = Verification(np.zeros(n, dtype=bool))
    if n < 8:
        return none
    params = _usac_params(threshold, confidence, max_iters, seed)
    if model == "essential":
        eye, nodist = np.eye(3), np.zeros((1, 4))
        try:
            E, mask = cv2.findEssentialMat(xy_q, xy_k, eye, eye, nodist, nodist, params)
        except cv2.error:  # degenerate input (e.g. all points identical)
            return none
        if E is None or mask is None or E.shape[0] < 3:
            return none
        E = E[:3]  # several 3x3 solutions may be stacked: the first is OpenCV's best
        inliers = mask.reshape(-1).astype(bool)
        if inliers.sum() < 5 or not relative_pose:
            return Verification(inliers)
        _, R, t, _ = cv2.recoverPose(E, xy_q, xy_k, eye, mask=mask.copy())
        return Verification(inliers, R_QtoK=R, p_QinK_unit=t.reshape(3))
    if model == "fundamental":
        try:
            F, mask = cv2.findFundamentalMat(xy_q, xy_k, params)
        except cv2.error:
            return none
        if F is None or mask is None:
            return none
        return Verification(mask.reshape(-1).astype(bool))
    raise ValueError(f"zenvio.places.verify: unknown model {model!r}")
