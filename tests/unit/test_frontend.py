"""zenvio.agent.frontend: the KLT tracker on real EuRoC frames (tests/data/euroc_micro_v1_01,
6 still cam0 frames and 3 cam1 frames at the same times), injected wrong tracks on a
synthetic two-depth pair, exposure changes, bad input, options, and track_source."""
from __future__ import annotations

import itertools
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml

from zenvio.agent.frontend import FrontendOptions, Tracker, track_source
from zenvio.agent.frontend.tracker import LOSS_REASONS
from zenvio.geometry.camera import undistort
from zenvio.places import PlacesOptions, match_descriptors
from zenvio.sensors import CameraFrame, CameraModel

MAV0 = Path(__file__).resolve().parents[2] / "tests" / "data" / "euroc_micro_v1_01" / "mav0"


def _camera(name: str) -> tuple[CameraModel, np.ndarray]:
    """CameraModel and T_BS (4, 4) from an ASL sensor.yaml (after its "%YAML:1.0" line)."""
    y = yaml.safe_load((MAV0 / name / "sensor.yaml").read_text().split("\n", 1)[1])
    fx, fy, cx, cy = y["intrinsics"]
    w, h = y["resolution"]
    cam = CameraModel(w, h, fx, fy, cx, cy, tuple(y["distortion_coefficients"]))
    return cam, np.asarray(y["T_BS"]["data"], float).reshape(4, 4)


