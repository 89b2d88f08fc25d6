"""Worlds, frame modes, determinism, start times, OpenVINS mode, CLI."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from zenvio.cli.main import main
from zenvio.protocol.recording import read_sensors
from zenvio.sim.camera_synthesis import CameraSim
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import build_scene, simulate


def test_same_seed_same_run_other_seed_other_noise():
    cfg = load_scenario("ar_table", duration_s=4.0, agents={"count": 2})
    a, b, c = simulate(cfg, 11), simulate(cfg, 11), simulate(cfg, 12)
    for sa, sb, sc in zip(a.sensors, b.sensors, c.sensors):
        np.testing.assert_array_equal(sa.imu.accel, sb.imu.accel)
        for fa, fb in zip(sa.frames, sb.frames):
            np.testing.assert_array_equal(fa.uv, fb.uv)
            np.testing.assert_array_equal(fa.descriptors, fb.descriptors)
        assert not np.array_equal(sa.imu.accel, sc.imu.accel)
    # The layout (world + trajectories) is frozen by layout_seed across run seeds.
    np.testing.assert_array_equal(a.landmarks.p_FinW, c.landmarks.p_FinW)
    np.testing.assert_array_equal(a.truth[0].p_IinG, c.truth[0].p_IinG)


def test_own_frame_is_gravity_aligned_first_pose_without_yaw():
    shared = simulate(load_scenario("ar_table", duration_s=5.0, agents={"count": 2}), 4)
    own = simulate(load_scenario("ar_table", duration_s=5.0, agents={"count": 2}, frames="own"), 4)
    for ts, to, so in zip(shared.truth, own.truth, own.sensors):
        assert so.frame_mode == "own"
        np.testing.assert_allclose(to.p_IinG[0], 0.0, atol=1e-12)
        R0 = Rotation.from_quat(to.q_ItoG[0]).as_matrix()
        assert abs(np.arctan2(R0[1, 0], R0[0, 0])) < 1e-9  # yaw zeroed
        T = to.T_ownToWorld
        assert np.allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1])  # gravity-aligned
        np.testing.assert_allclose(to.p_IinG @ T[:3, :3].T + T[:3, 3], ts.p_IinG, atol=1e-9)
        R_w = Rotation.from_matrix(T[:3, :3]) * Rotation.from_quat(to.q_ItoG)
        assert np.max((R_w.inv() * Rotation.from_quat(ts.q_ItoG)).magnitude()) < 1e-9
        np.testing.assert_allclose(so.initial.p_IinG, to.p_IinG[0])
        np.testing.assert_allclose(so.initial.q_ItoG, to.q_ItoG[0])
    # Sensors do not depend on the frame mode.
    np.testing.assert_array_equal(shared.sensors[1].imu.gyro, own.sensors[1].imu.gyro)


def test_start_times_and_perturbed_initial_state():
    cfg = load_scenario("ar_table", duration_s=6.0, agents={"count": 2, "start_times_s": [0.0, 2.0]},
                        init={"perturb": True})
    res = simulate(cfg, 0)
    s1 = res.sensors[1]
    assert s1.frames[0].t == pytest.approx(2.0) and s1.imu.t[0] == s1.frames[0].t
    assert s1.frames[-1].t == pytest.approx(6.0)
    errs = []
    for s, tr in zip(res.sensors, res.truth):
        P = s.initial.covariance
        d = np.concatenate([(Rotation.from_quat(s.initial.q_ItoG) * Rotation.from_quat(tr.q_ItoG[0]).inv()).as_rotvec(),
                            s.initial.p_IinG - tr.p_IinG[0], s.initial.v_IinG - tr.v_IinG[0],
                            s.initial.bg - tr.bg[0], s.initial.ba - tr.ba[0]])
        assert np.all(d != 0)
        errs.append(d @ np.linalg.solve(P, d))
    assert max(errs) < 45.0  # chi2(15) 99.99 %


def test_building_walls_occlude_and_agents_split_the_building():
    cfg = load_scenario("building", duration_s=30.0)
    res = simulate(cfg, 0)
    w = cfg.world
    rw = w.corridor_length_m / w.rooms_per_side
    half = w.corridor_width_m / 2
    checked = 0
    for k, (s, tr) in enumerate(zip(res.sensors, res.truth)):
        counts = np.array([len(f.track_ids) for f in s.frames])
        assert counts.mean() > 0.8 * cfg.camera.max_features
        for j, f in enumerate(s.frames):
            i = int(np.searchsorted(tr.t, f.t))
            p = tr.p_IinG[i]
            floor = int(p[2] // w.floor_height_m)
            pts = res.landmarks.p_FinW[res.obs_landmark_ids[k][j]]
            if p[0] > w.corridor_length_m - 0.5:
                continue  # near the open stair hall
            # Slabs: nothing from another storey, except through the stair-hall opening.
            off = pts[:, 0] < w.corridor_length_m
            assert np.all((pts[off, 2] >= floor * w.floor_height_m - 0.02)
                          & (pts[off, 2] <= (floor + 1) * w.floor_height_m + 0.02))
            if abs(p[1]) > half + 0.3:  # inside a room: full walls hide the other rooms
                side = np.sign(p[1])
                room = int(p[0] // rw)
                in_rooms = side * pts[:, 1] > half + 0.05
                x = pts[in_rooms, 0]
                assert np.all((x >= room * rw - 0.02) & (x <= (room + 1) * rw + 0.02))
                checked += 1
    assert checked > 50
    seen = [set(np.concatenate(ids).tolist()) for ids in res.obs_landmark_ids]
    overlap = len(seen[0] & seen[1]) / min(len(seen[0]), len(seen[1]))
    assert overlap < 0.3  # different parts of the building, small overlap


def test_room_fits_around_trajectory_file(shared_data):
    f = shared_data / "euroc" / "MH_03_medium.txt"
    cfg = load_scenario("room", duration_s=60.0, agents={"count": 1},
                        trajectory={"kind": "file", "files": [str(f)]})
    res = simulate(cfg, 0)
    p = res.truth[0].p_IinG
    lm = res.landmarks.p_FinW
    # Box: trajectory bbox + 2 m horizontally, -0.5 m / +1.5 m vertically.
    assert lm[:, 2].min() < p[:, 2].min() - 0.4 and lm[:, 2].max() > p[:, 2].max() + 1.4
    assert lm[:, 0].min() < p[:, 0].min() - 1.9 and lm[:, 1].max() > p[:, 1].max() + 1.9
    inside = np.all((lm > lm.min(axis=0) + 0.05) & (lm < lm.max(axis=0) - 0.05), axis=1)
    d, _ = cKDTree(p).query(lm[inside])
    assert inside.sum() > 10 and d.min() >= 0.99  # clutter keeps 1 m from the path
    counts = np.array([len(f.track_ids) for f in res.sensors[0].frames])
    assert counts.mean() > 0.8 * cfg.camera.max_features
    assert res.sensors[0].imu.t[0] == 0.0


def test_openvins_mode_spawns_points_at_range_and_reuses_them():
    cfg = load_scenario("room", duration_s=10.0, agents={"count": 2}, world={"landmarks": "openvins"})
    res = simulate(cfg, 0)
    n_obs = 0
    for k, (s, tr) in enumerate(zip(res.sensors, res.truth)):
        counts = np.array([len(f.track_ids) for f in s.frames])
        assert counts.mean() > 0.9 * cfg.camera.max_features
        n_obs += counts.sum()
    assert len(res.landmarks.ids) < 0.5 * n_obs / 10  # a global map, reused across frames
    # Spawned at 5-7 m from the camera that spawned them: the first sighting is in range.
    first = {}
    s, tr = res.sensors[0], res.truth[0]
    for j, f in enumerate(s.frames[:5]):
        i = int(np.searchsorted(tr.t, f.t))
        for lm in res.obs_landmark_ids[0][j]:
            first.setdefault(int(lm), tr.p_IinG[i])
    d = np.array([np.linalg.norm(res.landmarks.p_FinW[l] - p) for l, p in first.items()])
    assert np.median(d) > 4.5 and np.median(d) < 7.5


def test_cli_writes_recording(tmp_path, capsys):
    out = tmp_path / "run.mcap"
    rc = main(["sim", "--scenario", "ar_table", "--agents", "2", "--duration", "2", "--seed", "3",
               "--frames", "own", "--out", str(out)])
    assert rc == 0 and out.is_file()
    sensors = read_sensors(out)
    assert len(sensors) == 2 and sensors[0].frame_mode == "own"
    assert "wrote" in capsys.readouterr().err
    rc = main(["sim", "--scenario", "ar_table", "--imu", "x_imu0.csv", "--out", str(out)])
    assert rc == 2 and "--imu" in capsys.readouterr().err


def test_building_storey_prefilter_is_exact():
    cfg = load_scenario("building", duration_s=200.0)
    world, motions = build_scene(cfg, 0)
    sim = CameraSim(cfg.camera, world)
    R_CtoI, p_CinI = np.asarray(cfg.camera.R_CtoI), np.asarray(cfg.camera.p_CinI)
    n_frames, n_pruned = 0, 0
    for m in motions:
        t = m.t_imu[m.frame_idx][::25]
        R_ItoG = m.traj.rotation(t).as_matrix()
        for Ri, pi in zip(R_ItoG, m.traj.position(t)):
            R, p = Ri @ R_CtoI, pi + Ri @ p_CinI
            fast = sim.visible(R, p)[0]
            storey, world.storey = world.storey, None
            full = sim.visible(R, p)[0]
            world.storey = storey
            np.testing.assert_array_equal(fast, full)
            n_frames += 1
            n_pruned += world.potentially_visible(p) is not None
    assert n_frames > 50 and n_pruned > 0.5 * n_frames
    # Some sampled poses are on the stairs or upper storey.
    zs = np.concatenate([m.traj.position(m.t_imu[::400])[:, 2] for m in motions])
    assert zs.max() > cfg.world.floor_height_m
