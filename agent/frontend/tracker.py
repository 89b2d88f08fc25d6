"""The monocular KLT tracker: an (H, W) uint8 image in, a zenvio.sensors.CameraFrame out.

Per frame (every step an OpenCV call; the code here is bookkeeping):

1. histogram equalization (cv2.equalizeHist by default, or CLAHE, or none); the image is
   kept for the next frame (each KLT call builds its own pyramids: OpenCV's Python
   binding cannot take the pyramid of cv2.buildOpticalFlowPyramid in place of an image,
   "prevImg is not a numpy array");
2. the previous frame's tracks: pyramidal KLT forward (cv2.calcOpticalFlowPyrLK), back
   again from where they landed, dropped when the round trip misses by more than
   ``fb_threshold_px`` ("fb"), when KLT loses them ("klt") or when they leave the image
   ("border");
3. RANSAC of the epipolar geometry between the two frames on undistorted normalized
   coordinates (zenvio.geometry.camera.undistort, the project's one undistortion rule):
   the outliers are dropped ("ransac");
4. below ``refill_fraction * num_features`` tracks: new corners per grid cell (Shi-Tomasi
   or FAST) outside a mask of radius ``min_distance_px`` around the live tracks, each with
   a new id;
5. ORB descriptors (cv2.ORB.compute) at every track, steered by ORB's intensity-centroid
   angle; a track within ``orb_edge_px`` of the edge, where ORB computes nothing, carries
   32 zero bytes.

All-zero descriptors: a real ORB descriptor has about 128 of its 256 bits set, so a zero
one is ~128 bits from any real descriptor, beyond the keyframe database's 80-bit gate.
Two zero descriptors are 0 bits apart, though: zenvio.places matches and votes with none
of them (``descriptors.any(axis=1)``), and any other consumer should drop them the same way.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from zenvio.agent.frontend.options import FrontendOptions
from zenvio.geometry.camera import undistort
from zenvio.sensors import DESCRIPTOR_BYTES, CameraFrame, CameraModel

LOSS_REASONS = ("klt", "border", "fb", "ransac")
STATS_KEPT = 1200           # per-frame statistics kept on a tracker (a minute at 20 Hz)
ORB_PATCH = 31              # ORB's descriptor patch (px), OpenCV's default
_HALF = ORB_PATCH // 2
# ORB's intensity-centroid disc (radius 15 px) and its coordinates, for the orientation.
_v, _u = np.mgrid[-_HALF:_HALF + 1, -_HALF:_HALF + 1]
_DISC = (_u * _u + _v * _v) <= _HALF * _HALF
_U = np.where(_DISC, _u, 0).astype(np.float32).ravel()
_V = np.where(_DISC, _v, 0).astype(np.float32).ravel()


@dataclass
class FrameStats:
    """What one ``Tracker.track`` call did: t s; tracks out; new tracks; lost tracks by
    reason (LOSS_REASONS); ms: wall time of the call; stage_ms: its parts (ms)."""

    t: float
    tracks: int
    new: int
    lost: dict[str, int]
    ms: float
    stage_ms: dict[str, float] = field(default_factory=dict)


class Tracker:
    """KLT feature tracker of one camera (module docstring).

    ``track(t, image)`` takes the camera's (height, width) uint8 images in time order and
    returns CameraFrames whose track ids (int64, from 0) stay with a corner for as long as
    it is tracked and are never reused. ``stats`` holds the last STATS_KEPT FrameStats.
    """

    def __init__(self, camera: CameraModel, options: FrontendOptions | None = None) -> None:
        self.camera = camera
        self.options = o = options if options is not None else FrontendOptions()
        self._win = (o.klt_window, o.klt_window)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, o.klt_max_iters, o.klt_epsilon)
        self._clahe = cv2.createCLAHE(o.clahe_clip, (o.clahe_tiles, o.clahe_tiles)) if o.equalize == "clahe" else None
        self._fast = cv2.FastFeatureDetector_create(o.fast_threshold, True) if o.detector == "fast" else None
        self._orb = cv2.ORB_create(edgeThreshold=o.orb_edge_px, patchSize=ORB_PATCH)
        self._ransac_threshold = o.ransac_threshold_px / (0.5 * (camera.fx + camera.fy))
        self._cells = _grid(camera.width, camera.height, o.grid_cols, o.grid_rows)
        self._per_cell = math.ceil(o.num_features / len(self._cells))
        self._xs = np.array([c[0] for c in self._cells[:o.grid_cols]][1:])   # inner cell edges (px)
        self._ys = np.array([c[1] for c in self._cells[::o.grid_cols]][1:])
        self.stats: deque[FrameStats] = deque(maxlen=STATS_KEPT)
        self._next_id = 0
        self.reset()

    def reset(self) -> None:
        """Forget every track (the next image starts afresh; ids keep counting up)."""
        self._prev: np.ndarray | None = None           # the previous (equalized) image
        self._pts = np.zeros((0, 2), np.float32)       # (N, 2) distorted px, previous frame
        self._xn = np.zeros((0, 2))                     # (N, 2) their normalized coordinates
        self._ids = np.zeros(0, np.int64)
        self._desc = np.zeros((0, DESCRIPTOR_BYTES), np.uint8)  # (N, 32) their last descriptors
        self._frame = 0

    @property
    def last(self) -> FrameStats | None:
        """The statistics of the latest frame (None before the first)."""
        return self.stats[-1] if self.stats else None

    # ------------------------------------------------------------------ the frame step
    def track(self, t: float, image: np.ndarray) -> CameraFrame:
        """Track into one image: t s, image (height, width) uint8 -> CameraFrame with
        track_ids (M,) int64, uv (M, 2) distorted px, descriptors (M, 32) uint8."""
        t = float(t)
        img = self._checked(t, image)
        o = self.options
        clock = time.perf_counter()
        start = clock
        stage: dict[str, float] = {}

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            stage[name] = stage.get(name, 0.0) + (now - clock) * 1e3
            clock = now

        if o.equalize == "global":
            img = cv2.equalizeHist(img)
            lap("equalize")
        elif o.equalize == "clahe":
            img = self._clahe.apply(img)
            lap("equalize")
        elif img is image:
            img = img.copy()    # kept as the next KLT's reference: the caller may reuse its buffer

        lost = dict.fromkeys(LOSS_REASONS, 0)
        pts, xn, ids = self._pts, self._xn, self._ids
        if self._prev is not None and len(pts):
            pts, xn, ids = self._follow(img, pts, xn, ids, lost, lap)

        new = 0
        if len(pts) < o.refill_fraction * o.num_features:
            corners = self._detect(img, pts)
            xc = undistort(self.camera, corners)
            ray = np.isfinite(xc).all(axis=1)  # only corners with a ray (fisheye image corners)
            corners, xc = corners[ray], xc[ray]
            new = len(corners)
            if new:
                pts = np.concatenate([pts, corners])
                xn = np.concatenate([xn, xc])
                ids = np.concatenate([ids, np.arange(self._next_id, self._next_id + new, dtype=np.int64)])
                self._next_id += new
            lap("detect")

        if self._frame % o.describe_every == 0 or not len(self._ids):
            descriptors = self._describe(img, pts)
        else:  # refresh only the new tracks; the others keep theirs (ids grow, so both sort alike)
            descriptors = np.zeros((len(ids), DESCRIPTOR_BYTES), np.uint8)
            old = np.searchsorted(self._ids, ids)
            known = (old < len(self._ids)) & (self._ids[np.minimum(old, len(self._ids) - 1)] == ids)
            descriptors[known] = self._desc[old[known]]
            if (~known).any():
                descriptors[~known] = self._describe(img, pts[~known])
        lap("orb")
        self._frame += 1

        self._prev, self._pts, self._xn, self._ids, self._desc = img, pts, xn, ids, descriptors
        self.stats.append(FrameStats(t, len(ids), new, lost, (time.perf_counter() - start) * 1e3, stage))
        return CameraFrame(t=t, track_ids=ids.copy(), uv=pts.astype(np.float64), descriptors=descriptors)

    def _checked(self, t: float, image) -> np.ndarray:
        if not math.isfinite(t):
            raise ValueError(f"frontend: image time {t!r} is not finite")
        if not isinstance(image, np.ndarray):   # bad input is a ValueError (zenvio.lifecycle)
            raise ValueError(  # noqa: TRY004
                f"frontend: expected a numpy image, got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise ValueError(f"frontend: expected an 8-bit grey image (uint8), got {image.dtype}")
        want = (self.camera.height, self.camera.width)
        if image.shape != want:
            raise ValueError(f"frontend: expected a {want[1]}x{want[0]} grey image "
                             f"(shape {want}), got shape {image.shape}")
        return np.ascontiguousarray(image)

    def _follow(self, img, pts, xn, ids, lost, lap):
        """KLT forward and back, the border, RANSAC: the surviving (pts, xn, ids)."""
        o = self.options
        lk = {"winSize": self._win, "maxLevel": o.klt_levels, "criteria": self._criteria}
        p0 = pts.reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, img, p0, None, **lk)
        ok = st.ravel() == 1
        keep = np.flatnonzero(ok)
        if len(keep):
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(img, self._prev, p1[keep], None, **lk)
            ok[keep[st_b.ravel() != 1]] = False
        lost["klt"] = int(np.count_nonzero(~ok))
        p1 = p1.reshape(-1, 2)
        b = o.border_px
        inside = (p1[:, 0] >= b) & (p1[:, 1] >= b) & \
                 (p1[:, 0] <= self.camera.width - 1 - b) & (p1[:, 1] <= self.camera.height - 1 - b)
        lost["border"] = int(np.count_nonzero(ok & ~inside))
        ok &= inside
        if len(keep) and math.isfinite(o.fb_threshold_px):
            fb = np.full(len(pts), np.inf)
            fb[keep] = np.linalg.norm(back.reshape(-1, 2) - pts[keep], axis=1)
            bad = ok & ~(fb <= o.fb_threshold_px)
            lost["fb"] = int(np.count_nonzero(bad))
            ok &= ~bad
        pts, xn_prev, ids = p1[ok], xn[ok], ids[ok]
        lap("klt")
        xn = undistort(self.camera, pts)
        ray = np.isfinite(xn).all(axis=1)  # a fisheye corner past 90 degrees has no ray: lost
        if not ray.all():
            lost["border"] += int(np.count_nonzero(~ray))
            pts, xn, xn_prev, ids = pts[ray], xn[ray], xn_prev[ray], ids[ray]
        if o.ransac != "none" and len(pts) >= o.ransac_min_tracks:
            inl = self._ransac(xn_prev, xn)
            if inl is not None:
                lost["ransac"] = int(np.count_nonzero(~inl))
                pts, xn, ids = pts[inl], xn[inl], ids[inl]
        lap("ransac")
        return pts, xn, ids

    def _ransac(self, xn0: np.ndarray, xn1: np.ndarray) -> np.ndarray | None:
        """(N,) bool inliers of the epipolar model between normalized point sets (N, 2);
        None when OpenCV finds no model (then nothing is dropped)."""
        o = self.options
        if o.ransac == "fundamental":
            model, mask = cv2.findFundamentalMat(xn0, xn1, cv2.FM_RANSAC, self._ransac_threshold,
                                                 o.ransac_confidence, o.ransac_max_iters)
        else:
            model, mask = cv2.findEssentialMat(xn0, xn1, np.eye(3), cv2.RANSAC, o.ransac_confidence,
                                               self._ransac_threshold, o.ransac_max_iters)
        if model is None or mask is None:
            return None
        return mask.ravel() != 0

    # ------------------------------------------------------------------ detection
    def _detect(self, img: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """New corners (K, 2) float32 px: each grid cell topped up to its share of tracks,
        at least min_distance_px from every live track and from each other."""
        o = self.options
        h, w = img.shape
        r = max(1, round(o.min_distance_px))
        mask = np.zeros((h, w), np.uint8)
        b = o.border_px
        mask[b:h - b, b:w - b] = 255
        for x, y in pts:
            cv2.circle(mask, (round(float(x)), round(float(y))), r, 0, -1)
        have = np.zeros(len(self._cells), np.int64)
        if len(pts):
            have = np.bincount(self._cell_of(pts), minlength=len(self._cells))
        out = []
        for c, (x0, y0, x1, y1) in enumerate(self._cells):
            need = self._per_cell - int(have[c])
            if need <= 0:
                continue
            # Detect on the cell grown by a margin so that the corner score at the cell's
            # edge sees real neighbours (an ROI's own border is reflected: false corners);
            # the mask keeps the corners inside the cell proper.
            gx0, gy0, gx1, gy1 = max(0, x0 - 8), max(0, y0 - 8), min(w, x1 + 8), min(h, y1 + 8)
            roi_mask = np.zeros((gy1 - gy0, gx1 - gx0), np.uint8)
            roi_mask[y0 - gy0:y1 - gy0, x0 - gx0:x1 - gx0] = mask[y0:y1, x0:x1]
            if not roi_mask.any():
                continue
            roi = img[gy0:gy1, gx0:gx1]
            found = self._corners(roi, roi_mask, need)
            for x, y in found[:need]:
                x, y = float(x + gx0), float(y + gy0)
                out.append((x, y))
                cv2.circle(mask, (round(float(x)), round(float(y))), r, 0, -1)
        return np.asarray(out, np.float32).reshape(-1, 2)

    def _corners(self, roi: np.ndarray, roi_mask: np.ndarray, need: int) -> np.ndarray:
        """Corners (K, 2) in ROI pixels, strongest first, at most ``need`` for Shi-Tomasi."""
        o = self.options
        if self._fast is None:
            c = cv2.goodFeaturesToTrack(roi, need, o.quality_level, o.min_distance_px, mask=roi_mask)
            return np.zeros((0, 2), np.float32) if c is None else c.reshape(-1, 2)
        kps = self._fast.detect(roi, roi_mask)
        if not kps:
            return np.zeros((0, 2), np.float32)
        kps = sorted(kps, key=lambda k: -k.response)
        # FAST has no minimum distance: keep the strongest, greedily, min_distance apart.
        chosen: list[tuple[float, float]] = []
        d2 = o.min_distance_px ** 2
        for k in kps:
            x, y = k.pt
            if all((x - a) ** 2 + (y - b) ** 2 >= d2 for a, b in chosen):
                chosen.append((x, y))
                if len(chosen) == need:
                    break
        return np.asarray(chosen, np.float32)

    def _cell_of(self, pts: np.ndarray) -> np.ndarray:
        """(N,) row-major grid cell of each point (N, 2)."""
        cx = np.searchsorted(self._xs, pts[:, 0], side="right")
        cy = np.searchsorted(self._ys, pts[:, 1], side="right")
        return cy * self.options.grid_cols + cx

    # ------------------------------------------------------------------ descriptors
    def _describe(self, img: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """(N, 32) uint8 ORB descriptors at pts (N, 2); zero rows where ORB gives none."""
        out = np.zeros((len(pts), DESCRIPTOR_BYTES), np.uint8)
        if not len(pts):
            return out
        h, w = img.shape
        e = self.options.orb_edge_px
        # ORB drops keypoints within edgeThreshold of the edge; skip them here already.
        idx = np.flatnonzero((pts[:, 0] >= e) & (pts[:, 1] >= e) & (pts[:, 0] < w - e) & (pts[:, 1] < h - e))
        if not len(idx):
            return out
        angles = self._angles(img, pts[idx]) if self.options.orb_oriented else np.zeros(len(idx))
        kps = [cv2.KeyPoint(x, y, ORB_PATCH, a, 0, 0, i)
               for (x, y), a, i in zip(pts[idx].tolist(), angles.tolist(), idx.tolist())]
        kps, desc = self._orb.compute(img, kps)
        if desc is not None and len(kps):
            out[[k.class_id for k in kps]] = desc
        return out

    @staticmethod
    def _angles(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """ORB's orientation (deg, [0, 360)) of points (K, 2) at least 16 px inside: the
        angle of the intensity centroid over the radius-15 disc (Rublee et al. 2011), as
        ORB's detector computes it (ORB.compute does not, for given keypoints)."""
        x = np.rint(pts[:, 0]).astype(np.int64)
        y = np.rint(pts[:, 1]).astype(np.int64)
        win = np.lib.stride_tricks.sliding_window_view(img, (ORB_PATCH, ORB_PATCH))
        patches = win[y - _HALF, x - _HALF].reshape(len(pts), -1).astype(np.float32)
        return np.degrees(np.arctan2(patches @ _V, patches @ _U)) % 360.0


def _grid(width: int, height: int, cols: int, rows: int) -> list[tuple[int, int, int, int]]:
    """Cells (x0, y0, x1, y1) px, row-major, covering the image."""
    xs = np.linspace(0, width, cols + 1).round().astype(int)
    ys = np.linspace(0, height, rows + 1).round().astype(int)
    return [(int(xs[i]), int(ys[j]), int(xs[i + 1]), int(ys[j + 1])) for j in range(rows) for i in range(cols)]
