"""Cooperative fusion over Zenoh: `zenvio fleet --variant dc-full-window`, 3 agent processes.

ar_table, seed 0, 10 s, frames = "shared", 150 tracked features per frame (with the
default ~25 too few landmarks are shared for any two-view verification, so nothing is
fused: tests/sim/test_fusion_ar_table.py). One clean run, one with 10 % of the incoming
peer messages dropped and 200 ms (sensor time) of delay, both judged against the same
seed's indp-slam run in this process (ground truth is read only by eval, inside the fleet
report). The uplink budget (<= 100 kB/s per agent) is checked on the default 25-feature
scenario, which is what the budget is set for.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from zenvio.agent.node import Impairment
from zenvio.agent.pipeline import run_agent
from zenvio.agent.shares import ShareAssembler, new_clones_window
from zenvio.eval.metrics import ate
from zenvio.protocol import codec, messages
from zenvio.protocol.recording import read_sensors
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import read_truth, write_recording

REPO = Path(__file__).resolve().parents[2]
SEED, DURATION_S, FEATURES = 0, 10.0, 150


def _fleet(tmp: Path, rec: Path, name: str, *extra: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "zenvio.cli.fleet", "--input", str(rec), "--variant", "dc-full-window", "--fast",
           "--report", str(tmp / f"{name}.json"), "--workdir", str(tmp / name), "--fleet", f"ff{os.getpid()}{name}",
           "-q", *extra]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, timeout=120)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    return json.loads((tmp / f"{name}.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet_fusion")
    rec = tmp / "sim.mcap"
    write_recording(rec, simulate(load_scenario("ar_table", duration_s=DURATION_S, camera__max_features=FEATURES),
                                  SEED))
    clean = _fleet(tmp, rec, "clean")
    impaired = _fleet(tmp, rec, "impaired", "--drop", "0.1", "--delay-ms", "200", "--impair-seed", "3")
    truths = {int(t.agent_id): t for t in read_truth(rec)[0]}
    sensors = read_sensors(rec)
    with threadpool_limits(1):
        indp = {int(s.agent_id): ate(run_agent("indp-slam", s).estimates, truths[int(s.agent_id)])["ate_pos_m"]
                for s in sensors}
    return {"clean": clean, "impaired": impaired, "indp_slam": indp,
            "frames": {int(s.agent_id): len(s.frames) for s in sensors}}


@pytest.mark.timeout(200)
@pytest.mark.parametrize("name", ["clean", "impaired"])
def test_every_agent_fuses_the_others_shares(runs, name):
    rows = runs[name]["agents"]
    assert sorted(int(r["id"]) for r in rows) == [0, 1, 2]
    for r in rows:
        assert r["frames_done"] == runs["frames"][int(r["id"])]  # the whole source was processed
        c = r["counters"]
        assert c["common_features"] > 0 and c["ci_updates"] > 0, (r["id"], c)
        assert c["node_shares_received"] > 0
        others = {str(a) for a in range(3)} - {str(r["id"])}
        for o in others:  # summaries, keyframes and windows of both others arrived
            got = r["received"][o]
            assert got["StateSummary"] > 0 and got["Keyframe"] > 0 and got["HistoryWindow"] > 0, (r["id"], got)


@pytest.mark.timeout(200)
def test_cooperative_fleet_beats_indp_slam_and_is_consistent(runs):
    clean = runs["clean"]
    indp = float(np.mean(list(runs["indp_slam"].values())))
    avg = clean["average"]
    print(f"ATE dc-full-window over Zenoh {avg['ate_pos_m']:.4f} m, indp-slam {indp:.4f} m; "
          f"NEES {avg['nees_pos']:.2f} / {avg['nees_ori']:.2f}")
    assert avg["ate_pos_m"] < indp
    assert avg["nees_pos"] <= 3.0 and avg["nees_ori"] <= 3.0


@pytest.mark.timeout(200)
def test_drops_and_delay_are_applied_and_estimates_stay_consistent(runs):
    imp = runs["impaired"]
    for r in imp["agents"]:
        seen = sum(r["impairment"]["seen"].values())
        dropped = r["impairment"]["dropped_total"]
        assert 0.03 * seen < dropped < 0.2 * seen, r["impairment"]  # ~10 % of the peer messages
        # No share reached the filter sooner than 200 ms of sensor time after it was made.
        assert r["counters"]["node_handover_lag_min_s"] >= 0.2 - 1e-6
    avg = imp["average"]
    print(f"impaired: ATE {avg['ate_pos_m']:.4f} m, NEES {avg['nees_pos']:.2f} / {avg['nees_ori']:.2f}; "
          f"clean {runs['clean']['average']['ate_pos_m']:.4f}, indp-slam {np.mean(list(runs['indp_slam'].values())):.4f}")
    assert avg["nees_pos"] <= 3.0 and avg["nees_ori"] <= 3.0
    assert avg["ate_pos_m"] < float(np.mean(list(runs["indp_slam"].values())))  # still gains from the others


@pytest.mark.timeout(120)
def test_uplink_per_agent_within_budget_on_the_default_scenario(tmp_path):
    rec = tmp_path / "sim25.mcap"
    write_recording(rec, simulate(load_scenario("ar_table", duration_s=5.0), SEED))
    rep = _fleet(tmp_path, rec, "default")
    for r in rep["agents"]:
        bw = r["bandwidth"]
        assert {"StateSummary", "Keyframe", "HistoryWindow"} <= set(bw["by_type"])
        assert 0 < bw["sent_Bps"] <= 100e3, bw


# ---------------------------------------------------------------- share assembly (no processes)


def _share_parts(seq: int, clone_t, rng, slam: int = 1):
    """A sliding window as an agent would share it: (summary, full window, keyframe)."""

    K = len(clone_t)
    n = 15 + 6 * K + 3 * slam
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + np.eye(n) * 1e-3
    q = np.tile([0.0, 0.0, 0.0, 1.0], (K, 1))
    p = rng.normal(size=(K, 3))
    ids, oc = [], []
    for k in range(K):
        tr = np.arange(int(clone_t[k] * 10), int(clone_t[k] * 10) + 4)  # tracks seen at clone k
        ids.append(tr); oc.append(np.full(4, k))
    ids, oc = np.concatenate(ids).astype(np.int64), np.concatenate(oc).astype(np.int64)
    uv = rng.normal(size=(len(ids), 2))
    slam_ids = np.arange(100, 100 + slam, dtype=np.int64)
    slam_p = rng.normal(size=(slam, 3))
    t = float(clone_t[-1])
    summary = messages.StateSummary("1", seq, t, np.r_[0, 0, 0, 1.0, np.zeros(12)], np.asarray(clone_t, float), q, p,
                                 slam_ids, slam_p, P)
    window = messages.HistoryWindow("1", seq, float(clone_t[0]), t, np.asarray(clone_t, float), q, p,
                                 P[15:15 + 6 * K, 15:15 + 6 * K], slam_ids, slam_p, oc, ids, uv,
                                 np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    kf = messages.Keyframe("1", seq, t, q[-1], p[-1], np.eye(6), ids[:4], uv[:4], np.zeros((4, 32), np.uint8))
    return summary, window, kf


def _wire(msg):
    return codec.decode(codec.kind_of(msg), codec.encode(msg))


def _obs_set(w):
    return {(round(float(w.clone_t[c]), 6), int(i)) for c, i in zip(w.obs_clone, w.obs_track_ids)}


def test_new_clone_windows_rebuild_the_shared_sliding_window():
    rng = np.random.default_rng(0)
    asm = ShareAssembler("0")
    last = None
    times = np.round(np.arange(0, 2.0, 0.1), 6)
    for seq in (4, 7, 10, 13):
        clone_t = times[max(0, seq - 10):seq + 1]  # an 11-clone sliding window
        summary, window, kf = _share_parts(seq, clone_t, rng)
        part = new_clones_window(window, last, seq)
        assert part.clone_t.min() > (last if last is not None else -1)  # non-overlapping on the wire
        last = float(part.clone_t[-1])
        for msg in (part, kf, summary):
            getattr(asm, {"HistoryWindow": "on_window", "Keyframe": "on_keyframe", "StateSummary": "on_state"}[
                type(msg).__name__])(_wire(msg))
        (share,) = asm.take_due(float(clone_t[-1]) + 0.1, 0.0)
        assert share.seq == seq and share.keyframe is not None and share.keyframe.frame_id == seq
        np.testing.assert_array_equal(share.window.clone_t, _wire(window).clone_t)
        assert _obs_set(share.window) == _obs_set(window)  # every observation of every clone
        np.testing.assert_allclose(share.window.clone_covariance, window.clone_covariance, rtol=1e-5, atol=1e-6)
    assert asm.stats_report()["share_clones_without_observations"] == 0


def test_incomplete_shares_follow_the_documented_policy():
    rng = np.random.default_rng(1)
    asm = ShareAssembler("0")
    times = np.round(np.arange(0, 2.0, 0.1), 6)
    s1, w1, k1 = _share_parts(3, times[:4], rng)
    s2, w2, k2 = _share_parts(6, times[:7], rng)
    s3, w3, k3 = _share_parts(9, times[:10], rng)
    # seq 3 complete; seq 6: summary lost (keyframe must ride along later); seq 9: window
    # and keyframe lost.
    asm.on_window(_wire(new_clones_window(w1, None, 3))); asm.on_keyframe(_wire(k1)); asm.on_state(_wire(s1))
    asm.on_window(_wire(new_clones_window(w2, 0.3, 6))); asm.on_keyframe(_wire(k2))
    asm.on_state(_wire(s3))
    # A share (seq 3 made at 0.3 s, seq 9 at 0.9 s) reaches the filter at the first frame
    # at or after its time plus the 0.2 s delay, never sooner.
    assert asm.take_due(0.4, 0.2) == []
    assert [s.seq for s in asm.take_due(0.5, 0.2)] == [3]
    assert asm.take_due(1.0, 0.2) == []
    (late,) = asm.take_due(1.1, 0.2)
    assert late.seq == 9
    assert late.keyframe is not None and late.keyframe.frame_id == 6  # the orphan rode along
    got = {round(float(t), 6) for t in late.window.clone_t[np.unique(late.window.obs_clone)]}
    assert got == {round(float(t), 6) for t in times[:7]}  # clones 7-9: their window was lost
    st = asm.stats_report()
    assert st["share_clones_without_observations"] == 3 and st["orphan_keyframes_attached"] == 1
    asm.on_state(_wire(s2))  # the "lost" summary arriving after a newer one: dropped
    assert asm.take_due(5.0, 0.0) == [] and asm.stats_report()["stale_summaries"] == 1


def test_impairment_drops_are_seeded_and_near_the_rate():
    def draws(seed):
        imp = Impairment(0.1, seed, "2")
        return [imp.drops(s, k) for s in ("0", "1") for k in Impairment.KINDS for _ in range(400)]

    a, b = draws(5), draws(5)
    assert a == b and draws(6) != a
    assert 0.07 < np.mean(a) < 0.13
    assert not Impairment(0.5, 0, "0").drops("1", "AgentInfo")  # control messages are never dropped
