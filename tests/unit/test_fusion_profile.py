"""Issue #27: the cooperative agent's per-frame stage profile, the batched history features
(the same trajectories as one feature at a time), the places' pose-free verification and the
single-threaded BLAS of the commands that run estimators in process."""
from __future__ import annotations

import time
from functools import lru_cache

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from zenvio.agent.fusion import cooperative
from zenvio.agent.fusion.cooperative import PROFILE_STAGES
from zenvio.agent.fusion.inprocess import CooperativeFleet
from zenvio.agent.fusion.options import FusionOptions
from zenvio.cli import run as run_cli
from zenvio.places.verify import verify_two_view
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate


@lru_cache(maxsize=None)
def _sensors(duration: float = 8.0, corners: int = 60):
    return simulate(load_scenario("ar_session", duration_s=duration, camera__max_features=corners), 0)


def _blas_threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_stage_profile_accounts_for_the_frame_time_and_sees_injected_work():
    """Each stage timed on its own, so their sum per frame is at most the frame time and,
    over the run, close to it (measured here by a timer around process_frame, outside the
    agent); 3 ms of sleep injected into one agent's keyframe queries land in its
    ``association`` stage on exactly the frames that queried."""
    res = _sensors()
    fleet = CooperativeFleet("dc-full-history", res.sensors)
    agent = fleet.agents[0]
    outer, queried = [], []
    query, process = agent.db.query, agent.process_frame

    def slow_query(*a, **k):
        queried[-1] = True
        time.sleep(0.003)
        return query(*a, **k)

    def timed_process(imu, frame):
        queried.append(False)
        t0 = time.perf_counter()
        out = process(imu, frame)
        outer.append(time.perf_counter() - t0)
        return out

    agent.db.query, agent.process_frame = slow_query, timed_process
    runs = fleet.run()
    run = runs[0]
    assert set(run.frame_profile_s) == set(PROFILE_STAGES)
    stages = np.stack([run.frame_profile_s[k] for k in PROFILE_STAGES])   # (stages, frames)
    outer = np.asarray(outer)
    assert stages.shape[1] == len(outer) == len(run.frame_time_s)
    assert np.all(stages >= 0.0)
    per_frame = stages.sum(axis=0)
    assert np.all(per_frame <= outer + 1e-6)
    assert per_frame.sum() >= 0.9 * outer.sum()
    assoc = run.frame_profile_s["association"]
    q = np.asarray(queried)
    assert q.sum() >= 10
    assert np.all(assoc[q] >= 0.003) and np.all(assoc[~q] < 0.003)
    # the work a cooperative frame does shows where it is done
    for k in ("propagation", "own_update", "common_triangulation", "common_rows", "ci_update", "bookkeeping"):
        assert run.frame_profile_s[k].sum() > 0.0, k
    # the run report carries it per agent (new keys beside frame_time_ms)
    truth = {t.agent_id: t for t in res.truth}
    sr = run_cli.SeedRun(0, runs, [truth[s.agent_id] for s in res.sensors], res.sensors)
    report = run_cli.report_for("dc-full-history", [sr])
    row = report["agents"][1]
    fp = row["frame_profile"]
    assert set(fp["stages_ms"]) == set(PROFILE_STAGES)
    assert 0.9 <= fp["attributed"] <= 1.0 + 1e-9
    assert fp["frame_mean_ms"] == pytest.approx(row["frame_time_ms"]["mean"], rel=1e-9)
    assert set(fp["outside_frame_ms"]) == {"receive", "share"}


