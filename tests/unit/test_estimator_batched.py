"""The vectorized updaters equal the per-feature reference implementation."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tests.unit.reference_updaters import reference_msckf_update_inplace, reference_slam_update_inplace
from tests.unit.test_estimator_world import make_world, run
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.updaters import (
    Track,
    _clone_arrays,
    _pad,
    _triangulate_once,
    msckf_update_inplace,
    slam_update_inplace,
    triangulate_batch,
)
from zenvio.agent.estimator.whitening import whitening
from zenvio.agent.variants import make_estimator
from zenvio.geometry.camera import distort
from zenvio.sensors import CameraFrame


def _state_with_tracks(seed=3):
    w = make_world(duration=4.0, seed=seed)
    _, _, est = run(w, "indp-slam")
    st = est.st
    # Fresh synthetic tracks over the current window from the world's landmarks.
    clones = list(st.clones.values())
    cam = w.sensors.calibration.camera
    rng = np.random.default_rng(0)
    tracks = {}
    for tid, L in enumerate(w.landmarks[rng.permutation(len(w.landmarks))[:300]]):
        times, xn, W = [], [], []
        for c in clones[rng.integers(0, 4):]:
            Rt, pt, *_ = w.truth_at(c.t)
            pI = Rt.T @ (L - pt)
            pC = w.sensors.calibration.R_CtoI.T @ (pI - w.sensors.calibration.p_CinI)
            if pC[2] < 0.5:
                continue
            x = pC[:2] / pC[2]
            uv = distort(cam, x[None])[0]
            if not (0 < uv[0] < cam.width and 0 < uv[1] < cam.height):
                continue
            times.append(c.t)
            xn.append(x + rng.normal(0, 1 / 400, 2))
            W.append(whitening(cam, x[None], 1.0)[0])
        if len(times) >= 4:
            tracks[tid] = Track(times, xn, W)
        if len(tracks) == 6:
            break
    return est, tracks


def test_batched_msckf_matches_reference():
    est, tracks = _state_with_tracks()
    assert len(tracks) >= 4
    o = EstimatorOptions()
    a, b = copy.deepcopy(est.st), copy.deepcopy(est.st)
    sa = {"rejected_chi2": 0, "triangulation_failed": 0}
    sb = dict(sa)
    ua = reference_msckf_update_inplace(a, tracks, o, sa)
    ub = msckf_update_inplace(b, tracks, o, sb)
    assert sorted(ua) == sorted(ub) and len(ua) >= 3
    assert np.allclose(sh.covariance(a), sh.covariance(b), atol=1e-12, rtol=1e-6)
    assert np.allclose(a.imu.p_IinG, b.imu.p_IinG, atol=1e-9)
    assert np.allclose(a.imu.R_ItoG, b.imu.R_ItoG, atol=1e-9)


def test_batched_slam_update_matches_reference():
    w = make_world(duration=6.0, seed=4)
    _, _, est = run(w, "indp-slam")
    st = est.st
    assert st.slam
    newest = list(st.clones.values())[-1]
    cam = w.sensors.calibration.camera
    obs = {}
    for tid, f in st.slam.items():
        pI = newest.R_ItoG.T @ (f.p_FinG - newest.p_IinG)
        pC = w.sensors.calibration.R_CtoI.T @ (pI - w.sensors.calibration.p_CinI)
        x = pC[:2] / pC[2] + 0.002
        obs[tid] = Track([newest.t], [x], [whitening(cam, x[None], 1.0)[0]])
    o = EstimatorOptions()
    a, b = copy.deepcopy(st), copy.deepcopy(st)
    s = {"rejected_chi2": 0, "triangulation_failed": 0}
    ra = reference_slam_update_inplace(a, obs, o, dict(s))
    rb = slam_update_inplace(b, obs, o, dict(s))
    assert ra == rb
    assert np.allclose(sh.covariance(a), sh.covariance(b), atol=1e-12, rtol=1e-6)
    for tid in a.slam:
        assert np.allclose(a.slam[tid].p_FinG, b.slam[tid].p_FinG, atol=1e-10)


def test_static_init_mode_end_to_end():
    """init_mode='static': waits for a still interval, then runs gravity-aligned (yaw 0)."""
    w = make_world(duration=3.0, seed=6, n_landmarks=600)
    s = w.sensors

    est = make_estimator("indp", s.calibration, None, EstimatorOptions(init_mode="static"))
    # 1.5 s of a still device (true tilt ~ world start), then the world's frames shifted.
    n = 600
    Rt = w.R_ItoG[0]
    rng = np.random.default_rng(0)
    t_still = np.arange(n) / 400.0
    acc = np.tile(Rt.T @ np.array([0, 0, 9.81]), (n, 1)) + rng.normal(0, 0.03, (n, 3))
    gyr = rng.normal(0, 0.003, (n, 3)) + 0.001
    est.feed_imu_batch(t_still[:200], gyr[:200], acc[:200])

    empty = CameraFrame(t_still[199], np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 32), np.uint8))
    assert est.feed_frame(empty).initialized is False          # only 0.5 s of data yet
    est.feed_imu_batch(t_still[200:], gyr[200:], acc[200:])
    empty.t = t_still[-1]
    assert est.feed_frame(empty).initialized is True
    t, q, p, cov = est.pose()

    R = Rotation.from_quat(q).as_matrix()
    # Gravity aligned: the true 'up' expressed in I maps to +z.
    assert np.allclose(R @ (Rt.T @ np.array([0, 0, 1.0])), [0, 0, 1], atol=3e-3)
    assert np.allclose(p, 0.0) and cov[2, 2] < 1e-8            # yaw/position define the frame


def test_a_singular_feature_does_not_break_the_batch_triangulation():
    """Recorded from room seed 3 (dc-cmsckf, 60 s), where one feature's normal matrix went
    singular mid Gauss-Newton and numpy's stacked solve raised for the whole frame: now
    that feature alone is given up, the others triangulate exactly as they do alone."""

    z = np.load(Path(__file__).parent / "data" / "singular_triangulation.npz")
    o = EstimatorOptions(max_triangulation_iters=8, triangulation_min_depth_m=0.1, triangulation_max_depth_m=60.0,
                         max_baseline_ratio=30.0)
    geo = (z["Rc"], z["pc"])
    rows = (z["CI"], z["XN"], z["W"], z["mask"])
    pf, valid, _ = _triangulate_once(*geo, *rows, z["R_CtoI"], z["p_CinI"], o)
    assert not valid[6] and valid.sum() == 7
    for f in np.flatnonzero(valid):
        one = tuple(a[f:f + 1] for a in rows)
        p1, v1, _ = _triangulate_once(*geo, *one, z["R_CtoI"], z["p_CinI"], o)
        assert v1[0] and np.array_equal(p1[0], pf[f])


def test_drop_rounds_retriangulate_only_what_changed():
    """triangulate_batch re-solves only the features that lost an observation; the result
    equals solving every feature on its own (all rounds), with outliers forcing 0-2 drops."""

    est, tracks = _state_with_tracks()
    rng = np.random.default_rng(5)
    for k, tr in enumerate(tracks.values()):
        for j in range(k % 3):              # 0, 1 or 2 gross outliers
            tr.xn[j + 1] = tr.xn[j + 1] + rng.normal(scale=0.05, size=2)
    st, o = est.st, EstimatorOptions()
    _, Rc, pc, _, _ = _clone_arrays(st, o.use_fej)
    col = {c.t: k for k, c in enumerate(st.clones.values())}
    ids, CI, XN, W, mask = _pad(tracks, col)
    stats = {}
    got = triangulate_batch(Rc, pc, CI, XN, W, mask, st.R_CtoI, st.p_CinI, o, stats)
    assert stats["outlier_obs"] >= 3
    one_stats = {}
    for f in range(len(ids)):
        sl = slice(f, f + 1)
        ref = triangulate_batch(Rc, pc, CI[sl], XN[sl], W[sl], mask[sl], st.R_CtoI, st.p_CinI, o, one_stats)
        for a, b in zip(got, ref):
            np.testing.assert_allclose(a[f], b[0], rtol=0, atol=1e-12)
    assert one_stats["outlier_obs"] == stats["outlier_obs"]
