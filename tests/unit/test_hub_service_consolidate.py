"""The hub's consolidation (Initialization-level merge) on synthetic stored history, and
the small pure pieces of the service (recovery ranges, options)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.geometry.align4dof import yaw_matrix
from zenvio.hub.service import memory
from zenvio.hub.service.cm_refine import RefineOptions, agent_map_from_windows, refine
from zenvio.hub.service.consolidate import (
    AgentHistory,
    compose_jacobians,
    consolidate,
    inverse_jacobian,
    merge_result,
    triangulate_tracks,
)
from zenvio.hub.service.gaps import EPS_S, T_MAX_S, T_MIN_S, keyframe_missing_ranges, missing_ranges
from zenvio.hub.service.memory import MIN_SNAPSHOT_SCALE
from zenvio.hub.service.memory import rss_bytes as _rss_bytes
from zenvio.hub.service.merge_trigger import SNAPSHOT_BUDGET_SHARE, SNAPSHOT_EXPANSION
from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions, load_hub_options
from zenvio.protocol import codec, messages
from zenvio.protocol.zenoh_config import ZenohOptions
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

# camera looks along the IMU x axis: z_C = x_I, x_C = -y_I, y_C = -z_I
R_CtoI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
p_CinI = np.array([0.05, 0.0, 0.02])


def room_landmarks(rng, n=700, half=5.0, height=3.0):
    """Points on the four walls of a square room (world frame), with ORB-like descriptors."""
    s = rng.uniform(-half, half, n)
    z = rng.uniform(0.0, height, n)
    wall = rng.integers(0, 4, n)
    x = np.select([wall == 0, wall == 1, wall == 2], [np.full(n, half), np.full(n, -half), s], s)
    y = np.select([wall == 0, wall == 1, wall == 2], [s, s, np.full(n, half)], np.full(n, -half))
    return np.column_stack([x, y, z]), rng.integers(0, 256, (n, 32), dtype=np.uint8)


def make_agent(agent_id, landmarks, desc, rng, yaw_AinW=0.0, p_AinW=np.zeros(3), phase=0.0, duration=12.0,
               rate=10.0, window_s=1.0, kf_every=5, sigma=0.001, track_offset=0):
    """Windows and keyframes of an agent circling in the room, expressed in its own frame
    A (x_W = R_z(yaw) x_A + p_AinW). Returns (windows, keyframes)."""
    R_AtoW = yaw_matrix(yaw_AinW)
    n = int(duration * rate)
    windows, keyframes = [], []
    clones, obs = [], []
    w_start = -1e-9
    for k in range(n):
        t = k / rate
        ang = phase + 0.5 * t
        p_IinW = np.array([1.5 * np.cos(ang), 1.5 * np.sin(ang), 1.2 + 0.2 * np.sin(2 * ang)])
        R_ItoW = Rotation.from_euler("zyx", [ang + 0.3 * np.sin(t), 0.05 * np.sin(3 * t), 0.05]).as_matrix()
        R_CtoW = R_ItoW @ R_CtoI
        p_CinW = p_IinW + R_ItoW @ p_CinI
        pc = (landmarks - p_CinW) @ R_CtoW
        uv = pc[:, :2] / pc[:, 2:3]
        vis = (pc[:, 2] > 0.3) & (np.abs(uv).max(axis=1) < 0.6)
        ids = np.flatnonzero(vis)
        uv = uv[ids] + rng.normal(scale=sigma, size=(len(ids), 2))
        d = desc[ids].copy()
        flips = rng.integers(0, 256, (len(ids), 8))  # a few bit flips per observation
        for j in range(flips.shape[1]):
            d[np.arange(len(ids)), flips[:, j] // 8] ^= (1 << (flips[:, j] % 8)).astype(np.uint8)
        # the agent's own frame
        R_ItoA = R_AtoW.T @ R_ItoW
        p_IinA = R_AtoW.T @ (p_IinW - p_AinW)
        q = Rotation.from_matrix(R_ItoA).as_quat()
        tracks = ids.astype(np.int64) + track_offset
        clones.append((t, q, p_IinA))
        obs.append((tracks, uv))
        if k % kf_every == 0:
            keyframes.append(messages.Keyframe(agent_id, k, t, q, p_IinA, np.eye(6) * 1e-4, tracks, uv, d))
        if t - w_start >= window_s - 1e-9 or k == n - 1:
            K = len(clones)
            windows.append(messages.HistoryWindow(
                agent_id, len(windows), w_start, t, np.array([c[0] for c in clones]),
                np.array([c[1] for c in clones]), np.array([c[2] for c in clones]), np.eye(6 * K) * 1e-4,
                np.zeros(0, np.int64), np.zeros((0, 3)),
                np.concatenate([np.full(len(o[0]), i) for i, o in enumerate(obs)]).astype(np.int64),
                np.concatenate([o[0] for o in obs]), np.concatenate([o[1] for o in obs]),
                np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))))
            clones, obs, w_start = [], [], t
    return windows, keyframes


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    L, D = room_landmarks(rng)
    return L, D, rng


def test_triangulated_tracks_match_the_landmarks_in_the_agents_frame(scene):
    L, D, rng = scene
    yaw, p = 0.7, np.array([1.0, -2.0, 0.0])
    windows, _ = make_agent("1", L, D, rng, yaw, p, duration=6.0, track_offset=5000)
    tracks = triangulate_tracks(windows, R_CtoI, p_CinI)
    assert len(tracks) > 100
    ids = np.array(sorted(tracks))
    x_A = np.array([tracks[i] for i in ids])
    x_W = x_A @ yaw_matrix(yaw).T + p
    err = np.linalg.norm(x_W - L[ids - 5000], axis=1)
    assert np.median(err) < 0.05, np.median(err)
    # a wrong extrinsic (identity) breaks the geometry: the gates reject most tracks
    assert len(triangulate_tracks(windows, np.eye(3), np.zeros(3))) < 0.2 * len(tracks)


def test_consolidation_recovers_the_4dof_transform_and_leaves_unseen_agents_out(scene):
    L, D, rng = scene
    yaw, p = 0.7, np.array([1.0, -2.0, 0.3])
    w0, k0 = make_agent("0", L, D, rng, duration=12.0)
    w1, k1 = make_agent("1", L, D, rng, yaw, p, phase=1.0, duration=12.0, track_offset=10_000)
    # agent 2 sees a different room: no common features with the others
    L2, D2 = room_landmarks(np.random.default_rng(99))
    w2, k2 = make_agent("2", L2 + 50.0, D2, rng, duration=6.0)
    agents = [AgentHistory("1", 1, w1, k1, R_CtoI, p_CinI), AgentHistory("0", 0, w0, k0, R_CtoI, p_CinI),
              AgentHistory("2", 2, w2, k2, R_CtoI, p_CinI)]
    res = consolidate(agents, np.random.default_rng(0))
    assert res.root == "0"
    assert sorted(res.transforms) == ["0", "1"]
    assert res.components[0] == ["0", "1"] or sorted(res.components[0]) == ["0", "1"]
    assert res.stats["separate_agents"] == 1.0
    q, t, cov = res.transforms["1"]
    est_yaw = Rotation.from_quat(q).as_euler("zyx")[0]
    assert abs(np.angle(np.exp(1j * (est_yaw - yaw)))) < 0.02
    assert np.linalg.norm(t - p) < 0.1
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-15) and cov[2, 2] > 0 and cov[3, 3] > 0
    q0, t0, cov0 = res.transforms["0"]
    assert np.allclose(q0, [0, 0, 0, 1]) and np.allclose(t0, 0)
    assert res.common_features >= 8
    # the wire message round-trips and carries the same numbers
    msg = codec.decode("MergeResult", codec.encode(merge_result(res, "hub", 3, 1.0)))
    tr = {x.agent_id: x for x in msg.transforms}
    assert msg.root_agent == "0" and msg.seq == 3 and set(tr) == {"0", "1"}
    assert np.allclose(tr["1"].p_AinRoot, t) and msg.stats["level_initialization"] == 1.0


def test_chain_through_the_tree_composes_transforms(scene):
    """0 and 2 share nothing directly; both see 1: 2 reaches the root through 1."""
    L, D, rng = scene
    left, right = L[:, 0] < 0.0, L[:, 0] >= 0.0
    # split the room: agent 0 sees only the x<0 half, agent 2 only the x>=0 half, agent 1 both
    La, Da = L.copy(), D.copy()
    La[~left] += 100.0
    Lb = L.copy()
    Lb[~right] += 100.0
    yaw1, p1 = -0.4, np.array([0.5, 0.5, 0.0])
    yaw2, p2 = 1.2, np.array([-1.0, 2.0, 0.1])
    w0, k0 = make_agent("0", La, Da, rng, duration=10.0)
    w1, k1 = make_agent("1", L, D, rng, yaw1, p1, phase=0.5, duration=14.0, track_offset=10_000)
    w2, k2 = make_agent("2", Lb, D, rng, yaw2, p2, phase=2.0, duration=10.0, track_offset=20_000)
    res = consolidate([AgentHistory("0", 0, w0, k0, R_CtoI, p_CinI), AgentHistory("1", 1, w1, k1, R_CtoI, p_CinI),
                       AgentHistory("2", 2, w2, k2, R_CtoI, p_CinI)], np.random.default_rng(1))
    assert sorted(res.transforms) == ["0", "1", "2"]
    q2, t2, cov2 = res.transforms["2"]
    assert abs(np.angle(np.exp(1j * (Rotation.from_quat(q2).as_euler("zyx")[0] - yaw2)))) < 0.03
    assert np.linalg.norm(t2 - p2) < 0.15
    direct = [r for r in res.pairs if sorted(r["agents"]) == ["0", "2"]]
    assert not any(r["ok"] for r in direct), direct
    # uncertainty grows along the chain
    assert np.trace(cov2) > np.trace(res.transforms["1"][2]) > 0


def test_missing_ranges_cover_gaps_before_between_and_after():
    s = lambda i, a, b: (i, int(a * 1e9), int(b * 1e9))
    assert missing_ranges([]) == [(T_MIN_S, T_MAX_S)]
    spans = [s(2, 2.0, 3.0), s(3, 3.0, 4.0), s(6, 6.0, 7.0)]
    r = missing_ranges(spans)
    assert r[0] == (T_MIN_S, pytest.approx(2.0 - EPS_S))
    assert r[1] == (pytest.approx(4.0 + EPS_S), pytest.approx(6.0 - EPS_S))
    assert r[2] == (pytest.approx(7.0 + EPS_S), T_MAX_S)
    # windows dropped by retention are not refetched
    assert missing_ranges(spans, at_count_limit=True)[0][0] == pytest.approx(4.0 + EPS_S)
    assert missing_ranges([s(5, 15.0, 16.0), s(6, 16.0, 20.0)], max_age_s=10.0)[0] == (
        pytest.approx(10.0), pytest.approx(15.0 - EPS_S))
    assert len(missing_ranges([s(5, 5.0, 6.0), s(6, 6.0, 20.0)], max_age_s=10.0)) == 1  # only after the last


def test_hub_options_name_the_bad_field(tmp_path):
    with pytest.raises(ValueError, match="hub.consolidation_period_s"):
        HubOptions(consolidation_period_s=0)
    with pytest.raises(ValueError, match="hub.fleet"):
        HubOptions(fleet="a/b")
    with pytest.raises(ValueError, match="hub.places.ratio"):
        HubOptions(places={"ratio": 3.0})

    f = tmp_path / "hub.toml"
    f.write_text("[hub]\nconsolidation_windows = 5\nbogus = 1\n")
    with pytest.raises(ValueError, match="bogus"):
        load_hub_options(f)
    f.write_text("[hub]\nconsolidation_windows = 5\n")
    assert load_hub_options(f, data_dir=str(tmp_path)).consolidation_windows == 5


def _perturb(R, t, d):
    return Rotation.from_rotvec(d[:3]).as_matrix() @ R, t + d[3:]


def _err(R, t, R0, t0):
    return np.r_[Rotation.from_matrix(R @ R0.T).as_rotvec(), t - t0]


def test_transform_covariance_jacobians_match_finite_differences():
    rng = np.random.default_rng(5)
    R_p, R_e = Rotation.random(2, random_state=3).as_matrix()
    t_p, t_e = rng.normal(size=3), rng.normal(size=3)
    Jp, Je = compose_jacobians(R_p, t_e)
    comp = lambda Rp, tp, Re, te: (Rp @ Re, Rp @ te + tp)
    R0, t0 = comp(R_p, t_p, R_e, t_e)
    h = 1e-6
    num_p, num_e, num_i = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    Ri0, ti0 = R_e.T, -R_e.T @ t_e
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        num_p[:, k] = _err(*comp(*_perturb(R_p, t_p, d), R_e, t_e), R0, t0) / h
        num_e[:, k] = _err(*comp(R_p, t_p, *_perturb(R_e, t_e, d)), R0, t0) / h
        Rq, tq = _perturb(R_e, t_e, d)
        num_i[:, k] = _err(Rq.T, -Rq.T @ tq, Ri0, ti0) / h
    assert np.allclose(Jp, num_p, atol=1e-5)
    assert np.allclose(Je, num_e, atol=1e-5)
    assert np.allclose(inverse_jacobian(R_e, t_e), num_i, atol=1e-5)


def test_consolidation_snapshot_shrinks_to_fit_the_memory_budget(tmp_path, scene, monkeypatch):
    # the budget's share, not this test process's RSS (which is above such a budget)
    monkeypatch.setattr(memory, "rss_bytes", lambda: 0)

    L, D, rng = scene
    w0, k0 = make_agent("0", L, D, rng, duration=8.0, window_s=0.5)
    encoded = [codec.encode(w) for w in w0]
    mean = np.mean([len(e) for e in encoded])
    budget_mb = 20 * mean * SNAPSHOT_EXPANSION / SNAPSHOT_BUDGET_SHARE / 1e6  # room for ~10 windows
    hub = HubNode(HubOptions(data_dir=str(tmp_path), memory_budget_mb=budget_mb), ZenohOptions())
    try:
        for w, e in zip(w0, encoded):
            hub.ingest.store_window(w, e, source="live")
        snap = hub.merges.snapshot(hub.store)
        n = len(snap[0].windows)
        assert 5 <= n <= 10 < len(w0)
        assert [w.window_id for w in snap[0].windows] == [w.window_id for w in w0[-n:]]  # the newest
        roomy = HubNode(HubOptions(data_dir=str(tmp_path), memory_budget_mb=512.0), ZenohOptions())
        assert len(roomy.merges.snapshot(roomy.store)[0].windows) == len(w0)
        roomy.store.close()
    finally:
        hub.store.close()


# ---------------------------------------------------------------------------- memory budget


def fill_hub_child(data_dir: str, extra_mb: float, enforce: bool, n_kf: int, n_feat: int) -> None:
    """In a fresh process: a hub (no Zenoh session) with a budget of its baseline RSS +
    extra_mb, fed n_kf keyframes of n_feat features; prints JSON with the RSS figures."""

    rng = np.random.default_rng(0)
    node = HubNode(HubOptions(data_dir=data_dir, memory_enforce=enforce), ZenohOptions())
    base = _rss_bytes()  # the hub as it starts (libraries, empty index and store)
    budget_mb = base / 1e6 + extra_mb
    node.options.memory_budget_mb = budget_mb
    node.kfdb.options = node.kfdb.options.replace(max_keyframes=node.options.max_index_keyframes())
    peak = 0
    q, p, cov = np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(6) * 1e-4
    for i in range(n_kf):
        kf = messages.Keyframe("0", 5 * i, 0.5 * i, q, p, cov, np.arange(i * n_feat, (i + 1) * n_feat),
                            rng.normal(size=(n_feat, 2)), rng.integers(0, 256, (n_feat, 32), dtype=np.uint8))
        node.ingest.store_keyframe(kf, codec.encode(kf))
        if i % 100 == 99:
            node.memory.enforce()
            peak = max(peak, _rss_bytes())
    st = node.memory.status()
    print(json.dumps({"baseline": base, "budget": budget_mb * 1e6, "peak": peak, "index": len(node.kfdb),
                      "stored": node.store.counts()["keyframe"].get(0, 0), "actions": st["actions_total"],
                      "scale": node.memory.snapshot_scale}))
    node.store.close()
    sys.stdout.flush()


def _run_fill(tmp_path, name: str, enforce: bool) -> dict:
    code = ("import sys; from tests.unit.test_hub_service_consolidate import fill_hub_child as f; "
            f"f(sys.argv[1], 30.0, {enforce}, 1500, 300)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / name)], capture_output=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2], env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    return json.loads(out.stdout.decode().strip().splitlines()[-1])


def test_hub_keeps_its_rss_within_the_memory_budget_by_shedding_the_keyframe_index(tmp_path):
    """Same keyframes, same budget (baseline + 30 MB) in fresh processes: only warning
    goes over the budget; enforcing stays within it, with every keyframe still on disk."""
    warn = _run_fill(tmp_path, "warn", False)
    kept = _run_fill(tmp_path, "enforce", True)
    assert warn["peak"] > warn["budget"], warn  # the load does not fit: the test can fail
    assert kept["peak"] <= kept["budget"], kept
    assert kept["actions"] >= 1 and kept["index"] < warn["index"] and kept["scale"] < 1.0, (kept, warn)
    assert kept["stored"] == warn["stored"] == 1500  # history itself is never evicted


def test_memory_enforcement_sheds_then_relaxes_and_reports_it(tmp_path):
    node = HubNode(HubOptions(data_dir=str(tmp_path), memory_budget_mb=100.0), ZenohOptions())
    rng = np.random.default_rng(1)
    try:
        for i in range(400):
            kf = messages.Keyframe("3", i, 0.1 * i, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6), np.arange(40),
                                rng.normal(size=(40, 2)), rng.integers(0, 256, (40, 32), dtype=np.uint8))
            node.ingest.store_keyframe(kf, codec.encode(kf))
        assert node.memory.enforce(rss=50e6) is None  # within: nothing to do
        act = node.memory.enforce(rss=150e6)  # 1.5x the budget
        assert act["action"] == "shed" and act["index_evicted"] >= 100 and len(node.kfdb) == 400 - act["index_evicted"]
        # the oldest went first, and the lowered cap holds for new keyframes
        assert min(kf.t for kf in node.kfdb.keyframes()) > 0.1 * (act["index_evicted"] - 1)
        assert node.kfdb.options.max_keyframes == act["index_cap"] == len(node.kfdb)
        node.memory.snapshot_scale = 1.0
        k1 = node.merges.snapshot_limits(node.store, 1, rss_bytes=99e6)[1]
        node.memory.snapshot_scale = 0.5
        k2 = node.merges.snapshot_limits(node.store, 1, rss_bytes=99e6)[1]
        assert 1 < k2 < k1 < node.options.consolidation_max_keyframes  # a coarser merge at a lower scale
        # less headroom left above the RSS: the merge reads less as well
        assert node.merges.snapshot_limits(node.store, 1, rss_bytes=99.5e6)[1] < k2
        relax = node.memory.enforce(rss=10e6)
        assert relax["action"] == "relax" and node.memory.snapshot_scale == 1.0
        st = node.status()["memory"]
        assert st["actions_total"] == 2 and [a["action"] for a in st["actions"]] == ["shed", "relax"]
    finally:
        node.store.close()


# ---------------------------------------------------------------------------- CM refinement


def _sim_histories(seed: int, drift_m: float):
    """Two ar_table agents in their own frames (6 s) as the hub stores them: windows of
    1 s with every frame a clone (true pose + a random-walk drift of about drift_m, as an
    estimator's, with a covariance growing from ~0 at the start to drift_m²), the
    recorded IMU and the frames' normalized observations; keyframes at 2 Hz. -> (AgentHistory list, {agent_id: T_ownToWorld})."""

    cfg = load_scenario("ar_table", duration_s=6.0, frames="own", agents__count=2, camera__max_features=150)
    res = simulate(cfg, seed)
    rng = np.random.default_rng(seed)
    out, T = [], {}
    for sens, tru in zip(res.sensors, res.truth):
        cal, aid = sens.calibration, str(sens.agent_id)
        T[aid] = tru.T_ownToWorld
        ft = np.array([f.t for f in sens.frames])
        idx = np.clip(np.searchsorted(tru.t, ft), 0, len(tru.t) - 1)
        walk = np.cumsum(rng.normal(scale=drift_m / np.sqrt(len(ft)), size=(len(ft), 3)), axis=0)
        p, q = tru.p_IinG[idx] + walk, tru.q_ItoG[idx]
        norm = lambda uv: cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), cal.camera.K,
                                              cal.camera.dist_coeffs).reshape(-1, 2)
        windows, kfs = [], []
        edges = np.arange(0.0, ft[-1] + 1.0, 1.0)
        for w_id, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            ks = np.flatnonzero((ft > a - 1e-9) & (ft <= b - 1e-9)) if w_id else np.flatnonzero(ft <= b - 1e-9)
            if not len(ks):
                continue
            imu = (sens.imu.t > (ft[ks[0] - 1] if ks[0] else -1.0)) & (sens.imu.t <= ft[ks[-1]])
            obs = [(j, sens.frames[k]) for j, k in enumerate(ks)]
            windows.append(messages.HistoryWindow(
                aid, w_id, a, b, ft[ks], q[ks], p[ks], np.diag(np.repeat(1e-8 + drift_m ** 2 * ft[ks] / ft[-1], 6)),
                np.zeros(0, np.int64),
                np.zeros((0, 3)), np.concatenate([np.full(len(f.track_ids), j) for j, f in obs]),
                np.concatenate([f.track_ids for _, f in obs]).astype(np.int64),
                np.concatenate([norm(f.uv) for _, f in obs]), sens.imu.t[imu], sens.imu.gyro[imu],
                sens.imu.accel[imu]))
        for k in range(0, len(ft), 5):
            f = sens.frames[k]
            kfs.append(messages.Keyframe(aid, k, ft[k], q[k], p[k], np.eye(6) * 1e-4, np.asarray(f.track_ids, np.int64),
                                      norm(f.uv), np.asarray(f.descriptors, np.uint8)))
        out.append(AgentHistory(aid, int(aid), windows, kfs, np.asarray(cal.R_CtoI), np.asarray(cal.p_CinI), cal))
    return out, T


