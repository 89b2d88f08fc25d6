"""Camera synthesis: exact projections, tracks, caps, descriptors, outliers."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.sim.camera_synthesis import CameraSim, observe_descriptors
from zenvio.sim.scenario import DescriptorConfig, load_scenario
from zenvio.sim.simulate import build_scene, simulate
from zenvio.sim.world import World


@pytest.fixture(scope="module")
def clean():
    cfg = load_scenario("ar_table", duration_s=20.0, camera={"noise": False},
                        descriptors={"outlier_rate": 0.0})
    return simulate(cfg, seed=2)


def _camera_pose(res, k, t):
    s, tr = res.sensors[k], res.truth[k]
    i = int(np.searchsorted(tr.t, t))
    assert tr.t[i] == t  # frames lie on the IMU/truth grid
    R_ItoG = Rotation.from_quat(tr.q_ItoG[i]).as_matrix()
    R_CtoG = R_ItoG @ s.calibration.R_CtoI
    p_CinG = tr.p_IinG[i] + R_ItoG @ s.calibration.p_CinI
    return R_CtoG, p_CinG


def test_noise_free_observations_equal_cv2_projectpoints(clean):
    n_checked = 0
    for k, s in enumerate(clean.sensors):
        cam = s.calibration.camera
        for j in range(0, len(s.frames), 7):
            f = s.frames[j]
            R_CtoG, p_CinG = _camera_pose(clean, k, f.t)
            pts = clean.landmarks.p_FinW[clean.obs_landmark_ids[k][j]]
            rvec, _ = cv2.Rodrigues(R_CtoG.T)
            tvec = -R_CtoG.T @ p_CinG
            uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist_coeffs)
            np.testing.assert_allclose(f.uv, uv.reshape(-1, 2), atol=1e-6)
            assert np.all((f.uv >= 0) & (f.uv < [cam.width, cam.height]))
            n_checked += len(f.uv)
    assert n_checked > 1000


def test_tracks_keep_ids_and_respect_cap(clean):
    for k, s in enumerate(clean.sensors):
        cap = clean.config.camera.max_features
        counts = np.array([len(f.track_ids) for f in s.frames])
        assert counts.max() <= cap
        assert counts.mean() > 0.9 * cap  # the table scene gives ~the configured count
        tid_to_lm = {}
        lengths = {}
        for j, f in enumerate(s.frames):
            assert len(np.unique(f.track_ids)) == len(f.track_ids)
            for tid, lm in zip(f.track_ids, clean.obs_landmark_ids[k][j]):
                # A track id always follows the same landmark ...
                assert tid_to_lm.setdefault(int(tid), int(lm)) == int(lm)
                lengths[int(tid)] = lengths.get(int(tid), 0) + 1
        # ... and frames of one track are consecutive (new id after a gap).
        first = {}
        for j, f in enumerate(s.frames):
            for tid in f.track_ids:
                first.setdefault(int(tid), j)
        for j, f in enumerate(s.frames):
            for tid in f.track_ids:
                assert j - first[int(tid)] < lengths[int(tid)]
        mean_len_s = np.mean(list(lengths.values())) / s.calibration.camera_rate_hz
        assert 0.5 < mean_len_s < 3.0 * clean.config.camera.track_life_s


def test_agents_share_landmarks_around_the_table(clean):
    seen = [set(np.concatenate(ids).tolist()) for ids in clean.obs_landmark_ids]
    common = seen[0] & seen[1] & seen[2]
    assert len(common) > 0.2 * min(len(x) for x in seen)
    assert len(seen[0] & seen[1]) > 0.4 * min(len(seen[0]), len(seen[1]))


def test_descriptor_flips_grow_with_viewpoint_change():
    rng = np.random.default_rng(0)
    d = DescriptorConfig()
    w = World(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([2.0]), np.ones(1, bool),
              rng.integers(0, 256, (1, 32), dtype=np.uint8))
    lm = np.zeros(400, dtype=np.int64)

    def mean_bits(cam):
        obs = observe_descriptors(rng, w, lm, np.asarray(cam, float), d)
        return np.unpackbits(obs ^ w.descriptors[0], axis=1).sum(axis=1).mean()

    frontal = mean_bits([0, 0, 2.0])
    oblique = mean_bits([2.0 * np.sin(1.0), 0, 2.0 * np.cos(1.0)])
    far = mean_bits([0, 0, 8.0])
    assert frontal < 0.5 * oblique and frontal < 0.5 * far
    assert frontal == pytest.approx(256 * d.flip_base, rel=0.2)


def test_lookalike_groups_and_outliers():
    cfg = load_scenario("ar_table", duration_s=10.0, agents={"count": 1},
                        descriptors={"outlier_rate": 0.1})
    res = simulate(cfg, seed=1)
    out = np.concatenate(res.obs_outlier[0])
    assert abs(out.mean() - 0.1) < 0.03
    # Outliers land far from the true projection on average; inliers within ~1 px noise.
    clean = simulate(load_scenario("ar_table", duration_s=10.0, agents={"count": 1},
                                   descriptors={"outlier_rate": 0.1}, camera={"noise": False}), seed=1)
    err = np.concatenate([np.linalg.norm(a.uv - b.uv, axis=1)
                          for a, b in zip(res.sensors[0].frames, clean.sensors[0].frames)])
    # Pixel noise has its own random stream: same tracks and outliers with noise off.
    inl = ~out
    diff = np.concatenate([a.uv - b.uv for a, b in zip(res.sensors[0].frames, clean.sensors[0].frames)])[inl]
    n = len(diff)
    sigma = cfg.camera.pixel_sigma
    assert n > 1000
    for axis in range(2):
        assert abs(diff[:, axis].std() - sigma) < 5 * sigma / np.sqrt(2 * n)
        assert abs(diff[:, axis].mean()) < 5 * sigma / np.sqrt(n)
    exact = simulate(load_scenario("ar_table", duration_s=10.0, agents={"count": 1},
                                   descriptors={"outlier_rate": 0.0}, camera={"noise": False}), seed=1)
    moved = np.concatenate([np.linalg.norm(a.uv - b.uv, axis=1)
                            for a, b in zip(clean.sensors[0].frames, exact.sensors[0].frames)])
    assert np.all(moved[inl] == 0) and np.median(moved[out]) > 50 * sigma
    world, _ = build_scene(cfg, 0)
    bits = np.unpackbits(world.descriptors, axis=1).astype(np.int16)
    # Some pairs of landmarks are near-identical (look-alike texture).
    sub = bits[:600]
    dist = np.abs(sub[:, None, :] - sub[None, :, :]).sum(axis=2)
    np.fill_diagonal(dist, 256)
    assert (dist.min(axis=1) <= 2 * cfg.descriptors.lookalike_bits).sum() >= 10
    assert np.median(dist.min(axis=1)) > 80


def test_descriptors_match_across_agents_but_not_trivially(clean):
    def first_desc(k):
        d = {}
        for ids, f in zip(clean.obs_landmark_ids[k], clean.sensors[k].frames):
            for lm, de in zip(ids, f.descriptors):
                d.setdefault(int(lm), de)
        return d

    a, b = first_desc(0), first_desc(1)
    common = sorted(set(a) & set(b))
    assert len(common) > 30
    keys = np.array(list(b))
    B = np.array([b[int(k)] for k in keys])
    same, other = [], []
    for lm in common:
        dist = np.unpackbits(B ^ a[lm], axis=1).sum(axis=1)
        same.append(dist[keys == lm][0])
        other.append(dist[keys != lm].min())
    same, other = np.array(same), np.array(other)
    # A nearest-neighbour matcher gets most cross-agent matches right, not all.
    correct = np.mean(same < other)
    assert correct > 0.8, correct
    assert np.median(same) < 0.7 * np.median(other)
    assert np.median(same) > 20  # viewpoint change costs bits, as with real ORB


def test_batched_visibility_equals_per_frame(clean):
    world, motions = build_scene(clean.config, clean.config.layout_seed)
    sim = CameraSim(clean.config.camera, world)
    m = motions[0]
    t = m.t_imu[m.frame_idx][:100]
    R_ItoG = m.traj.rotation(t).as_matrix()
    R = R_ItoG @ np.asarray(clean.config.camera.R_CtoI)
    p = m.traj.position(t) + R_ItoG @ np.asarray(clean.config.camera.p_CinI)
    batch = sim.visible_batch(R, p, chunk=16)
    for j in range(len(t)):
        idx, uv, _ = sim.visible(R[j], p[j], occlusion=False)
        np.testing.assert_array_equal(batch[j][0], idx)
        np.testing.assert_allclose(batch[j][1], uv, rtol=0, atol=1e-9)
        assert len(idx) > 50
