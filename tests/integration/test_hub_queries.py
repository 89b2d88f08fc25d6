"""The hub's history queryable over Zenoh (in-process hub, a client session on loopback):
by agent, time range, ids, kind, HistoryRequest, by descriptor; and the MergeResult it
publishes from stored history."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from tests.unit.test_hub_service_consolidate import R_CtoI, _sim_histories, make_agent, p_CinI, room_landmarks
from zenvio.hub.service.history_queries import query_hub
from zenvio.hub.service.node import HubNode
from zenvio.hub.service.options import HubOptions
from zenvio.hub.service.store import expand_id_runs
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sensors import Calibration, CameraModel, ImuNoise


def _hub_and_client(tmp_path, fleet: str):
    """An in-process hub (consolidating only when asked) and a client session subscribed to
    its merges -> (options, hub, client, subscriber, merges heard)."""
    port = free_tcp_port()
    # the hub runs inside this test process: its memory budget must not count what other
    # tests left in the process (the enforcement would evict the index this test queries)
    opts = HubOptions(fleet=fleet, data_dir=str(tmp_path / "hub"), consolidation_period_s=3600.0,
                      consolidation_windows=0, memory_budget_mb=8192.0)
    hub = HubNode(opts, ZenohOptions(listen=[loopback_endpoint(port)]))
    hub.start()
    client = zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)])))
    merges = []
    sub = client.declare_subscriber(keys.hub_key(fleet, "merge"),
                                    lambda s: merges.append(codec.decode("MergeResult", s.payload.to_bytes())))
    return opts, hub, client, sub, merges


@pytest.mark.timeout(60)
def test_history_queries_and_merge_from_stored_history(tmp_path):
    rng = np.random.default_rng(3)
    L, D = room_landmarks(rng)
    yaw, p = -0.9, np.array([0.5, 1.5, -0.2])
    w0, k0 = make_agent("0", L, D, rng, duration=10.0)
    w1, k1 = make_agent("1", L, D, rng, yaw, p, phase=1.5, duration=10.0, track_offset=10_000)
    held_out = k1[7]  # never stored: the descriptor query
    fleet = f"hq{threading.get_ident() % 100000}"
    opts, hub, client, sub, merges = _hub_and_client(tmp_path, fleet)
    try:
        cam = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)
        calib = Calibration(cam, R_CtoI, p_CinI, ImuNoise(1e-3, 1e-4, 1e-2, 1e-3))
        for aid in ("0", "1"):
            info = messages.AgentInfo(aid, "agent", "test", [], calib)
            hub.ingest.ingest(keys.agent_key(fleet, aid, "info"), codec.encode(info))
        for w in w0 + w1:
            assert hub.ingest.store_window(w, codec.encode(w), source="live")
        for kf in k0 + [k for k in k1 if k is not held_out]:
            assert hub.ingest.store_keyframe(kf, codec.encode(kf))
        assert not hub.ingest.store_window(w0[0], codec.encode(w0[0]), source="live"), "re-delivery stored twice"
        clash = messages.HistoryWindow(**{**w0[2].__dict__, "t_start": 100.0, "t_end": 101.0})
        assert not hub.ingest.store_window(clash, codec.encode(clash), source="live")
        assert hub.ingest.conflicts == {"0": 1}
        # an agent whose wire id is not an integer gets a durable store number
        named = messages.HistoryWindow(**{**w0[0].__dict__, "agent_id": "phone-a"})
        assert hub.ingest.store_window(named, codec.encode(named), source="live")
        time.sleep(0.5)  # the client's subscription reaches the hub

        rows = query_hub(client, fleet, kind="window", agent="0")
        assert [a["record_id"] for a, _ in rows] == [w.window_id for w in w0]
        assert all(isinstance(m, messages.HistoryWindow) and m.agent_id == "0" for _, m in rows)
        assert np.allclose(rows[3][1].clone_p_IinG, w0[3].clone_p_IinG)
        # time range: windows overlapping [3.05, 5.05] s
        rows = query_hub(client, fleet, kind="window", agent="1", t_range=(3.05, 5.05))
        want = [w.window_id for w in w1 if w.t_end >= 3.05 and w.t_start <= 5.05]
        assert [a["record_id"] for a, _ in rows] == want and 2 <= len(want) < len(w1)
        # by ids, keyframes, both agents
        rows = query_hub(client, fleet, kind="keyframe", ids=[0, 5, 10])
        assert sorted((a["agent_id"], a["record_id"]) for a, _ in rows) == [
            ("0", 0), ("0", 5), ("0", 10), ("1", 0), ("1", 5), ("1", 10)]
        assert query_hub(client, fleet, kind="window", agent="0", limit=2)[1][0]["record_id"] == 1
        # the agents' own request type works against the hub too
        replies = client.get(keys.hub_key(fleet, "history"),
                             payload=codec.encode(messages.HistoryRequest("c", 1, 0.0, 2.0, "0")),
                             encoding=encoding_for("HistoryRequest"), consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=5.0)
        got = sorted(codec.decode("HistoryWindow", r.ok.payload.to_bytes()).window_id for r in replies)
        assert got == [w.window_id for w in w0 if w.t_end >= 0.0 and w.t_start <= 2.0]
        # by descriptor: the held-out keyframe of agent 1 finds stored keyframes, with
        # correct feature pairs (track ids: landmark index, +10000 for agent 1)
        rows = query_hub(client, fleet, keyframe=held_out, exclude="1")
        assert rows and all(a["agent_id"] == "0" for a, _ in rows)
        pairs = np.array(rows[0][0]["pairs"])
        assert len(pairs) >= 15 and np.mean(pairs[:, 0] - 10_000 == pairs[:, 1]) > 0.95
        assert isinstance(rows[0][1], messages.Keyframe) and rows[0][1].agent_id == "0"
        with pytest.raises(ValueError, match="kind"):
            query_hub(client, fleet, kind="bogus")
        rows = query_hub(client, fleet, kind="window", agent="phone-a")
        assert [(a["agent_id"], m.agent_id) for a, m in rows] == [("phone-a", "phone-a")]
        status = query_hub(client, fleet, kind="status")[0][0]
        assert expand_id_runs(status["window_id_runs"]["0"]) == [w.window_id for w in w0]
        assert status["stored"]["keyframe"]["1"] == len(k1) - 1

        # consolidation from the stored history: the 4-dof transform of agent 1
        msg = hub.merges.consolidate_once()
        deadline = time.monotonic() + 5
        while not merges and time.monotonic() < deadline:
            time.sleep(0.02)
        assert merges and merges[-1].seq == msg.seq == 1
        tr = {t.agent_id: t for t in merges[-1].transforms}
        assert merges[-1].root_agent == "0" and set(tr) == {"0", "1"}
        est_yaw = Rotation.from_quat(tr["1"].q_AtoRoot).as_euler("zyx")[0]
        assert abs(np.angle(np.exp(1j * (est_yaw - yaw)))) < 0.02
        assert np.linalg.norm(tr["1"].p_AinRoot - p) < 0.1
    finally:
        sub.undeclare()
        client.close()
        hub.close()
    # the merge counter is durable: a new hub on the same data continues it
    last_seq = hub.merges.seq  # 1, or 2 when the stop's last consolidation ran (a refinement was due)
    again = HubNode(opts, ZenohOptions(listen=[loopback_endpoint(free_tcp_port())]))
    try:
        assert last_seq >= 1 and again.merges.seq == last_seq
        assert again.store.ids("window", 1) == {w.window_id for w in w1}
        num = again.agent_num("phone-a")
        assert num >= 1_000_000 and again.store.ids("window", num) == {0}
    finally:
        again.store.close()


@pytest.mark.timeout(120)
def test_the_merged_map_is_served_by_agent_time_and_region(tmp_path):
    """Stored history with IMU (two simulated agents in own frames): a consolidation publishes
    the 4-dof merge, then the CM-refined one with session anchors, and the refinement's
    merged map answers ?kind=map queries (filters by agent, time range, region)."""
    agents, _ = _sim_histories(1, drift_m=0.03)
    fleet = f"hm{threading.get_ident() % 100000}"
    _, hub, client, sub, merges = _hub_and_client(tmp_path, fleet)
    try:
        for h in agents:
            info = messages.AgentInfo(h.agent_id, "agent", "test", [], h.calibration)
            hub.ingest.ingest(keys.agent_key(fleet, h.agent_id, "info"), codec.encode(info))
            for w in h.windows:
                assert hub.ingest.store_window(w, codec.encode(w), source="live")
            for kf in h.keyframes:
                assert hub.ingest.store_keyframe(kf, codec.encode(kf))
        time.sleep(0.5)  # the client's subscription reaches the hub
        assert query_hub(client, fleet, kind="map") == []  # nothing refined yet: no answer
        msg = hub.merges.consolidate_once()
        deadline = time.monotonic() + 5
        while len(merges) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [m.iterations > 0 for m in merges] == [False, True] and merges[-1].seq == msg.seq
        # the CM refinement followed (in the hub's solve process): its merged map is served
        assert hub.merges.last["level"] == "cm", hub.merges.last["refine"]
        assert merges[-1].iterations > 0 and {a.agent_id for a in merges[-1].anchors} == {"0", "1"}
        rows = query_hub(client, fleet, kind="map")
        maps = {m["agent"]: m for m, _ in rows}
        assert set(maps) == {"0", "1"} and all(m["root"] == "0" and m["seq"] == msg.seq for m in maps.values())
        t1 = np.array(maps["1"]["t"])
        assert len(t1) > 10 and np.all(np.diff(t1) > 0)
        # by agent and time range; by region (a box in the root frame) with landmarks
        (m1, _), = query_hub(client, fleet, kind="map", agent="1", t_range=(4.0, 6.0))
        assert m1["t"] and all(4.0 <= t <= 6.0 for t in m1["t"]) and len(m1["t"]) < len(t1)
        pos = np.array(maps["0"]["p_IinRoot"])
        lo, hi = pos.min(axis=0) - 0.01, np.median(pos, axis=0)
        (m0, _), = query_hub(client, fleet, kind="map", agent="0", region=(*lo, *hi), landmarks=True)
        inside = np.array(m0["p_IinRoot"])
        assert 0 < len(inside) < len(pos) and np.all((inside >= lo) & (inside <= hi))
        (mall, _), = query_hub(client, fleet, kind="map", agent="0", landmarks=True)
        lm_all = np.array(mall["landmarks"])
        lo, hi = lm_all.min(axis=0) - 0.01, np.median(lm_all, axis=0)
        (mlm, _), = query_hub(client, fleet, kind="map", agent="0", region=(*lo, *hi), landmarks=True)
        lm = np.array(mlm["landmarks"])
        assert 0 < len(lm) < len(lm_all) and np.all((lm >= lo) & (lm <= hi))
        with pytest.raises(ValueError, match="region"):
            query_hub(client, fleet, kind="map", region=(1, 2, 3))
        assert (tmp_path / "hub" / "merged_map" / "agent_1.tum").is_file()
    finally:
        sub.undeclare()
        client.close()
        hub.close()