def _images(name: str) -> list[tuple[float, np.ndarray]]:
    """(t s, (480, 752) uint8) of every data.csv row whose PNG exists (cam1 lists one more)."""
    out = []
    for line in (MAV0 / name / "data.csv").read_text().splitlines()[1:]:
        stamp, file = line.split(",")
        path = MAV0 / name / "data" / file.strip()
        if path.is_file():
            out.append((int(stamp) * 1e-9, cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    return out


@pytest.fixture(scope="module")
def cam0():
    return _camera("cam0")


@pytest.fixture(scope="module")
def cam1():
    return _camera("cam1")


@pytest.fixture(scope="module")
def frames0():
    return _images("cam0")


@pytest.fixture(scope="module")
def frames1():
    return _images("cam1")


@pytest.fixture(scope="module")
def tracked0(cam0, frames0):
    """The default Tracker over the six cam0 frames: (tracker, frames)."""
    tracker = Tracker(cam0[0])
    return tracker, [tracker.track(t, image) for t, image in frames0]


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.unpackbits(a ^ b, axis=-1).sum(axis=-1)


def test_the_test_frames_are_the_euroc_slice(cam0, cam1, frames0, frames1):
    c = cam0[0]
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (752, 480, 458.654, 457.296, 367.215, 248.375)
    assert c.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert len(frames0) == 6 and len(frames1) == 3
    assert all(im.shape == (480, 752) and im.dtype == np.uint8 for _, im in frames0 + frames1)
    assert [t for t, _ in frames1] == [t for t, _ in frames0[:3]]


# ---------------------------------------------------------------------- real frames
def test_real_frames_give_100_tracks_with_stable_ids(tracked0, cam0):
    _, frames = tracked0
    cam = cam0[0]
    for f in frames:
        assert isinstance(f, CameraFrame)
        m = len(f.track_ids)
        assert m >= 100
        assert f.track_ids.dtype == np.int64 and len(np.unique(f.track_ids)) == m
        assert f.uv.shape == (m, 2) and f.uv.dtype == np.float64
        assert f.descriptors.shape == (m, 32) and f.descriptors.dtype == np.uint8
        assert np.all((f.uv >= 0) & (f.uv <= [cam.width - 1, cam.height - 1]))
    assert frames[0].track_ids.min() == 0
    for a, b in itertools.pairwise(frames):
        common, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
        assert len(common) >= 0.95 * len(a.track_ids)          # survival on still frames
        move = np.linalg.norm(b.uv[ib] - a.uv[ia], axis=1)
        assert move.max() < 2.0 and np.median(move) < 0.3      # the vehicle sits still
        new = np.setdiff1d(b.track_ids, a.track_ids)
        assert len(new) == 0 or new.min() > a.track_ids.max()  # new ids, never reused


def test_descriptors_of_a_track_stay_nearly_identical(tracked0):
    _, frames = tracked0
    same = []
    for a, b in itertools.pairwise(frames):
        _, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
        described = a.descriptors[ia].any(axis=1) & b.descriptors[ib].any(axis=1)
        same.append(_hamming(a.descriptors[ia][described], b.descriptors[ib][described]))
    same = np.concatenate(same)
    assert len(same) > 400
    assert np.median(same) <= 16
    assert np.mean(same <= 80) >= 0.97          # inside the keyframe database's gate
    d = frames[0].descriptors[frames[0].descriptors.any(axis=1)]
    others = _hamming(d[:, None, :], d[None, :, :])[np.triu_indices(len(d), 1)]
    assert np.median(others) >= 100             # different corners: ~half the bits differ


def test_zero_descriptors_exactly_at_the_orb_edge(tracked0, cam0):
    """On a refresh frame every track inside ORB's edge is described and none outside; in
    between (describe_every) a track carries its last descriptor, a new one gets its own."""
    tracker, frames = tracked0
    e, every = tracker.options.orb_edge_px, tracker.options.describe_every
    cam = cam0[0]
    for k, f in enumerate(frames):
        inner = np.all((f.uv >= e) & (f.uv < [cam.width - e, cam.height - e]), axis=1)
        described = f.descriptors.any(axis=1)
        if k % every == 0:
            assert np.array_equal(described, inner)
        else:
            prev = frames[k - 1]
            old = np.isin(f.track_ids, prev.track_ids)
            carried = prev.descriptors[np.searchsorted(prev.track_ids, f.track_ids[old])]
            assert np.array_equal(f.descriptors[old], carried)
            assert np.array_equal(described[~old], inner[~old])
        assert inner.mean() > 0.6


def test_stats_are_kept_per_frame(tracked0):
    tracker, frames = tracked0
    stats = list(tracker.stats)
    assert len(stats) == len(frames) and tracker.last is stats[-1]
    assert stats[0].new == stats[0].tracks == len(frames[0].track_ids)
    for s, f in zip(stats, frames):
        assert s.t == f.t and s.tracks == len(f.track_ids)
        assert set(s.lost) == set(LOSS_REASONS)
        assert s.ms > 0 and all(v >= 0 for v in s.stage_ms.values())
    for prev, s in itertools.pairwise(stats):
        assert prev.tracks - sum(s.lost.values()) + s.new == s.tracks


def test_reset_starts_afresh_with_new_ids(cam0, frames0):
    tracker = Tracker(cam0[0])
    a = tracker.track(*frames0[0])
    tracker.reset()
    b = tracker.track(*frames0[1])
    assert b.track_ids.min() > a.track_ids.max()
    assert tracker.last.new == len(b.track_ids)


def test_fast_detector_and_a_grid_that_spreads_corners(cam0, frames0):
    tracker = Tracker(cam0[0], FrontendOptions(detector="fast", grid_cols=8, grid_rows=5))
    f = tracker.track(*frames0[0])
    assert len(f.track_ids) >= 100
    # every cell of the 8x5 grid gets corners, none more than its share (ceil(200 / 40))
    cells = np.bincount(tracker._cell_of(f.uv.astype(np.float32)), minlength=40)
    assert np.count_nonzero(cells) >= 30 and cells.max() <= 5
    d = np.linalg.norm(f.uv[:, None] - f.uv[None], axis=2) + np.eye(len(f.uv)) * 1e9
    assert d.min() >= tracker.options.min_distance_px - 1.0   # rounding of the mask circles


# ---------------------------------------------------------------------- injected wrong tracks
R1 = (320, 250, 430, 340)        # x0, y0, x1, y1: pasted 12 px below where it belongs
R2 = (40, 330, 160, 410)         # a patch of the rug pasted over the left tape


def _shift(image, dx, dy):
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, M, image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _two_depth_pair(image):
    """A second view of ``image`` after a sideways camera step: the top half (far) moves
    3 px, the bottom half (near) 7 px, so the epipolar lines are the image rows; with
    two wrong patches: R1 moved 12 px down (KLT follows it both ways: only the
    epipolar geometry can tell) and R2 replaced by other texture (KLT loses its corners
    or lands elsewhere: the forward-backward check)."""
    b = np.empty_like(image)
    b[:240] = _shift(image, 3, 0)[:240]
    b[240:] = _shift(image, 7, 0)[240:]
    x0, y0, x1, y1 = R1
    b[y0:y1, x0:x1] = _shift(image, 7, 12)[y0:y1, x0:x1]
    x0, y0, x1, y1 = R2
    b[y0:y1, x0:x1] = image[380:460, 560:680]
    return b


def _in(uv, box, margin=0):
    x0, y0, x1, y1 = box[0] - margin, box[1] - margin, box[2] + margin, box[3] + margin
    return (uv[:, 0] >= x0) & (uv[:, 0] < x1) & (uv[:, 1] >= y0) & (uv[:, 1] < y1)


def _pair_run(cam0, frames0, **options):
    c = cam0[0]
    pinhole = CameraModel(c.width, c.height, c.fx, c.fy, c.cx, c.cy)   # the shifts are pixel-exact
    image = frames0[0][1]
    tracker = Tracker(pinhole, FrontendOptions(**options))
    a = tracker.track(0.0, image)
    b = tracker.track(0.05, _two_depth_pair(image))
    _, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
    # tracks whose KLT window stays inside a wrong patch wherever the true step (<= 7 px)
    # takes it; a corner nearer the patch's border can lock onto the true texture beside it
    # (an occlusion boundary, off by ~1 px along its epipolar line: no two-view test can tell)
    inner = -(tracker.options.klt_window // 2 + 7)
    kept = {name: np.isin(a.track_ids[_in(a.uv, box, inner)], b.track_ids) for name, box in (("R1", R1), ("R2", R2))}
    # tracks starting 30 px clear of both patches, of the image edge and of the depth step
    clear = ~_in(a.uv, R1, 30) & ~_in(a.uv, R2, 30) & (np.abs(a.uv[:, 1] - 240) > 15) & \
        np.all((a.uv > 30) & (a.uv < [c.width - 30, c.height - 30]), axis=1)
    far = np.isin(a.track_ids[clear], b.track_ids)
    return tracker, a.uv[ia], b.uv[ib] - a.uv[ia], kept, far


@pytest.mark.parametrize("ransac", ["fundamental", "essential"])
def test_forward_backward_and_ransac_drop_injected_wrong_tracks(cam0, frames0, ransac):
    tracker, uv0, move, kept, far = _pair_run(cam0, frames0, ransac=ransac)
    assert len(kept["R1"]) >= 5 and len(kept["R2"]) >= 5
    assert not kept["R1"].any() and not kept["R2"].any()
    # every survivor moved along its row (its epipolar line), by the step of its depth
    assert np.all(np.abs(move[:, 1]) < 1.0)
    clear = ~_in(uv0, R1, 30) & ~_in(uv0, R2, 30) & (np.abs(uv0[:, 1] - 240) > 15)
    expect = np.where(uv0[:, 1] < 240, 3.0, 7.0)
    assert np.median(np.abs(move[clear, 0] - expect[clear])) < 0.1
    # the good tracks clear of the patches (whose pyramid windows overlap them) survive
    assert far.mean() >= 0.9
    assert tracker.last.lost["ransac"] >= 4 and tracker.last.lost["fb"] + tracker.last.lost["klt"] >= 4


def test_each_check_is_what_removes_its_wrong_tracks(cam0, frames0):
    # Without RANSAC the moved patch survives, 12 px off its row: KLT was consistent both ways.
    _, _, move, kept, _ = _pair_run(cam0, frames0, ransac="none")
    assert kept["R1"].sum() >= 4 and np.sum(np.abs(move[:, 1] - 12) < 0.5) >= 4
    assert not kept["R2"].any()
    # Without the forward-backward check (nor RANSAC) some R2 corners land on the foreign texture.
    _, _, _, kept, _ = _pair_run(cam0, frames0, ransac="none", fb_threshold_px=math.inf)
    assert kept["R2"].any()


# ---------------------------------------------------------------------- exposure
def _darken(image, gain):
    return np.clip(image * gain, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("equalize", ["clahe", "global"])
def test_equalization_keeps_tracks_on_a_darkened_copy(cam0, frames0, equalize):
    dark = [(t, _darken(image, 0.1)) for t, image in frames0]      # grey levels 0..25
    tracker = Tracker(cam0[0], FrontendOptions(equalize=equalize))
    out = [tracker.track(t, image) for t, image in dark]
    assert min(len(f.track_ids) for f in out) >= 100
    survival = [np.isin(a.track_ids, b.track_ids).mean() for a, b in itertools.pairwise(out)]
    assert min(survival) >= 0.95


def test_a_sudden_exposure_step_needs_equalization(cam0, frames0):
    def kept(equalize):
        tracker = Tracker(cam0[0], FrontendOptions(equalize=equalize))
        a = tracker.track(frames0[0][0], frames0[0][1])
        b = tracker.track(frames0[1][0], _darken(frames0[1][1], 0.7))
        return np.isin(a.track_ids, b.track_ids).mean()

    assert kept("global") >= 0.9          # the default: a global gain is undone exactly
    assert kept("none") < 0.5             # KLT's brightness constancy breaks


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("image, what", [
    (np.zeros((480, 751), np.uint8), "shape"),
    (np.zeros((752, 480), np.uint8), "shape"),
    (np.zeros((480, 752, 3), np.uint8), "shape"),
    (np.zeros((480, 752), np.uint16), "uint8"),
    (np.zeros((480, 752), np.float32), "uint8"),
    ([[0] * 752] * 480, "numpy"),
])
def test_bad_images_raise(cam0, image, what):
    with pytest.raises(ValueError, match=what):
        Tracker(cam0[0]).track(0.0, image)


def test_a_bad_time_raises_and_a_strided_image_is_fine(cam0, frames0):
    tracker = Tracker(cam0[0])
    with pytest.raises(ValueError, match="time"):
        tracker.track(float("nan"), frames0[0][1])
    wide = np.zeros((480, 2 * 752), np.uint8)
    wide[:, ::2] = frames0[0][1]
    assert len(tracker.track(0.0, wide[:, ::2]).track_ids) >= 100


@pytest.mark.parametrize("field, value", [
    ("detector", "harris"), ("num_features", 0), ("refill_fraction", 0.0), ("refill_fraction", 1.5),
    ("grid_cols", 0), ("min_distance_px", 0.5), ("klt_window", 20), ("klt_window", 3), ("klt_levels", -1),
    ("fb_threshold_px", 0.0), ("ransac", "homography"), ("ransac_threshold_px", math.inf),
    ("ransac_min_tracks", 7), ("equalize", "yes"), ("clahe_clip", 0.0), ("orb_edge_px", 10),
])
def test_bad_options_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FrontendOptions(**{field: value})


def test_options_from_a_table():
    o = FrontendOptions.from_dict({"detector": "fast", "klt_window": 15, "fb_threshold_px": 1})
    assert (o.detector, o.klt_window, o.fb_threshold_px) == ("fast", 15, 1.0)
    with pytest.raises(ValueError, match=r"frontend\.bogus: unknown key"):
        FrontendOptions.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match=r"frontend\.klt_window: expected an integer"):
        FrontendOptions.from_dict({"klt_window": "big"})
    with pytest.raises(ValueError, match=r"site\.toml: frontend: klt_window: expected an odd"):
        FrontendOptions.from_dict({"klt_window": 20}, where="site.toml: frontend")


# ---------------------------------------------------------------------- cam0 <-> cam1
def _epipolar_px(T_BS0, T_BS1, xn0, xn1, f1):
    """Distance (px at focal f1) of cam1 points to the epipolar lines of cam0 points."""
    T = np.linalg.inv(T_BS1) @ T_BS0                              # cam0 -> cam1
    R, t = T[:3, :3], T[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    lines = np.c_[xn0, np.ones(len(xn0))] @ E.T
    return np.abs(np.sum(lines * np.c_[xn1, np.ones(len(xn1))], axis=1)) / np.hypot(lines[:, 0], lines[:, 1]) * f1


def _stereo_distances(a, b, cam0, cam1, T0, T1, shuffle=None):
    ia = np.flatnonzero(a.descriptors.any(axis=1))
    ib = np.flatnonzero(b.descriptors.any(axis=1))
    db = b.descriptors[ib] if shuffle is None else b.descriptors[ib][shuffle(len(ib))]
    o = PlacesOptions()
    qi, kj = match_descriptors(a.descriptors[ia], db, o.max_hamming, o.ratio)
    return _epipolar_px(T0, T1, undistort(cam0, a.uv[ia[qi]]), undistort(cam1, b.uv[ib[kj]]),
                        0.5 * (cam1.fx + cam1.fy))


def test_orb_matches_between_cam0_and_cam1_lie_on_their_epipolar_lines(tracked0, cam0, cam1, frames1):
    (c0, T0), (c1, T1) = cam0, cam1
    _, frames = tracked0
    tracker1 = Tracker(c1)
    right = [tracker1.track(t, image) for t, image in frames1]
    nodist = CameraModel(c1.width, c1.height, c1.fx, c1.fy, c1.cx, c1.cy)
    rng = np.random.default_rng(0)
    for a, b in zip(frames, right):
        assert a.t == b.t
        d = _stereo_distances(a, b, c0, c1, T0, T1)
        assert len(d) >= 30
        assert np.mean(d < 1.0) >= 0.7 and np.median(d) < 0.8
        # the same matches undistorted without cam1's lens, or with cam0's camera, miss their lines
        assert np.mean(_stereo_distances(a, b, c0, nodist, T0, T1) < 1.0) < 0.3
        assert np.mean(_stereo_distances(a, b, c0, c0, T0, T1) < 1.0) < 0.1
        # descriptors given to the wrong tracks match the wrong points
        d_mixed = _stereo_distances(a, b, c0, c1, T0, T1, shuffle=rng.permutation)
        assert len(d_mixed) < 10 or np.mean(d_mixed < 1.0) < 0.2


# ---------------------------------------------------------------------- track_source
class _FakeSource:
    """The image-source interface track_source relies on (zenvio.sources' readers)."""

    def __init__(self, camera, frames):
        self.calibration = SimpleNamespace(camera=camera)
        self._frames = frames
        self.skipped = {}

    def images(self):
        for t, image in self._frames:
            yield SimpleNamespace(t=t - self._frames[0][0], image=image)
        self.skipped = {"missing_image_file": 1}        # a reader counts as it goes


def test_track_source_runs_a_tracker_and_reports(cam0, frames0):
    seen = []
    frames, report = track_source(_FakeSource(cam0[0], frames0), agent_id=3,
                                  progress=lambda n, f: seen.append((n, f.t)))
    assert len(frames) == 6 and [n for n, _ in seen] == list(range(1, 7))
    assert frames[0].t == 0.0 and np.all(np.diff([f.t for f in frames]) > 0)
    assert report["agent_id"] == 3 and report["frames"] == 6
    assert report["tracks_per_frame_mean"] >= 100
    assert report["survival_mean"] >= 0.95
    assert report["ms_per_frame_mean"] > 0 and report["ms_per_frame_p95"] > 0
    assert report["skipped"] == {"missing_image_file": 1}
    assert set(report["lost"]) == set(LOSS_REASONS) and report["new"] >= len(frames[0].track_ids)
    # the same frames as a Tracker run by hand
    tracker = Tracker(cam0[0])
    again = [tracker.track(t - frames0[0][0], image) for t, image in frames0]
    for f, g in zip(frames, again):
        assert np.array_equal(f.track_ids, g.track_ids) and np.array_equal(f.uv, g.uv)
        assert np.array_equal(f.descriptors, g.descriptors)


def test_track_source_of_an_empty_source(cam0):
    frames, report = track_source(_FakeSource(cam0[0], []), agent_id=0, options=FrontendOptions(detector="fast"))
    assert frames == [] and report["frames"] == 0 and report["tracks_per_frame_mean"] == 0.0


def test_a_fisheye_camera_tracks_only_points_that_have_a_ray(frames0):
    """An equidistant (Kannala-Brandt) camera whose image corners lie past its 90-degree
    field of view: corners without a ray are never tracked, every track's ray is finite."""
    cam = CameraModel(752, 480, 190.0, 190.0, 376.0, 240.0, (0.0, 0.0, 0.0, 0.0), model="equidistant")
    far = undistort(cam, np.array([[0.0, 0.0], [751.0, 479.0]]))
    assert not np.isfinite(far).all()  # the corners have no ray in this model
    tracker = Tracker(cam)
    for t, image in frames0:
        f = tracker.track(t, image)
        assert len(f.track_ids) >= 100
        assert np.isfinite(undistort(cam, f.uv)).all()