def _transform_error(tr: dict, T: dict, root: str, a: str) -> tuple[float, float]:
    q, p, _ = tr[a]
    T_true = np.linalg.inv(T[root]) @ T[a]
    yaw_err = Rotation.from_matrix(Rotation.from_quat(q).as_matrix() @ T_true[:3, :3].T).magnitude()
    return float(np.linalg.norm(p - T_true[:3, 3])), float(np.degrees(yaw_err))


@pytest.mark.parametrize("seed", [1, 3])
def test_cm_refinement_on_stored_windows_improves_the_4dof_initialization(seed):
    """With drifting poses (as estimators have), the initialization inherits the drift
    in yaw; the CM solve on the windows (IMU + reprojection + common-point constraints)
    brings the yaw between the frames to a fraction of it, and the position within what
    6 s of monocular VIO gives (a batch solve from the true poses moves them ~6 cm)."""

    agents, T = _sim_histories(seed, drift_m=0.03)
    res = consolidate(agents, np.random.default_rng(0))
    assert set(res.transforms) == {"0", "1"}, res.pairs
    m, tracks = agent_map_from_windows(agents[1])
    assert m.n_kf <= RefineOptions().max_keyframes and m.n_feat == len(tracks) > 50
    ref = refine(agents, res)
    out, st = ref.transforms, ref.stats
    assert out is not None, st
    init_pos, init_deg = _transform_error(res.transforms, T, res.root, "1")
    ref_pos, ref_deg = _transform_error(out, T, res.root, "1")
    assert st["constraints"] >= 15 and st["iterations"] >= 1 and st["converged"] and st["grid_m"] == 0.0
    assert ref_deg < 0.5 * init_deg and ref_pos < 0.1, (init_pos, init_deg, ref_pos, ref_deg)
    assert np.allclose(out["0"][1], 0) and np.allclose(out["0"][0], [0, 0, 0, 1])  # the root stays put
    # the transform's covariance is the solve's (App. C), not the initialization's
    c = out["1"][2]
    assert np.all(np.linalg.eigvalsh(c[2:, 2:]) > 0) and not np.allclose(c, res.transforms["1"][2])
    # the merged map: both agents' keyframes in the root frame, with the agent ids on the wire
    mm = ref.merged
    assert [a.agent_id for a in mm.agents] == ["0", "1"] and all(len(a.t) > 10 for a in mm.agents)
    # the session anchor maps the agent's own pose at its newest keyframe onto the merged map's
    m1, _ = agent_map_from_windows(agents[1])
    t_a, q_a, p_a, cov_a = ref.anchors["1"]
    a1 = mm.agent("1")
    assert abs(t_a - a1.t[-1]) < 1e-9 and np.all(np.linalg.eigvalsh(cov_a) > 0)
    R_a = Rotation.from_quat(q_a)
    np.testing.assert_allclose(R_a.apply(m1.p_IinG[-1]) + p_a, a1.p_IinRoot[-1], atol=1e-9)
    # a warm start from the solution converges at once to the same transforms
    warm = {aid: (float(np.arctan2(Rotation.from_quat(q).as_matrix()[1, 0], Rotation.from_quat(q).as_matrix()[0, 0])),
                  p) for aid, (q, p, _) in out.items()}
    again = refine(agents, res, warm=warm)
    assert again.stats["warm_started_agents"] == 1 and again.stats["iterations"] <= st["iterations"]
    np.testing.assert_allclose(again.transforms["1"][1], out["1"][1], atol=2e-3)
    # a budget too small for exact CM sparsifies; too small for any grid refuses, saying what would do
    sparse = refine(agents, res, memory_limit_bytes=0.999 * st["predicted_bytes"])
    assert sparse.transforms is not None and sparse.stats["grid_m"] > 0 and \
        sparse.stats["constraints"] < st["constraints"]
    # an agent whose windows give no single-map problem is left out, at its 4-dof placement
    import dataclasses

    bad = dataclasses.replace(agents[1], agent_id="2", num=2, windows=agents[1].windows[:1])
    res3 = dataclasses.replace(res, transforms={**res.transforms, "2": res.transforms["1"]})
    three = refine(agents + [bad], res3)
    assert three.transforms is not None and three.stats["skipped_agents"] == 1
    assert three.transforms["2"] is res3.transforms["2"] and "2" not in three.anchors
    none = refine(agents, res, memory_limit_bytes=1e3)
    assert none.transforms is None and none.stats["reason"] == "memory_budget"
    assert none.stats["smallest_budget_bytes"] > 1e3


