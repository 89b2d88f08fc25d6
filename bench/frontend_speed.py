"""The image front-end on real frames: its cost against the OpenCV calls it is made of,
tracks, survival, cam0 <-> cam1 ORB matches checked by the calibrated epipolar geometry,
and the option sweep the defaults were chosen from.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.frontend_speed [--data DIR] [--repeats 3] [--no-sweep]

DIR (default ../shared/data/euroc_micro_v1_01/mav0) holds EuRoC V1_01's first 4.7 s in the
ASL layout (cam0/, cam1/: data.csv, data/*.png, sensor.yaml); without it the benchmark
says so and exits 0. Single-threaded (cv2.setNumThreads(1), OMP_NUM_THREADS=1).

1. Cost. A recording pass runs a Tracker (default FrontendOptions) with the ``cv2`` of
   zenvio.agent.frontend.tracker replaced by a stand-in that notes the arguments of every
   detection (cv2.goodFeaturesToTrack / FAST detect) and KLT (cv2.calcOpticalFlowPyrLK)
   call. Then, frame by frame, a fresh Tracker tracks the frame (timed) and the noted
   calls of that frame are replayed (timed): "raw" = detection + KLT forward-backward,
   nothing else; the overhead ratio is Tracker / raw (goal <= 1.3x). The timed Tracker is
   checked to make the very same tracks as the recorded one. Each timing is the minimum
   over ``--repeats`` passes (fresh trackers each pass); nothing is cached between runs.
2. Tracks per frame, new tracks, losses by reason and survival (the share of a frame's
   tracks still tracked in the next) on the real slice, which is static; so also on two
   pans made from it (each frame warped by a known camera rotation, H = K R K^-1, peak 20
   and 40 px per frame; pinhole camera: the warp ignores the lens) and on a flicker (each
   frame times a seeded random gain in [0.85, 1.15], like auto-exposure steps).
3. cam0 <-> cam1: for every stereo pair, each camera's Tracker output (the cam1 frames come
   from their own Tracker) matched by descriptor with the keyframe database's matcher
   (zenvio.places.match_descriptors: <= 80 bits, ratio 0.8, mutual; all-zero descriptors
   left out), and each match's distance to its epipolar line from the two sensor.yaml
   T_BS (E = [t]x R of cam0 -> cam1, on zenvio.geometry.camera.undistort coordinates, in
   pixels of cam1's focal length). Controls: cam1 undistorted without its distortion, and
   with cam0's intrinsics: wrong models must move the matches off their lines.
4. The sweep (VARIANTS): one option changed from the defaults at a time, on the same
   sequences: tracks, survival, spread, drift against the known pan warps, flicker
   survival, verified cam0-cam1 matches (also with cam1 rolled 30 deg), ms per frame.

Writes bench/results/frontend.md.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import itertools
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

import zenvio.agent.frontend.tracker as tracker_module
from zenvio.agent.frontend import FrontendOptions, Tracker
from zenvio.geometry.camera import undistort
from zenvio.places import PlacesOptions, match_descriptors
from zenvio.sensors import CameraModel
from zenvio.sources.asl import open_asl
from zenvio.sources.calibration import read_asl_camera

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "euroc_micro_v1_01" / "mav0"
RESULTS = REPO / "bench" / "results" / "frontend.md"
PANS_PX = (20.0, 40.0)


# ---------------------------------------------------------------------- data
def read_camera(folder: Path) -> tuple[CameraModel, np.ndarray]:
    """The CameraModel and T_BS (4, 4) of an ASL camera folder's sensor.yaml."""
    cam = read_asl_camera(folder / "sensor.yaml")
    return cam.model, cam.T_CtoB


def read_images(data: Path, camera: str) -> list[tuple[float, np.ndarray]]:
    """(t s, (H, W) uint8) of every usable image of one camera, as zenvio.sources reads them."""
    return [(im.t, im.image) for im in open_asl(data, camera).images()]


