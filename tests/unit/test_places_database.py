"""Keyframe database: finding the right keyframe, correspondences, rejection, filters."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.places_scene import (
    make_view,
    make_world,
    pair_truth,
    rejection_trials,
    shuffled_geometry,
)
from zenvio.places import KeyframeDatabase, PlaceKeyframe, PlacesOptions, match_descriptors, verify_two_view


def _kf(agent, frame, t, view):
    return PlaceKeyframe(agent, frame, t, view.xy_n, view.descriptors, view.track_ids)


@pytest.fixture(scope="module")
def scene():
    """60 places, one keyframe each from agent 1, and a second view of every place."""
    rng = np.random.default_rng(7)
    world = make_world(rng, n_places=60, lookalike_fraction=0.3)
    stored = {p: make_view(rng, world, p) for p in range(world.n_places)}
    queries = {p: make_view(rng, world, p) for p in range(world.n_places)}
    db = KeyframeDatabase(PlacesOptions())
    for p, v in stored.items():
        db.add(_kf(1, p, float(p), v))
    return world, stored, queries, db


def test_right_keyframe_found_among_distractors_with_true_pairs(scene):
    _, stored, queries, db = scene
    places = range(0, 60, 4)
    correct_pairs, total_pairs = 0, 0
    for p in places:
        q = queries[p]
        matches = db.query(q.xy_n, q.descriptors, q.track_ids)
        assert matches, f"place {p}: no match"
        best = matches[0]
        assert (best.agent_id, best.frame_id) == (1, p)
        # one-to-one: each track id of either side appears once
        assert len(np.unique(best.pairs[:, 0])) == len(best.pairs)
        assert len(np.unique(best.pairs[:, 1])) == len(best.pairs)
        ok = pair_truth(q, stored[p], best.pairs)
        correct_pairs += ok.sum()
        total_pairs += len(ok)
        # most of the co-visible points are recovered, not just a handful
        assert best.n_inliers >= 0.5 * len(q.track_ids)
    assert correct_pairs / total_pairs >= 0.95


def test_relative_pose_follows_the_naming_convention(scene):
    world, stored, queries, _ = scene
    q, k = queries[5], stored[5]
    db = KeyframeDatabase()
    db.add(_kf(1, 5, 0.0, k))
    (m,) = db.query(q.xy_n, q.descriptors, q.track_ids)
    # x_K = R_QtoK x_Q + t  with  R_QtoK = R_KtoW^T R_QtoW
    R_true = k.R_CtoW.T @ q.R_CtoW
    angle = np.rad2deg(Rotation.from_matrix(m.R_QtoK @ R_true.T).magnitude())
    assert angle < 1.0
    t_true = k.R_CtoW.T @ (q.p_CinW - k.p_CinW)
    cos = np.dot(m.p_QinK_unit, t_true / np.linalg.norm(t_true))
    assert cos > 0.95


def test_query_is_deterministic(scene):
    _, _, queries, db = scene
    q = queries[9]
    a = db.query(q.xy_n, q.descriptors, q.track_ids)
    b = db.query(q.xy_n, q.descriptors, q.track_ids)
    assert [(m.frame_id, m.n_inliers) for m in a] == [(m.frame_id, m.n_inliers) for m in b]
    np.testing.assert_array_equal(a[0].pairs, b[0].pairs)


def test_agent_and_time_filters(scene):
    _, stored, queries, _ = scene
    db = KeyframeDatabase()
    db.add(_kf(1, 3, 10.0, stored[3]))
    db.add(_kf(2, 3, 20.0, make_view(np.random.default_rng(1), scene[0], 3)))
    q = queries[3]
    got = lambda **kw: sorted(m.agent_id for m in db.query(q.xy_n, q.descriptors, q.track_ids, **kw))
    assert got() == [1, 2]
    assert got(exclude_agent=1) == [2]
    assert got(exclude_agent=[1, 2]) == []
    assert got(agents=[1]) == [1]
    assert got(t_max=15.0) == [1]
    assert got(t_min=15.0) == [2]
    assert got(max_per_agent=1, top_k=1) in ([1], [2])


def test_removed_keyframes_are_never_returned_even_before_a_rebuild(scene):
    _, stored, queries, _ = scene
    db = KeyframeDatabase(PlacesOptions(rebuild_fraction=1.0))
    for p in range(10):
        db.add(_kf(1, p, float(p), stored[p]))
    assert db.remove(1, 4)
    assert not db.remove(1, 4)
    q = queries[4]
    assert db.query(q.xy_n, q.descriptors, q.track_ids) == []
    q = queries[6]
    assert db.query(q.xy_n, q.descriptors, q.track_ids)[0].frame_id == 6


def test_rebuilt_index_still_maps_rows_to_the_right_keyframes(scene):
    _, stored, queries, _ = scene
    db = KeyframeDatabase(PlacesOptions(rebuild_fraction=0.2))
    for p in range(10):
        db.add(_kf(1, p, float(p), stored[p]))
    for p in (0, 1, 2):
        db.remove(1, p)
    assert db.stats["rebuilds"] >= 1
    for p in (3, 7, 9):
        q = queries[p]
        assert db.query(q.xy_n, q.descriptors, q.track_ids)[0].frame_id == p
    q = queries[1]
    assert db.query(q.xy_n, q.descriptors, q.track_ids) == []


@pytest.mark.parametrize("kind", ["hash", "multihash"])
def test_hashed_indexes_find_close_views(scene, kind):
    world, stored, _, _ = scene
    rng = np.random.default_rng(3)
    db = KeyframeDatabase(PlacesOptions(index=kind))
    for p in range(20):
        db.add(_kf(1, p, float(p), stored[p]))
    found = 0
    for p in range(0, 20, 2):
        q = make_view(rng, world, p, flip_prob=0.02)
        m = db.query(q.xy_n, q.descriptors, q.track_ids)
        found += bool(m) and m[0].frame_id == p
    assert found >= 9


def test_false_accept_rate_under_lookalikes_and_injected_keyframes():
    """Look-alike landmarks (50 % of points in look-alike groups across places), an
    injected keyframe with the right descriptors and shuffled keypoints, and a
    'look-alike place' (the query place's descriptors on another place's geometry) are
    in every database; in half of the trials the true keyframe is absent
    (bench.places_scene.rejection_trials). Any accepted match that is not the true
    keyframe is a false accept."""
    c = rejection_trials(160, PlacesOptions())
    false_accept_rate = c["wrong"] / max(c["accepted"], 1)
    print(f"accepted {c['accepted']}, wrong {c['wrong']} ({100 * false_accept_rate:.2f} %), "
          f"absent-trial accepts {c['absent_accepts']}/{c['absent_trials']}, "
          f"recall {c['hits']}/{c['present']}, wrong pairs {c['wrong_pairs']}/{c['pairs']}")
    assert c["accepted"] >= 60  # the rate is measured over real accepts
    assert false_accept_rate <= 0.01
    assert c["absent_accepts"] / c["absent_trials"] <= 0.01
    assert c["hits"] / c["present"] >= 0.95  # rejection does not come from refusing everything
    assert c["wrong_pairs"] / c["pairs"] <= 0.01


def test_weak_gates_do_let_false_accepts_through():
    """The trial harness can fail: with the inlier gates loosened, the injected and
    look-alike keyframes get accepted."""
    c = rejection_trials(8, PlacesOptions(min_inliers=8, min_inlier_ratio=0.1))
    assert c["wrong"] / max(c["accepted"], 1) > 0.2


def test_verification_rejects_random_geometry_and_keeps_true_geometry(scene):
    world, stored, queries, _ = scene
    rng = np.random.default_rng(11)
    q, k = queries[2], stored[2]

    qi, kj = match_descriptors(q.descriptors, k.descriptors, 64, 0.8)
    true = verify_two_view(q.xy_n[qi], k.xy_n[kj])
    fake = shuffled_geometry(rng, k)
    qi2, kj2 = match_descriptors(q.descriptors, fake.descriptors, 64, 0.8)
    bad = verify_two_view(q.xy_n[qi2], fake.xy_n[kj2])
    assert true.n_inliers / len(qi) > 0.8
    assert bad.n_inliers / len(qi2) < 0.3


def test_fundamental_model_also_verifies_but_gives_no_pose(scene):
    _, stored, queries, _ = scene
    db = KeyframeDatabase(PlacesOptions(verify="fundamental"))
    for p in range(6):
        db.add(_kf(1, p, float(p), stored[p]))
    q = queries[4]
    (best, *_) = db.query(q.xy_n, q.descriptors, q.track_ids)
    assert best.frame_id == 4 and best.R_QtoK is None
    assert pair_truth(q, stored[4], best.pairs).mean() >= 0.95


def test_same_spot_revisit_without_baseline_is_accepted(scene):
    """Pure rotation (no parallax): E = [t]x R fits for any t, so the true matches
    must still be inliers (two devices held at the same spot is common in AR)."""
    world = scene[0]
    rng = np.random.default_rng(21)
    db = KeyframeDatabase()
    for p in range(6):
        db.add(_kf(1, p, float(p), make_view(rng, world, p, baseline_m=0.0)))
    found = 0
    for p in range(6):
        q = make_view(rng, world, p, baseline_m=0.0)
        m = db.query(q.xy_n, q.descriptors, q.track_ids)
        found += bool(m) and m[0].frame_id == p
    assert found == 6


def test_all_zero_descriptors_match_and_vote_for_nothing(scene):
    """A corner the extractor could not describe (ORB's image edge) carries 32 zero bytes:
    0 bits from every other such one, so matching them would pair unrelated corners."""
    rng = np.random.default_rng(3)
    real = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    q = real.copy()
    k = real[::-1].copy()           # the same descriptors, in another order
    q[5] = 0
    k[20] = 0                       # one zero on each side: 0 bits apart, unique, mutual
    qi, kj = match_descriptors(q, k, 80, 0.8)
    assert 5 not in qi and 20 not in kj
    # every other pair still found (q[19]'s partner k[20] was zeroed)
    assert len(qi) == 38 and 19 not in qi and np.all(kj == 39 - qi)
    assert len(match_descriptors(np.zeros((3, 32), np.uint8), k, 80, 0.8)[0]) == 0
    # voting: a query of zero descriptors finds no keyframe, even one holding zeros
    _, stored, _, _ = scene
    v = stored[0]
    zeros = np.zeros_like(v.descriptors)
    db = KeyframeDatabase(PlacesOptions())
    db.add(PlaceKeyframe(1, 0, 0.0, v.xy_n, zeros, v.track_ids))
    assert db.query(v.xy_n, zeros, v.track_ids) == []
