"""Batched common-feature geometry (agent/fusion/views.py) against the per-feature reference."""
from __future__ import annotations

import numpy as np

from tests.unit.test_fusion_views import _view
from zenvio.agent.fusion.ci import split_projection, split_projection_joint_many
from zenvio.agent.fusion.views import (
    View,
    robust_triangulate_views,
    robust_triangulate_views_batch,
    triangulate_views,
    triangulate_views_batch,
    view_system,
    view_systems,
)


def _feature_sets(seed: int, n: int):
    """n random features, each seen by 1-3 robots (different extrinsics, 2-6 observations,
    1 px noise), some with a gross outlier, some degenerate (no parallax) or behind."""
    rng = np.random.default_rng(seed)
    sets = []
    for f in range(n):
        p_F = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(2, 8)])
        views = [_view(rng, int(rng.integers(2, 7)), p_F=p_F, extr_angle=rng.uniform(-1, 1), noise=1 / 400, K=8)
                 for _ in range(int(rng.integers(1, 4)))]
        kind = f % 7
        if kind == 1:                         # a wrong pixel on the right track
            views[-1].xn[rng.integers(len(views[-1]))] += rng.normal(scale=0.05, size=2)
        elif kind == 2:                       # two of them: two drops, or a failure
            for v in views:
                v.xn[0] += 0.04
        elif kind == 3:                       # no parallax: every camera at the same place
            v = views[0]
            views = [View(v.R_ItoG, np.repeat(v.p_IinG[:1], len(v), 0), v.xn, v.W, v.R_CtoI, v.p_CinI,
                          v.clone_index)]
        elif kind == 4:                       # observations that put the point behind
            views[0].xn[:] *= -1.0
        sets.append(views)
    return sets


def test_triangulate_views_batch_matches_the_per_feature_reference():
    sets = _feature_sets(0, 60)
    pf, ok = triangulate_views_batch(sets, iters=8, min_depth=0.1, max_depth=60.0)
    n_ok = 0
    for f, views in enumerate(sets):
        ref = triangulate_views(views, iters=8, min_depth=0.1, max_depth=60.0)
        assert ok[f] == (ref is not None), f
        if ref is not None:
            n_ok += 1
            np.testing.assert_allclose(pf[f], ref, rtol=0, atol=1e-9)
    assert 20 < n_ok < 60          # both outcomes exercised


def test_robust_triangulate_views_batch_matches_the_per_feature_reference():
    sets = _feature_sets(1, 70)
    got = robust_triangulate_views_batch(sets, 13.8, 3, iters=8, min_depth=0.1, max_depth=60.0)
    n_drops = 0
    for f, views in enumerate(sets):
        pf, kept, drops = robust_triangulate_views(views, 13.8, None, 3, iters=8, min_depth=0.1, max_depth=60.0)
        bpf, bkept, bdrops = got[f]
        assert (pf is None) == (bpf is None) and drops == bdrops, f
        assert [len(v) for v in kept] == [len(v) for v in bkept]
        for a, b in zip(kept, bkept):
            np.testing.assert_array_equal(a.xn, b.xn)
            np.testing.assert_array_equal(a.clone_index, b.clone_index)
        if pf is not None:
            np.testing.assert_allclose(bpf, pf, rtol=0, atol=1e-9)
        n_drops += drops
    assert n_drops >= 10           # the drop rounds are exercised


def test_view_systems_match_view_system():
    sets = _feature_sets(2, 12)
    views = [v for vs in sets for v in vs]
    rng = np.random.default_rng(3)
    pts = np.array([[0.2, -0.1, 4.0]]) + rng.normal(scale=0.1, size=(len(views), 3))
    for v, p, got in zip(views, pts, view_systems(views, pts)):
        for a, b in zip(view_system(v, p), got):
            assert a.shape == b.shape
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(a).max()))


def test_split_projection_joint_many_gives_the_same_update_as_split_projection():
    """Same joint rows up to an orthonormal change of basis: equal Gram matrices of [H_i H_o r]."""

    rng = np.random.default_rng(4)
    feats = []
    for f in range(8):
        def sys_(m, n):
            return rng.normal(size=(m, n)), rng.normal(size=(m, 3)), rng.normal(size=m)
        mine = sys_(2 * int(rng.integers(2, 8)), 30)
        others = [sys_(2 * int(rng.integers(2, 8)), int(rng.integers(1, 4)) * 6) for _ in range(int(rng.integers(1, 4)))]
        feats.append((*mine, others))
    for (H_i, Hf_i, r_i, others), (jH, jHo, jr) in zip(feats, split_projection_joint_many(feats)):
        ref = split_projection(H_i, Hf_i, r_i, others)
        A = np.concatenate([ref.joint_H_i] + ref.joint_H_others + [ref.joint_r[:, None]], axis=1)
        B = np.concatenate([jH] + jHo + [jr[:, None]], axis=1)
        assert A.shape == B.shape
        np.testing.assert_allclose(B.T @ B, A.T @ A, rtol=0, atol=1e-9 * np.abs(A.T @ A).max())