def pan(frames, cam: CameraModel, peak_px: float, period: int = 40):
    """Frames warped by a known rotation each (yaw, pitch, roll sinusoids; peak image
    motion ~peak_px px per frame), the pinhole camera they are then seen by, and the
    homography (3, 3) of each warp."""
    from scipy.spatial.transform import Rotation

    K = cam.K
    amp = peak_px / cam.fx * period / (2 * np.pi)
    out, warps = [], []
    for k, (t, image) in enumerate(frames):
        ph = 2 * np.pi * k / period
        R = Rotation.from_euler("yxz", [amp * np.sin(ph), 0.5 * amp * np.sin(0.7 * ph + 1),
                                        0.3 * amp * np.sin(0.5 * ph)]).as_matrix()
        H = K @ R @ np.linalg.inv(K)
        out.append((t, cv2.warpPerspective(image, H, (cam.width, cam.height))))
        warps.append(H)
    return out, CameraModel(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy), warps


def flicker(frames, seed: int = 0, low: float = 0.85, high: float = 1.15):
    """Frames with a random gain each in [low, high] (auto-exposure steps), seeded."""
    rng = np.random.default_rng(seed)
    return [(t, np.clip(image * rng.uniform(low, high), 0, 255).astype(np.uint8)) for t, image in frames]


def track_error_px(frames_out, warps) -> np.ndarray:
    """Each pan observation's distance (px) from where its track's first observation
    truly moved (the warps are known)."""
    first, err = {}, []
    for k, f in enumerate(frames_out):
        for i, uv in zip(f.track_ids.tolist(), f.uv):
            if i not in first:
                first[i] = (k, uv)
                continue
            k0, uv0 = first[i]
            p = warps[k] @ np.linalg.solve(warps[k0], np.array([uv0[0], uv0[1], 1.0]))
            err.append(np.hypot(p[0] / p[2] - uv[0], p[1] / p[2] - uv[1]))
    return np.asarray(err)


# ---------------------------------------------------------------------- cost
class _Fast:
    def __init__(self, detector, calls):
        self._d, self._calls = detector, calls

    def detect(self, *a, **k):
        self._calls.append((self._d.detect, a, k))
        return self._d.detect(*a, **k)


class _Recorder:
    """Stands in for the cv2 module inside the tracker: notes every detection and KLT
    call (function, arguments) of the current frame in ``calls``."""

    def __init__(self):
        self.calls: list = []

    def __getattr__(self, name):
        return getattr(cv2, name)

    def calcOpticalFlowPyrLK(self, *a, **k):
        self.calls.append((cv2.calcOpticalFlowPyrLK, a, k))
        return cv2.calcOpticalFlowPyrLK(*a, **k)

    def goodFeaturesToTrack(self, *a, **k):
        self.calls.append((cv2.goodFeaturesToTrack, a, {n: (v.copy() if isinstance(v, np.ndarray) else v)
                                                        for n, v in k.items()}))
        return cv2.goodFeaturesToTrack(*a, **k)

    def FastFeatureDetector_create(self, *a, **k):
        return _Fast(cv2.FastFeatureDetector_create(*a, **k), self.calls)


