"""Hub merge on the simulator's `building` world (agents in their own frames), from the
recording as `zenvio merge FILE.mcap` reads it: each agent's own estimator (indp-slam)
gives the initial keyframe states, then tracks -> triangulation, robust single maps,
descriptor matching, RANSAC + MST, exact and sparse CM against the BLS baseline and the
truth (truth is read here, in the test, never by the hub)."""
from __future__ import annotations

import numpy as np
import pytest

from bench.merge_sim import truth_positions_in_root
from zenvio.hub.batch.merge import MergeOptions, prepare, run_solves
from zenvio.hub.batch.recording_problem import problem_from_recording
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    cfg = load_scenario("building", duration_s=60.0, frames="own")
    result = simulate(cfg, 1)
    path = tmp_path_factory.mktemp("merge") / "building.mcap"
    write_recording(path, result)
    maps, common, info = problem_from_recording(path)
    prep = prepare(maps, common, MergeOptions())
    return result, maps, prep, info


def test_initial_values_come_from_the_estimator(merged):
    result, maps, prep, info = merged
    assert [a["variant"] for a in info["agents"]] == ["indp-slam"] * len(result.sensors)
    for m, tr in zip(maps, result.truth):
        # keyframe states are the estimator's, not the truth: a VIO drift of cm..dm
        idx = np.clip(np.searchsorted(tr.t, m.t_kf - 1e-9), 0, len(tr.t) - 1)
        err = np.linalg.norm(m.p_IinG - tr.p_IinG[idx], axis=1)
        assert 1e-3 < np.sqrt(np.mean(err**2)) < 0.5


def test_components_and_transforms_match_truth(merged):
    result, _, prep, _ = merged
    assert sum(len(c) for c in prep.init.components) == len(result.sensors)
    connected = [c for c in prep.init.components if len(c) > 1]
    assert connected, f"no agents merged: {prep.init.report}"
    for comp, tau in zip(prep.init.components, prep.init.tau):
        if len(comp) < 2:
            continue
        T_r = result.truth[comp[0]].T_ownToWorld
        for i, a in enumerate(comp[1:], start=1):
            T = np.linalg.inv(T_r) @ result.truth[a].T_ownToWorld  # agent a -> root
            yaw = np.arctan2(T[1, 0], T[0, 0])
            assert abs(np.angle(np.exp(1j * (tau.yaw[i] - yaw)))) < np.deg2rad(2.0)
            assert np.linalg.norm(tau.t[i] - T[:3, 3]) < 0.5


def test_estimator_initialized_merge_equals_bls_and_improves_merged_frame_ate(merged):
    result, _, prep, _ = merged
    tp = [truth_positions_in_root(result, prep.single, c) for c in prep.init.components]
    rows = run_solves(prep, ["exact", 4.0, "init"], ("cm", "bls"), fresh_process=False, truth_positions=tp)
    assert rows
    for ci in {r["component"] for r in rows}:
        by = {(r["method"], r["grid"]): r for r in rows if r["component"] == ci}
        cm, bls, init = by[("cm", "exact")], by[("bls", "exact")], by[("cm", "init")]
        assert cm["converged"] and bls["converged"]
        # both converge to the same optimum (default tolerance: mm level)
        assert bls["rmsd_vs_exact_m"] < 5e-3
        assert by[("bls", 4.0)]["rmsd_vs_exact_m"] < 5e-3 + by[("cm", 4.0)]["rmsd_vs_exact_m"]
        # ATE of all keyframes in the root agent's frame (no per-agent alignment): the
        # merge improves on the 4-dof initialization, and stays at the single maps' drift
        # level (~0.1 m over these ~50 m paths), far below the init's alignment error
        assert cm["rmsd_vs_truth_m"] < init["rmsd_vs_truth_m"]
        assert cm["rmsd_vs_truth_m"] < 0.25
        # the sparse solution lies between the initialization and the exact one
        assert by[("cm", 4.0)]["rmsd_vs_exact_m"] < init["rmsd_vs_exact_m"]