def test_memory_enforcement_stops_acting_when_nothing_is_left_to_shed(tmp_path):
    node = HubNode(HubOptions(data_dir=str(tmp_path), memory_budget_mb=100.0), ZenohOptions())
    try:
        acts = [node.memory.enforce(rss=500e6) for _ in range(12)]
        done = [a for a in acts if a is not None]
        assert node.memory.snapshot_scale == MIN_SNAPSHOT_SCALE and acts[-1] is None  # no action every second
        assert len(done) == node.memory.status()["actions_total"] < 12
    finally:
        node.store.close()


def test_keyframe_missing_ranges_cover_id_gaps_window_gaps_and_the_tail():
    ns = lambda t: int(round(t * 1e9))
    # keyframes every 5 frames (0.5 s), ids 25..35 missing: the hub was down in between
    spans = [(i, ns(0.1 * i), ns(0.1 * i)) for i in (0, 5, 10, 15, 20, 40, 45)]
    assert keyframe_missing_ranges([]) == [(T_MIN_S, T_MAX_S)]
    got = keyframe_missing_ranges(spans, window_gaps=[(2.2, 3.3), (4.6, T_MAX_S)])
    assert got == [(2.0 + EPS_S, 4.0 - EPS_S), (4.5 + EPS_S, T_MAX_S)]  # merged with the window gap
    # the first stored keyframe is not the first published one: ask before it too
    late = keyframe_missing_ranges(spans[2:])
    assert late[0] == (T_MIN_S, 1.0 - EPS_S) and late[-1] == (4.5 + EPS_S, T_MAX_S)
    # ... unless retention dropped those
    assert keyframe_missing_ranges(spans[2:], at_count_limit=True)[0][0] > 0