def cost_and_tracks(frames, cam: CameraModel, repeats: int, options: FrontendOptions | None = None) -> dict:
    """Per-frame Tracker and raw OpenCV times (ms), tracks, survival; see the module doc."""
    rec = _Recorder()
    tracker_module.cv2 = rec
    try:
        recorder = Tracker(cam, options)
        recorded, calls = [], []
        for t, image in frames:
            rec.calls = []
            recorded.append(recorder.track(t, image))
            calls.append(rec.calls)
    finally:
        tracker_module.cv2 = cv2
    n = len(frames)
    tracker_ms = np.full(n, np.inf)
    raw_ms = np.full(n, np.inf)
    stage = {}
    for _ in range(repeats):
        tracker = Tracker(cam, options)
        for k, (t, image) in enumerate(frames):
            t0 = time.perf_counter()
            frame = tracker.track(t, image)
            t1 = time.perf_counter()
            for fn, a, kw in calls[k]:
                fn(*a, **kw)
            t2 = time.perf_counter()
            tracker_ms[k] = min(tracker_ms[k], (t1 - t0) * 1e3)
            raw_ms[k] = min(raw_ms[k], (t2 - t1) * 1e3)
            if not (np.array_equal(frame.track_ids, recorded[k].track_ids)
                    and np.array_equal(frame.uv, recorded[k].uv)):
                raise RuntimeError(f"frame {k}: the timed Tracker differs from the recorded one")
            for name, ms in tracker.last.stage_ms.items():
                times = stage.setdefault(name, np.full(n, np.inf))
                times[k] = min(times[k], ms)
    stats = list(tracker.stats)
    survival = [np.isin(a.track_ids, b.track_ids).mean() for a, b in itertools.pairwise(recorded)]
    lost = {r: sum(s.lost[r] for s in stats) for r in tracker_module.LOSS_REASONS}
    return {
        "frames": n,
        "tracks_mean": float(np.mean([len(f.track_ids) for f in recorded])),
        "tracks_min": int(min(len(f.track_ids) for f in recorded)),
        "new_per_frame": sum(s.new for s in stats) / n,
        "lost_per_frame": {r: v / n for r, v in lost.items()},
        "survival": float(np.mean(survival)),
        "tracker_ms": float(np.mean(tracker_ms)),
        "tracker_p95": float(np.percentile(tracker_ms, 95)),
        "raw_ms": float(np.mean(raw_ms)),
        "ratio": float(tracker_ms.sum() / raw_ms.sum()),
        "ratio_median": float(np.median(tracker_ms / raw_ms)),
        # a stage a frame did not run (no detection) costs it nothing
        "stage_ms": {name: float(np.mean(np.where(np.isfinite(v), v, 0.0))) for name, v in stage.items()},
        "zero_descriptors": float(np.mean([(~f.descriptors.any(axis=1)).mean() for f in recorded])),
        "frames_out": recorded,
    }