def test_batched_history_features_give_the_trajectories_of_one_at_a_time():
    """dc-full-history's common features triangulated and linearized in one batch per frame,
    with the component cap binding (history_max_components 2), against one at a time."""
    res = _sensors()
    opts = FusionOptions(history_max_components=2, history_min_age_s=1.0)
    out = {}
    for batch in (True, False):
        fleet = CooperativeFleet("dc-full-history", res.sensors, opts)
        for a in fleet.agents:
            a.batch_history_features = batch
        out[batch] = fleet.run()
    capped = sum(r.counters.get("history_component_cap", 0) for r in out[True])
    redone = sum(r.counters.get("history_cap_redone", 0) for r in out[True])
    assert capped > 0 and redone > 0 and sum(r.counters.get("history_features", 0) for r in out[True]) > 0
    for a, b in zip(out[True], out[False]):
        for x, y in zip((a.estimates.t, a.estimates.q_ItoG, a.estimates.p_IinG, a.estimates.covariance),
                        (b.estimates.t, b.estimates.q_ItoG, b.estimates.p_IinG, b.estimates.covariance)):
            np.testing.assert_array_equal(x, y)
        same = {k: v for k, v in a.counters.items() if k != "history_cap_redone"}
        assert same == {k: v for k, v in b.counters.items() if k != "history_cap_redone"}


def test_verification_without_the_relative_pose_keeps_the_inliers():
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-1, 1, 60), rng.uniform(-1, 1, 60), rng.uniform(3, 6, 60)])
    R = np.array([[np.cos(0.1), 0, np.sin(0.1)], [0, 1, 0], [-np.sin(0.1), 0, np.cos(0.1)]])
    Q = P @ R.T + np.array([0.3, 0.0, 0.05])
    xq, xk = P[:, :2] / P[:, 2:], Q[:, :2] / Q[:, 2:]
    xk[:8] += 0.05   # outliers
    full = verify_two_view(xq, xk)
    bare = verify_two_view(xq, xk, relative_pose=False)
    np.testing.assert_array_equal(full.inliers, bare.inliers)
    assert full.R_QtoK is not None and bare.R_QtoK is None and bare.p_QinK_unit is None


def test_blas_threads_from_flag_and_environment(monkeypatch):
    monkeypatch.delenv(run_cli.BLAS_THREADS_ENV, raising=False)
    assert run_cli.blas_threads() == 1
    assert run_cli.blas_threads(3) == 3
    monkeypatch.setenv(run_cli.BLAS_THREADS_ENV, "0")
    assert run_cli.blas_threads() == 0 and run_cli.blas_threads(2) == 2
    monkeypatch.setenv(run_cli.BLAS_THREADS_ENV, "many")
    with pytest.raises(ValueError, match="ZENVIO_BLAS_THREADS"):
        run_cli.blas_threads()
    with pytest.raises(ValueError):
        run_cli.blas_threads(-1)


def test_zenvio_run_holds_blas_to_one_thread_unless_asked(monkeypatch):
    """`zenvio run` runs its estimators with single-threaded BLAS (as every agent process of
    `zenvio fleet`); --blas-threads 0 leaves BLAS as it started."""
    if not _blas_threads():
        pytest.skip("no BLAS library seen by threadpoolctl")
    seen = []

    class Stop(Exception):
        pass

    def fake_runs(*a, **k):
        seen.append(_blas_threads())
        raise Stop

    monkeypatch.delenv(run_cli.BLAS_THREADS_ENV, raising=False)
    monkeypatch.setattr(run_cli, "simulated_seed_runs", fake_runs)
    from zenvio.cli.main import build_parser
    with threadpool_limits(limits=2, user_api="blas"):   # (as without OMP_NUM_THREADS=1 on 2 cores)
        start = _blas_threads()
        if start == [1] * len(start):
            pytest.skip("BLAS cannot run 2 threads here")
        for argv, want in ((["run", "--report", "x.json"], [1] * len(start)),
                           (["run", "--report", "x.json", "--blas-threads", "0"], start)):
            args = build_parser("run").parse_args(argv)
            with pytest.raises(Stop):
                args.func(args)
            assert seen[-1] == want
            assert _blas_threads() == start   # restored after the command
    args = build_parser("demo").parse_args(["demo", "--blas-threads", "2"])
    assert args.blas_threads == 2


