"""Merge driver: separate components, degenerate common geometry, sparse vs exact,
the problem-file CLI path."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bench.merge_synth import make_problem
from zenvio.hub.batch import cli as merge_cli
from zenvio.hub.batch.fresh_process import solve_in_fresh_process
from zenvio.hub.batch.merge import MergeOptions, component_constraints, prepare, run_solves
from zenvio.hub.batch.problem_files import load_problem, save_problem
from zenvio.hub.solver.bls import GaussNewtonOptions
from zenvio.hub.solver.cm import solve_cm
from zenvio.hub.solver.problem import positions_in_root
from zenvio.lifecycle import command_parser, global_flags_first


@pytest.fixture(scope="module")
def problem():
    return make_problem(3, n_agents=3, n_kf=16, n_landmarks=300)


def test_agent_without_common_features_is_a_separate_component(problem):
    maps, common, _, _ = problem
    keep = (common.agent_a != 2) & (common.agent_b != 2)
    prep = prepare(maps, common.subset(keep), MergeOptions())
    rep = prep.init.report
    assert rep["separate_agents"] == [2]
    assert sorted(map(sorted, rep["components"])) == [[0, 1], [2]]
    rows = run_solves(prep, ["exact"], ("cm",), fresh_process=False)
    assert len(rows) == 1 and rows[0]["agents"] == [0, 1] and rows[0]["converged"]


def test_degenerate_common_geometry_is_reported(problem):
    maps, common, _, _ = problem
    # agents 0-1 share a single feature: too few points for a 4-dof alignment
    sel01 = np.flatnonzero((common.agent_a == 0) & (common.agent_b == 1))[:1]
    others = np.flatnonzero(~((common.agent_a == 0) & (common.agent_b == 1)) & (common.agent_b != 2)
                            & (common.agent_a != 2))
    c = common.subset(np.r_[sel01, others])
    prep = prepare(maps, c, MergeOptions())
    rep = prep.init.report
    assert {"agents": [0, 1], "matches": 1, "reason": "too_few_points"} in rep["degenerate_pairs"]
    assert rep["separate_agents"] == [0, 1, 2]


def test_sparse_cm_is_close_to_exact_and_problem_roundtrip(problem, tmp_path):
    maps, common, _, _ = problem
    prep = prepare(maps, common, MergeOptions())
    rows = run_solves(prep, ["exact", 4.0, "init"], ("cm",), fresh_process=False)
    by = {r["grid"]: r for r in rows}
    assert by["exact"]["rmsd_vs_exact_m"] == 0.0
    assert by[4.0]["constraint_dim"] < by["exact"]["constraint_dim"]
    # sparse CM lies between the initialization and the exact solution
    assert by[4.0]["rmsd_vs_exact_m"] < by["init"]["rmsd_vs_exact_m"]
    assert by[4.0]["rmsd_vs_exact_m"] < 0.05
    save_problem(tmp_path, maps, common)
    m2, c2 = load_problem(tmp_path)
    assert len(m2) == len(maps) and len(c2) == len(common)
    with pytest.raises(ValueError, match="MCAP"):
        load_problem(tmp_path / "run.mcap")
    with pytest.raises(FileNotFoundError):
        load_problem(tmp_path / "nothing")


def test_merge_cli_writes_report(problem, tmp_path):
    maps, common, _, _ = problem
    save_problem(tmp_path / "p", maps, common)
    parser, sub = command_parser()  # -q/--quiet is the top-level flag, accepted after the subcommand
    merge_cli.register(sub)
    out = tmp_path / "r.json"
    args = parser.parse_args(global_flags_first(["merge", str(tmp_path / "p"), "--grid", "4", "--vs-exact", "--bls",
                                                 "--in-process", "--quiet", "--report", str(out)]))
    assert args.func(args) == 0
    rep = json.loads(out.read_text())
    methods = {(s["method"], s["grid"]) for s in rep["solves"]}
    assert methods == {("cm", "exact"), ("bls", "exact"), ("cm", 4.0), ("bls", 4.0)}
    for s in rep["solves"]:
        for key in ("constraint_dim", "common_features", "iterations", "time_per_iter_s", "blocks_s",
                    "peak_rss_bytes", "rmsd_vs_exact_m", "rmsd_vs_truth_m"):
            assert key in s
        assert set(s["blocks_s"]) >= {"G", "K", "KtK", "T11"}
    bls4 = [s for s in rep["solves"] if s["method"] == "bls" and s["grid"] == 4.0][0]
    assert bls4["rmsd_vs_exact_m"] < 0.05
    missing = parser.parse_args(["--quiet", "merge", str(tmp_path / "none.mcap"), "--report", str(out)])
    with pytest.raises(FileNotFoundError, match="none.mcap"):
        missing.func(missing)
    with pytest.raises(ValueError, match="--grid"):
        bad = parser.parse_args(["merge", str(tmp_path / "p"), "--grid", "-2", "--report", str(out)])
        bad.func(bad)


def test_merge_cli_solves_each_component_once(tmp_path):
    """Two components ({0, 3} and {1, 2}, the pairs this ring overlaps most, with no common
    feature between them): one row per component, method and grid (the CLI once solved every
    component for each component)."""
    maps, common, _, _ = make_problem(3, n_agents=4, n_kf=16, n_landmarks=300)
    apart = np.isin(common.agent_a, [0, 3]) != np.isin(common.agent_b, [0, 3])
    save_problem(tmp_path / "p", maps, common.subset(~apart))
    parser, sub = command_parser()
    merge_cli.register(sub)
    out = tmp_path / "r.json"
    args = parser.parse_args(["-q", "merge", str(tmp_path / "p"), "--grid", "exact", "--in-process",
                              "--report", str(out)])
    assert args.func(args) == 0
    rep = json.loads(out.read_text())
    assert sorted(map(sorted, rep["initialization"]["components"])) == [[0, 3], [1, 2]]
    keys = [(s["component"], s["method"], s["grid"]) for s in rep["solves"]]
    assert sorted(keys) == sorted(set(keys)) and {k[0] for k in keys} == {0, 1} and len(keys) == 2


@pytest.mark.parametrize("factor", ["schur", "sparse"])
def test_fresh_process_cm_reuses_the_spilled_single_map_factors(problem, factor):
    """The solve process reads the single-map factors back from files (§V-C4 reuse) and
    reaches the in-process solve's result; the caller's factors stay in memory."""
    maps, common, _, _ = problem
    opts = MergeOptions(gn=GaussNewtonOptions(factor=factor))
    prep = prepare(maps, common, opts)
    ci = max(range(len(prep.init.components)), key=lambda i: len(prep.init.components[i]))
    comp = prep.init.components[ci]
    cmaps, kept, tau, _ = component_constraints(prep, ci, "exact", opts)
    G0 = [prep.factors[a] for a in comp]
    fresh = solve_in_fresh_process(cmaps, kept, tau, "cm", opts.gn, False, G0=G0)
    inproc = run_solves(prep, ["exact"], ("cm",), opts, fresh_process=False)[0]
    assert fresh["converged"] and fresh["iterations"] == inproc["iterations"]
    assert fresh["factors_reused"] == len(comp)
    om, ot, _, _ = solve_cm(cmaps, kept, tau, G0, opts.gn, keep_factors=False)
    np.testing.assert_allclose(fresh["positions"], positions_in_root(om, ot), atol=1e-9)
    assert all(getattr(g, "_spill", None) is None for g in G0)  # still usable in memory
    assert np.isfinite(np.asarray(G0[0].solve(np.ones(G0[0].n)))).all()


@pytest.mark.parametrize("grid", ["init", "exact", "4"])
def test_merge_out_folder_holds_the_merged_map(tmp_path, grid):
    """`zenvio merge --out DIR` (no --report needed): one TUM per agent in its component's
    root frame, a PLY of the landmarks, merge.json with transforms, a plot; nothing else
    ending in .tum or .txt. The trajectories are the true ones to within the merge's error,
    with no fitting (agent 0 is the root, its frame the truth's root frame)."""
    from bench.merge_synth import truth_tau
    from zenvio.hub.solver.map_files import read_ply
    from zenvio.trajectory_files import read_tum

    maps, common, truth, true_maps = make_problem(3, n_agents=3, n_kf=16, n_landmarks=300)
    save_problem(tmp_path / "p", maps, common)
    parser, sub = command_parser()
    merge_cli.register(sub)
    out = tmp_path / "out"
    args = parser.parse_args(["-q", "merge", str(tmp_path / "p"), "--grid", grid, "--in-process", "--out", str(out)])
    assert args.func(args) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["agent_0.tum", "agent_1.tum", "agent_2.tum", "landmarks_0.ply", "merge.json", "merged_map.png"]
    doc = json.loads((out / "merge.json").read_text())
    (comp,) = doc["components"]
    assert comp["agents"][0] == 0 and sorted(comp["agents"]) == [0, 1, 2] and comp["grid"] == (
        grid if grid in ("init", "exact") else 4.0)
    yaw, t, _ = truth_tau(truth)
    errs = []
    for a in range(3):
        tt, p, q = read_tum(out / f"agent_{a}.tum")
        m = true_maps[a]
        np.testing.assert_allclose(tt, m.t_kf, atol=1e-9)
        c, s = np.cos(yaw[a]), np.sin(yaw[a])
        p_true = m.p_IinG @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T + t[a]
        errs.append(np.sqrt(np.mean(np.sum((p - p_true) ** 2, axis=1))))
        tr = next(x for x in comp["transforms"] if x["agent"] == a)
        assert abs(np.angle(np.exp(1j * (tr["yaw_rad"] - yaw[a])))) < np.deg2rad(1.0)
        if a != 0 and grid != "init":  # the CM solve's covariance of the transform (App. C)
            cov = np.array(tr["covariance_yaw_t"])
            assert cov.shape == (4, 4) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert max(errs) < (0.25 if grid == "init" else 0.1), errs
    pts, agent = read_ply(out / "landmarks_0.ply")
    assert len(pts) == comp["landmarks"] > 100 and set(agent) == {0, 1, 2}
    # duplicates a solve's constraints made one are written once: fewer points than features
    n_feat = sum(m.n_feat for m in maps)
    assert (len(pts) == n_feat) if grid == "init" else (len(pts) < n_feat)


def test_merge_refuses_without_an_output(tmp_path):
    parser, sub = command_parser()
    merge_cli.register(sub)
    args = parser.parse_args(["merge", str(tmp_path / "p")])
    with pytest.raises(ValueError, match="--report FILE.json, --out DIR"):
        args.func(args)


def test_merge_refuses_a_budget_too_small_for_any_grid_naming_one_that_would_do(tmp_path):
    """--grid auto with a budget below even the coarsest sparsification's predicted peak:
    a refusal that names the smallest budget that would do (and that budget then runs)."""
    import re

    maps, common, _, _ = make_problem(3, n_agents=2, n_kf=12, n_landmarks=200)
    save_problem(tmp_path / "p", maps, common)
    parser, sub = command_parser()
    merge_cli.register(sub)
    args = parser.parse_args(["-q", "merge", str(tmp_path / "p"), "--grid", "auto", "--memory-budget", "1kB",
                              "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="too small for even the coarsest merge") as err:
        args.func(args)
    need = re.search(r"would do: (\d+)MB", str(err.value))
    assert need is not None, err.value
    ok = parser.parse_args(["-q", "merge", str(tmp_path / "p"), "--grid", "auto", "--memory-budget",
                            f"{int(need.group(1)) + 1}MB", "--out", str(tmp_path / "o")])
    assert ok.func(ok) == 0
    doc = json.loads((tmp_path / "o" / "merge.json").read_text())
    assert doc["components"][0]["grid"] != "init" and doc["budget"][0]["chosen"] != "init"
