"""Keyframe database retention, replacement, options and keyframe construction."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from zenvio.places import (
    KeyframeDatabase,
    PlaceKeyframe,
    PlacesOptions,
    keyframe_from_frame,
    load_places_options,
)
from zenvio.sensors import CameraFrame, CameraModel


def _random_kf(rng, agent, frame, t, m=40):
    return PlaceKeyframe(
        agent, frame, t,
        xy_n=rng.uniform(-0.5, 0.5, (m, 2)),
        descriptors=rng.integers(0, 256, (m, 32), dtype=np.uint8),
        track_ids=np.arange(m, dtype=np.int64) + 1000 * frame,
    )


def test_never_more_than_max_keyframes_and_oldest_go_first():
    rng = np.random.default_rng(0)
    db = KeyframeDatabase(PlacesOptions(max_keyframes=25))
    times = rng.permutation(100).astype(float)  # arrival order is not time order
    n_evicted = 0
    for i, t in enumerate(times):
        n_evicted += len(db.add(_random_kf(rng, i % 3, i, t)))
        assert len(db) <= 25
        # what is held is always the newest (largest t) of everything added so far
        newest = sorted(times[: i + 1])[-25:]
        assert sorted(kf.t for kf in db.keyframes()) == newest
    assert n_evicted == 75


def test_sequential_retention_keeps_exactly_the_newest():
    rng = np.random.default_rng(1)
    db = KeyframeDatabase(PlacesOptions(max_keyframes=10))
    for i in range(40):
        db.add(_random_kf(rng, i % 2, i, float(i)))
    assert [kf.frame_id for kf in db.keyframes()] == list(range(30, 40))


def test_retention_by_age_and_per_agent():
    rng = np.random.default_rng(2)
    db = KeyframeDatabase(PlacesOptions(max_age_s=5.0, max_keyframes=0))
    for i in range(20):
        db.add(_random_kf(rng, 0, i, float(i)))
    assert [kf.t for kf in db.keyframes()] == [float(t) for t in range(14, 20)]
    db = KeyframeDatabase(PlacesOptions(max_keyframes_per_agent=3, max_keyframes=0))
    for i in range(12):
        db.add(_random_kf(rng, i % 2, i, float(i)))
    assert [kf.frame_id for kf in db.keyframes(agent_id=0)] == [6, 8, 10]
    assert [kf.frame_id for kf in db.keyframes(agent_id=1)] == [7, 9, 11]
    assert [kf.frame_id for kf in db.keyframes(t_range=(8.0, 10.0))] == [8, 9, 10]


def test_re_adding_a_key_replaces_it_and_remove_agent_forgets_it():
    rng = np.random.default_rng(3)
    db = KeyframeDatabase()
    a = _random_kf(rng, 1, 7, 1.0)
    b = _random_kf(rng, 1, 7, 2.0)
    db.add(a)
    db.add(b)
    assert len(db) == 1 and db.get(1, 7) is b and (1, 7) in db
    db.add(_random_kf(rng, 2, 1, 3.0))
    assert db.agents() == [1, 2]
    assert db.remove_agent(1) == 1
    assert db.agents() == [2] and db.get(1, 7) is None
    # a stored keyframe is found by its own features after the other agent left
    kf = db.get(2, 1)
    assert db.query(kf.xy_n, kf.descriptors, kf.track_ids)[0].keyframe is kf


def test_bad_keyframe_and_options_are_reported_by_field(tmp_path):
    with pytest.raises(ValueError, match="descriptors"):
        PlaceKeyframe(0, 0, 0.0, np.zeros((3, 2)), np.zeros((3, 16), np.uint8), np.arange(3))
    with pytest.raises(ValueError, match="xy_n"):
        PlaceKeyframe(0, 0, 0.0, np.zeros((2, 2)), np.zeros((3, 32), np.uint8), np.arange(3))
    with pytest.raises(ValueError, match="places.ratio"):
        PlacesOptions(ratio=1.5)
    with pytest.raises(ValueError, match="places.index"):
        PlacesOptions.from_dict({"index": "ivf"})
    with pytest.raises(ValueError, match="places.max_hamming: expected an integer"):
        PlacesOptions.from_dict({"max_hamming": "50"})
    with pytest.raises(ValueError, match="places.topk: unknown key"):
        PlacesOptions.from_dict({"topk": 2})
    path = tmp_path / "site.toml"
    path.write_text('[places]\nindex = "hash"\nmax_keyframes = 50\nratio = 0.7\n')
    o = load_places_options(path)
    assert (o.index, o.max_keyframes, o.ratio) == ("hash", 50, 0.7)
    path.write_text("[places]\nmin_inliers = 2\n")
    with pytest.raises(ValueError, match=r"site.toml: places.min_inliers"):
        load_places_options(path)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_places_options(tmp_path / "nope.toml")


def test_keyframe_from_frame_undistorts_pixels():
    cam = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375,
                      (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
    rng = np.random.default_rng(4)
    xy = rng.uniform([-0.6, -0.4], [0.6, 0.4], (30, 2))
    pts = np.concatenate([xy, np.ones((30, 1))], 1)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    frame = CameraFrame(t=1.5, track_ids=np.arange(30), uv=uv.reshape(-1, 2),
                        descriptors=rng.integers(0, 256, (30, 32), dtype=np.uint8))
    kf = keyframe_from_frame(3, 9, frame, cam)
    assert kf.key == (3, 9) and kf.t == 1.5
    np.testing.assert_allclose(kf.xy_n, xy, atol=1e-5)