# ---------------------------------------------------------------------- stereo
def epipolar_px(T_BS0, T_BS1, xn0, xn1, f1: float) -> np.ndarray:
    """(M,) distance (px of focal f1) of cam1 normalized points xn1 (M, 2) to the epipolar
    lines of cam0 points xn0 (M, 2), from the sensor-to-body transforms T_BS (4, 4)."""
    T10 = np.linalg.inv(T_BS1) @ T_BS0                       # cam0 -> cam1
    R, t = T10[:3, :3], T10[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    lines = np.c_[xn0, np.ones(len(xn0))] @ E.T
    return np.abs(np.sum(lines * np.c_[xn1, np.ones(len(xn1))], axis=1)) / np.hypot(lines[:, 0], lines[:, 1]) * f1


def stereo(frames0, frames1, cam0, cam1, T0, T1, cam1_as=None, unroll=None) -> dict:
    """ORB matches between simultaneous cam0 / cam1 frames and their epipolar distances;
    unroll (2, 3), if given, maps cam1's pixels back from a rolled copy of its images."""
    o = PlacesOptions()
    by_t = {round(f.t, 4): f for f in frames1}
    per_pair, dist = [], []
    model1 = cam1_as or cam1
    for a in frames0:
        b = by_t.get(round(a.t, 4))
        if b is None:
            continue
        ia = np.flatnonzero(a.descriptors.any(axis=1))
        ib = np.flatnonzero(b.descriptors.any(axis=1))
        qi, kj = match_descriptors(a.descriptors[ia], b.descriptors[ib], o.max_hamming, o.ratio)
        uv1 = b.uv[ib[kj]]
        if unroll is not None:
            uv1 = uv1 @ unroll[:, :2].T + unroll[:, 2]
        d = epipolar_px(T0, T1, undistort(cam0, a.uv[ia[qi]]), undistort(model1, uv1),
                        0.5 * (model1.fx + model1.fy))
        per_pair.append(len(qi))
        dist.append(d)
    d = np.concatenate(dist) if dist else np.zeros(0)
    return {"pairs": len(per_pair), "matches": float(np.mean(per_pair)) if per_pair else 0.0,
            "within1": float((d < 1).mean()) if len(d) else 0.0,
            "within2": float((d < 2).mean()) if len(d) else 0.0,
            "median_px": float(np.median(d)) if len(d) else float("nan"),
            "verified": float((d < 1).sum() / max(len(per_pair), 1))}


# ---------------------------------------------------------------------- option sweep
VARIANTS: list[tuple[str, dict]] = [
    ("defaults", {}),
    ("detector fast (threshold 20)", {"detector": "fast"}),
    ("detector fast, fast_threshold 10", {"detector": "fast", "fast_threshold": 10}),
    ("num_features 150", {"num_features": 150}),
    ("num_features 300", {"num_features": 300}),
    ("refill_fraction 0.5", {"refill_fraction": 0.5}),
    ("refill_fraction 1.0 (every frame)", {"refill_fraction": 1.0}),
    ("min_distance_px 15", {"min_distance_px": 15.0}),
    ("min_distance_px 25", {"min_distance_px": 25.0}),
    ("grid 6x4", {"grid_cols": 6, "grid_rows": 4}),
    ("grid 8x5", {"grid_cols": 8, "grid_rows": 5}),
    ("quality_level 0.001", {"quality_level": 0.001}),
    ("quality_level 0.05", {"quality_level": 0.05}),
    ("klt_window 21", {"klt_window": 21}),
    ("klt_window 31", {"klt_window": 31}),
    ("klt_levels 2", {"klt_levels": 2}),
    ("klt_levels 4", {"klt_levels": 4}),
    ("fb_threshold_px 0.25", {"fb_threshold_px": 0.25}),
    ("fb_threshold_px 1.0", {"fb_threshold_px": 1.0}),
    ("fb_threshold_px inf (off)", {"fb_threshold_px": float("inf")}),
    ("ransac essential", {"ransac": "essential"}),
    ("ransac none", {"ransac": "none"}),
    ("equalize none", {"equalize": "none"}),
    ("equalize clahe (clip 2, 8x8)", {"equalize": "clahe"}),
    ("orb_oriented false (upright)", {"orb_oriented": False}),
    ("orb_edge_px 16", {"orb_edge_px": 16}),
    ("describe_every 1 (ORB every frame)", {"describe_every": 1}),
    ("describe_every 2", {"describe_every": 2}),
]
ROLL_DEG = 30.0


def _run(options, frames, cam):
    tracker = Tracker(cam, options)
    out = [tracker.track(t, image) for t, image in frames]
    survival = [np.isin(a.track_ids, b.track_ids).mean() for a, b in itertools.pairwise(out)]
    counts = [len(f.track_ids) for f in out]
    return out, {"tracks": float(np.mean(counts)), "min": int(min(counts)), "survival": float(np.mean(survival)),
                 "ms": float(np.mean([s.ms for s in tracker.stats])),
                 "spread": float(np.mean([spread(f.uv, cam) for f in out]))}


def spread(uv: np.ndarray, cam: CameraModel, cols: int = 8, rows: int = 5) -> float:
    """How evenly points (M, 2) cover the image: exp(entropy) of their shares of a
    cols x rows grid, i.e. the number of equally filled cells that would be as even
    (cols * rows at best)."""
    cell = np.minimum((uv[:, 0] * cols / cam.width).astype(int), cols - 1) + \
        cols * np.minimum((uv[:, 1] * rows / cam.height).astype(int), rows - 1)
    p = np.bincount(cell, minlength=cols * rows) / max(len(uv), 1)
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


def sweep(frames0, frames1, cam0, cam1, T0, T1, pans, flickered) -> list[str]:
    """One line per VARIANTS entry (one option changed from the defaults)."""
    lines = []
    M = cv2.getRotationMatrix2D((cam1.cx, cam1.cy), ROLL_DEG, 1.0)
    unroll = cv2.invertAffineTransform(M)
    pairs = range(0, min(len(frames0), len(frames1)), 5)
    for name, kw in VARIANTS:
        o = FrontendOptions(**kw)
        _, real = _run(o, frames0, cam0)
        cells = [f"{real['tracks']:.0f} ({real['min']}), {real['survival']:.3f}, {real['spread']:.1f}"]
        ms = []
        for seq, pin, warps in pans:
            out, r = _run(o, seq, pin)
            err = track_error_px(out, warps)
            cells.append(f"{r['tracks']:.0f} ({r['min']}), {r['survival']:.3f}, {np.percentile(err, 95):.2f}")
            ms.append(r["ms"])
        _, fl = _run(o, flickered, cam0)
        cells.append(f"{fl['survival']:.3f}")
        one = [(Tracker(cam0, o).track(frames0[k][0], frames0[k][1]), k) for k in pairs]
        up = [Tracker(cam1, o).track(frames1[k][0], frames1[k][1]) for k in pairs]
        rolled = [Tracker(cam1, o).track(frames1[k][0], cv2.warpAffine(frames1[k][1], M, (cam1.width, cam1.height)))
                  for k in pairs]
        a0 = [f for f, _ in one]
        s_up = stereo(a0, up, cam0, cam1, T0, T1)
        s_roll = stereo(a0, rolled, cam0, cam1, T0, T1, unroll=unroll)
        cells.append(f"{s_up['verified']:.1f} ({s_up['within1']:.2f}), {s_roll['verified']:.1f}")
        cells.append(f"{real['ms']:.2f}, {ms[-1]:.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    return lines


SWEEP_HEAD = ("| options (one change from the defaults) | real: tracks (min), survival, spread "
              + " ".join(f"| pan {px:.0f} px: tracks (min), survival, p95 error px" for px in PANS_PX)
              + f" | flicker: survival | cam0-cam1 matches within 1 px per pair (share), rolled {ROLL_DEG:.0f} deg "
              "| ms/frame real, pan {:.0f} |".format(PANS_PX[-1]))


# ---------------------------------------------------------------------- tables
TRACK_HEAD = ("| sequence | frames | tracks/frame (min) | new/frame | lost/frame klt, border, fb, ransac "
              "| survival | zero descr. | Tracker ms (p95) | raw ms | overhead ratio (median/frame) "
              "| equalize + klt + ransac + detect + orb ms |")


def track_line(name: str, r: dict) -> str:
    lost = ", ".join(f"{r['lost_per_frame'][k]:.2f}" for k in tracker_module.LOSS_REASONS)
    s = r["stage_ms"]
    stages = " + ".join(f"{s.get(k, 0.0):.2f}" for k in ("equalize", "klt", "ransac", "detect", "orb"))
    return (f"| {name} | {r['frames']} | {r['tracks_mean']:.1f} ({r['tracks_min']}) | {r['new_per_frame']:.1f} "
            f"| {lost} | {r['survival']:.3f} | {r['zero_descriptors']:.2f} "
            f"| {r['tracker_ms']:.2f} ({r['tracker_p95']:.2f}) | {r['raw_ms']:.2f} "
            f"| {r['ratio']:.2f}x ({r['ratio_median']:.2f}x) | {stages} |")


STEREO_HEAD = "| cam1 model | pairs | matches/pair | within 1 px | within 2 px | median px |"


def stereo_line(name: str, r: dict) -> str:
    return (f"| {name} | {r['pairs']} | {r['matches']:.1f} | {r['within1']:.3f} | {r['within2']:.3f} "
            f"| {r['median_px']:.2f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-sweep", action="store_true", help="skip the option sweep")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not (data / "cam0" / "data.csv").is_file() or not (data / "cam1" / "data.csv").is_file():
        print(f"frontend_speed: skipped: no EuRoC slice at {data} (expected cam0/ and cam1/ with data.csv, "
              "data/*.png, sensor.yaml)")
        return 0
    cv2.setNumThreads(1)
    cam0, T0 = read_camera(data / "cam0")
    cam1, T1 = read_camera(data / "cam1")
    frames0 = read_images(data, "cam0")
    frames1 = read_images(data, "cam1")
    pans = [pan(frames0, cam0, px) for px in PANS_PX]
    flickered = flicker(frames0)
    rows, srows, wrows = [], [], []
    with threadpool_limits(1):
        print(TRACK_HEAD)
        real = cost_and_tracks(frames0, cam0, args.repeats)
        rows.append(track_line("EuRoC V1_01 cam0 (real, static)", real))
        print(rows[-1], flush=True)
        for px, (seq, pin, _) in zip(PANS_PX, pans):
            rows.append(track_line(f"pan of it, peak {px:.0f} px/frame", cost_and_tracks(seq, pin, args.repeats)))
            print(rows[-1], flush=True)
        rows.append(track_line("flicker: gain 0.85-1.15 per frame", cost_and_tracks(flickered, cam0, args.repeats)))
        print(rows[-1], flush=True)
        tracker1 = Tracker(cam1)
        out1 = [tracker1.track(t, image) for t, image in frames1]
        nodist = CameraModel(cam1.width, cam1.height, cam1.fx, cam1.fy, cam1.cx, cam1.cy)
        print(STEREO_HEAD)
        for name, model in (("cam1's sensor.yaml", None), ("control: cam1 without distortion", nodist),
                            ("control: cam1 as cam0's intrinsics", cam0)):
            srows.append(stereo_line(name, stereo(real["frames_out"], out1, cam0, cam1, T0, T1, model)))
            print(srows[-1], flush=True)
        if not args.no_sweep:
            print(SWEEP_HEAD)
            wrows = sweep(frames0, frames1, cam0, cam1, T0, T1, pans, flickered)
    o = FrontendOptions()
    cmd = "OMP_NUM_THREADS=1 .venv/bin/python -m bench.frontend_speed " + " ".join(
        argv if argv is not None else sys.argv[1:])
    load = os.getloadavg()[0]
    text = [
        "# Image front-end: cost, tracks and cam0 <-> cam1 matches on real EuRoC frames",
        "",
        f"Command: `{cmd.strip()}` (single-threaded: cv2.setNumThreads(1), OMP_NUM_THREADS=1;",
        f"load average {load:.1f} on {os.cpu_count()} cores when it ended, a shared machine).",
        "",
        (f"Default FrontendOptions: {o.detector}, {o.num_features} features, refill below "
         f"{o.refill_fraction:.0%}, grid {o.grid_cols}x{o.grid_rows}, min distance {o.min_distance_px:g} px, "
         f"KLT {o.klt_window}x{o.klt_window} on {o.klt_levels} levels, forward-backward "
         f"{o.fb_threshold_px:g} px, RANSAC {o.ransac} {o.ransac_threshold_px:g} px, "
         f"equalize {o.equalize}, ORB {'oriented' if o.orb_oriented else 'upright'}, edge {o.orb_edge_px} px, "
         f"refreshed every {o.describe_every} frames."),
        "",
        "## Cost and tracks (defaults)",
        "",
        "Tracker ms: the whole `Tracker.track` call. raw ms: the same frame's detection and KLT",
        "forward-backward OpenCV calls, replayed with the arguments the Tracker gave them,",
        "nothing else. Overhead ratio = sum Tracker / sum raw (median of the per-frame ratios);",
        f"every time is the minimum over {args.repeats} passes. Stage ms: where the Tracker's time",
        "goes (klt includes the forward-backward check and border test, ransac the",
        "undistortion). Survival: share of a frame's tracks still tracked in the next. Zero",
        "descr.: share of tracks within ORB's edge (all-zero descriptors). The real slice is",
        "static; the pans warp each real frame by a known rotation (H = K R K^-1, tracked with a",
        "pinhole camera of cam0's K), the flicker multiplies each real frame by a seeded random",
        "gain (auto-exposure steps).",
        "",
        TRACK_HEAD,
        "|" + "---|" * 11,
        *rows,
        "",
        "## cam0 <-> cam1 ORB matches against the calibrated epipolar geometry",
        "",
        "EuRoC stereo, ~11 cm baseline: each camera's Tracker frames matched with",
        "zenvio.places.match_descriptors (<= 80 bits, ratio 0.8, mutual, zero descriptors left",
        "out); distance of each match to its epipolar line from the two sensor.yaml T_BS, in px",
        "of cam1's focal length. The controls undistort cam1's points with a wrong model.",
        "",
        STEREO_HEAD,
        "|---|---|---|---|---|---|",
        *srows,
        "",
    ]
    if wrows:
        text += [
            "## Option sweep (what the defaults were chosen from)",
            "",
            "One option changed from the defaults per row, on the same sequences. Spread: how",
            "evenly the tracks cover the image, exp(entropy) of their shares of an 8x5 grid (40 =",
            "perfectly even). Pans: p95 error = distance of each observation from where its",
            "track's first observation truly moved (drift). Flicker: survival under the",
            "per-frame gain steps. Matches: cam0-cam1",
            "matches within 1 px of their epipolar line per pair (share of all matches), on every",
            f"5th pair with a fresh Tracker per image, and with cam1's image rolled {ROLL_DEG:.0f} deg",
            "(points rolled back before the check). ms/frame: Tracker.track wall time of one pass",
            "(noisier than the table above).",
            "",
            SWEEP_HEAD,
            "|" + "---|" * 7,
            *wrows,
            "",
        ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(text))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