def test_fusion_budget_defers_and_drops_queries_and_an_ample_one_changes_nothing():
    """FusionOptions.budget_ms: with room for every query each is done in its own frame (the
    trajectories without a budget); with a budget of 10 us the credit grows too slowly for
    more than a few queries (the first ones, whose cost is not known yet), the others wait in
    the bounded queue and are dropped, and that is counted in the run report."""
    res = _sensors(5.0)
    runs = {}
    for budget in (0.0, 1e6, 0.01):
        opts = FusionOptions(budget_ms=budget, history_min_age_s=1.0)
        runs[budget] = CooperativeFleet("dc-full-history", res.sensors, opts).run()
    for a, b in zip(runs[0.0], runs[1e6]):
        np.testing.assert_array_equal(a.estimates.p_IinG, b.estimates.p_IinG)
        np.testing.assert_array_equal(a.estimates.covariance, b.estimates.covariance)
        assert b.counters.get("budget_run_late", 0) == 0 and b.counters.get("budget_dropped", 0) == 0
        assert b.counters["budget_run"] == b.counters["budget_queued"] > 0
    for r in runs[0.01]:
        c = r.counters
        assert 1 <= c["budget_run"] < c["budget_queued"] / 4
        assert c["budget_deferred_frames"] > 0 and c["budget_dropped"] > 0
        assert c["budget_queued"] - c["budget_run"] - c["budget_dropped"] <= FusionOptions().budget_queue
    truth = {t.agent_id: t for t in res.truth}
    sr = run_cli.SeedRun(0, runs[0.01], [truth[s.agent_id] for s in res.sensors], res.sensors)
    report = run_cli.report_for("dc-full-history", [sr])
    assert report["agents"][0]["fusion_budget"]["dropped"] > 0
    assert np.isfinite(report["average"]["nees_pos"])


def test_deferred_queries_run_oldest_first_as_the_budget_allows(monkeypatch):
    res = _sensors(5.0)
    agent = CooperativeFleet("dc-cmsckf", res.sensors, FusionOptions(budget_ms=1.0, budget_queue=3)).agents[0]
    done, now = [], [0.0]

    class Clock:   # the agent's clock: each query takes 0.7 ms, whatever the machine's load
        @staticmethod
        def perf_counter():
            return now[0]

    def live(t, ids, xy, desc):
        done.append(t)
        now[0] += 0.0007

    monkeypatch.setattr(cooperative, "time", Clock)

    agent._associate_live = live
    agent._task_cost["live"] = 0.0006   # one query (>= 0.7 ms) per frame fits in 1 ms, not two
    z = np.zeros(0)
    for seq, t in enumerate((1.0, 2.0, 3.0, 4.0)):
        agent.seq = seq
        agent._defer_queries(t, z, z, z)
    assert agent.counters["budget_dropped"] == 1   # the oldest (t = 1) made room for t = 4
    for seq in (4, 5, 6):
        agent.seq = seq
        agent._run_deferred()
    assert done == [2.0, 3.0, 4.0]
    assert agent.counters["budget_run_late"] == 3 and agent.counters["budget_deferred_frames"] == 2 + 1


def test_demo_tables_show_frame_time_median_and_p95():
    from zenvio.cli.demo import fleet_table, summary_table
    row = {"id": 0, "path_length_m": 10.0, "ate_pos_m": 0.01, "ate_rot_deg": 0.1, "nees_pos": 2.0, "nees_ori": 2.0,
           "realtime_factor": 5.0, "frame_time_ms": {"median": 12.34, "p95": 56.78}, "frames_done": 301,
           "bandwidth": {"sent_Bps": 1000.0}}
    text = summary_table({"dc-full-history": {"agents": [row], "average": row}})
    assert "ms med" in text and "12.3" in text and "56.8" in text
    lines = fleet_table({"agents": [row], "hub": {}}).splitlines()
    assert "ms p95" in lines[0] and "12.3" in lines[2] and lines[2].split()[-1] == "301"
