"""History storage of dc-full-history (CI-VIO §IV-F, eq 30): non-overlapping, gap-free,
bounded windows; trimmed windows are exact marginals; the public add_history_window /
add_history_keyframe feed the same store and database as received shares; keyframes of
another place are not matched."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from zenvio.agent.fusion.cooperative import CooperativeAgent
from zenvio.agent.fusion.history import PeerHistory, trim_window
from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.places import PlacesOptions
from zenvio.protocol.messages import HistoryWindow
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate

DT = 0.1
K = 11


def _cov(n_clones_total: int, rng) -> np.ndarray:
    A = rng.normal(size=(6 * n_clones_total, 6 * n_clones_total))
    return A @ A.T / (6 * n_clones_total) + np.eye(6 * n_clones_total)


def _window(agent: int, last: int, P_all: np.ndarray, n_clones: int = K) -> HistoryWindow:
    """The sliding window ending at clone ``last`` of a stream whose joint clone covariance
    is P_all: clone k at t = k DT, one observation of track k // 7 per clone."""
    ks = np.arange(max(0, last - n_clones + 1), last + 1)
    cols = (6 * ks[:, None] + np.arange(6)).reshape(-1)
    return HistoryWindow(
        agent_id=str(agent), window_id=int(last), t_start=float(ks[0] * DT), t_end=float(ks[-1] * DT),
        clone_t=ks * DT, clone_q_ItoG=np.tile([0.0, 0.0, 0.0, 1.0], (len(ks), 1)),
        clone_p_IinG=np.column_stack([ks, np.zeros(len(ks)), np.zeros(len(ks))]).astype(float),
        clone_covariance=P_all[np.ix_(cols, cols)], slam_ids=np.zeros(0, np.int64), slam_p_FinG=np.zeros((0, 3)),
        obs_clone=np.arange(len(ks)), obs_track_ids=(ks // 7).astype(np.int64), obs_uv=np.c_[ks, -ks] * 1e-3,
        imu_t=np.zeros(0), imu_gyro=np.zeros((0, 3)), imu_accel=np.zeros((0, 3)))


def _stored_clones(store: PeerHistory, agent: int) -> list[np.ndarray]:
    return [np.round(w.clone_t / DT).astype(int) for w in store.windows.get(agent, {}).values()]


@pytest.mark.parametrize("share_every", [1, 3, 5, 10, 11])
def test_windows_are_non_overlapping_and_gap_free(share_every):
    rng = np.random.default_rng(share_every)
    n = 120
    P_all = _cov(n, rng)
    store = PeerHistory(PlacesOptions(), max_windows=1000)
    for last in range(0, n, share_every):
        store.add_window(_window(1, last, P_all))
    clones = _stored_clones(store, 1)
    got = np.concatenate(clones)
    assert len(got) == len(set(got.tolist()))          # no clone stored twice
    last_share = (n - 1) // share_every * share_every
    assert set(got.tolist()) >= set(range(0, last_share - K + 1))  # no gap (up to the live window)
    # Windows are not fragmented: each holds (about) the clones new since the previous one.
    assert min(len(c) for c in clones[1:-1]) >= min(share_every, K)
    # Every stored window is the exact marginal of the stream's covariance.
    for w, ks in zip(store.windows[1].values(), clones):
        cols = (6 * ks[:, None] + np.arange(6)).reshape(-1)
        np.testing.assert_array_equal(w.clone_covariance, P_all[np.ix_(cols, cols)])
        np.testing.assert_array_equal(np.round(w.clone_t[w.obs_clone] / DT).astype(int), ks)  # obs renumbered


def test_windows_are_bounded_oldest_evicted():
    P_all = _cov(200, np.random.default_rng(0))
    store = PeerHistory(PlacesOptions(), max_windows=4)
    for last in range(0, 200):
        store.add_window(_window(2, last, P_all))
    assert store.n_windows(2) == 4
    clones = np.concatenate(_stored_clones(store, 2))
    assert clones.min() > 150                           # only the newest windows remain
    # Tracks only in evicted windows are forgotten too.
    assert not store.has_track(2, 0) and store.has_track(2, int(clones.max()) // 7)


def test_out_of_order_window_stores_only_what_is_new():
    P_all = _cov(60, np.random.default_rng(1))
    store = PeerHistory(PlacesOptions())
    store.add_window(_window(3, 40, P_all), in_order=False)      # clones 30..40
    store.add_window(_window(3, 35, P_all), in_order=False)      # 25..35: only 25..29 are new
    store.add_window(_window(3, 38, P_all), in_order=False)      # nothing new
    clones = sorted(_stored_clones(store, 3), key=lambda c: c[0])
    assert [c.tolist() for c in clones] == [list(range(25, 30)), list(range(30, 41))]
    w = store.windows[3][min(store.windows[3], key=lambda s: store.windows[3][s].clone_t[0])]
    assert w is not None and len(w.clone_t) == 5


def test_track_observations_skip_the_live_window_and_cap_windows():
    P_all = _cov(60, np.random.default_rng(2))
    store = PeerHistory(PlacesOptions())
    for last in range(0, 60):
        store.add_window(_window(1, last, P_all))
    # Track 3 is seen at clones 21..27; clones >= 25 are in the (pretend) live window.
    obs = store.track_observations(1, 3, t_before=25 * DT, max_windows=5)
    ks = np.concatenate([np.round(store.window(1, s).clone_t[i] / DT) for s, i, _ in obs]).astype(int)
    assert ks.tolist() == [21, 22, 23, 24]
    assert len(store.track_observations(1, 3, t_before=np.inf, max_windows=1)) == 1


def test_trim_window_rejects_nothing_and_checks_shapes():
    P_all = _cov(20, np.random.default_rng(3))
    w = _window(1, 15, P_all)
    t = trim_window(w, np.arange(K) % 2 == 0)
    assert len(t.clone_t) == 6 and t.clone_covariance.shape == (36, 36)
    store = PeerHistory(PlacesOptions())
    with pytest.raises(ValueError, match="clone_covariance"):
        store.add_window(dataclasses.replace(w, clone_covariance=np.eye(6)))


@pytest.fixture(scope="module")
def fleet_history():
    """A 4 s three-agent dc-full-history run: its agents, shares and landmarks."""

    res = simulate(load_scenario("ar_table", duration_s=4.0, camera__max_features=150), 0)
    shares = []

    def tap(share, recipient):
        if recipient == res.sensors[0].agent_id:
            shares.append(share)
        return share

    fleet = CooperativeFleet("dc-full-history", res.sensors, FusionOptions(), tamper=tap)
    fleet.run()
    return res, fleet, shares


def test_public_api_feeds_the_same_store(fleet_history):
    res, fleet, shares = fleet_history
    me = fleet.agents[0]
    s0 = res.sensors[0]
    other = CooperativeAgent(s0.agent_id, s0.calibration, s0.initial, {s.agent_id: s.calibration for s in res.sensors},
                             fleet.options, variant="dc-full-history")
    stored = 0
    for share in shares:
        if share.keyframe is not None:
            other.add_history_keyframe(share.keyframe)
        stored += other.add_history_window(share.window)
    assert stored > 0
    for a in (1, 2):
        mine = np.concatenate([w.clone_t for w in me.history.windows[a].values()])
        theirs = np.concatenate([w.clone_t for w in other.history.windows[a].values()])
        assert len(theirs) == len(set(theirs.tolist()))             # non-overlapping
        assert set(mine.tolist()) <= set(theirs.tolist())            # the same clones (and more: no rate limit)
    # Keyframes: the public path stores every one; the share path one per second per agent.
    assert len(other.history.db) > len(me.history.db) >= 2 * 3
    for kf in me.history.db.keyframes():
        assert other.history.db.get(kf.agent_id, kf.frame_id) is not None
    # A variant without history ignores them.
    indp = CooperativeAgent(s0.agent_id, s0.calibration, s0.initial, {}, fleet.options, variant="dc-full-window")
    assert indp.add_history_window(shares[-1].window) == 0 and not indp.add_history_keyframe(shares[-1].keyframe)


def test_keyframe_of_another_place_is_not_matched(fleet_history):
    """A history keyframe with the right geometry but descriptors of other landmarks (and a
    random one) verifies against nothing."""
    res, fleet, shares = fleet_history
    me = fleet.agents[0]
    kfs = me.history.db.keyframes(agent_id=1)
    assert kfs
    rng = np.random.default_rng(0)
    queries = [kf for kf in me.history.db.keyframes(agent_id=2)]
    hits_before = sum(len(me.history.db.query(q.xy_n, q.descriptors, q.track_ids, agents=[1])) for q in queries)
    for kf in kfs:   # replace agent 1's history by look-alikes of nowhere
        me.history.db.remove(kf.agent_id, kf.frame_id)
        me.history.db.add(dataclasses.replace(kf, descriptors=rng.integers(0, 256, kf.descriptors.shape, np.uint8)))
    hits_after = sum(len(me.history.db.query(q.xy_n, q.descriptors, q.track_ids, agents=[1])) for q in queries)
    assert hits_before > 0 and hits_after == 0


def test_fleet_shares_every_nth_frame():
    """FusionOptions.share_every: the in-process fleet delivers one share per N frames of
    each agent (what the network does), windows still stored without gaps."""

    res = simulate(load_scenario("ar_table", duration_s=3.0, camera__max_features=60, agents__count=2), 1)
    seen = []
    fleet = CooperativeFleet("dc-full-history", res.sensors, FusionOptions(share_every=5),
                             tamper=lambda share, r: seen.append(share.seq) or share)
    fleet.run()
    n_frames = len(res.sensors[0].frames)
    assert seen and all(q % 5 == 0 for q in seen)
    assert len(seen) == sum((len(s.frames) + 4) // 5 for s in res.sensors)
    t = np.concatenate([w.clone_t for w in fleet.agents[0].history.windows[1].values()])
    dt = np.diff(np.sort(t))
    assert len(t) >= n_frames - 12 and np.all(dt < 0.15)   # every clone but the live window's, no gap
    with pytest.raises(ValueError, match="share_every"):
        FusionOptions(share_every=0)
