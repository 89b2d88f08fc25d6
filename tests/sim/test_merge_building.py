"""Hub merge on the simulator's `building` world (agents in their own frames): the whole
path from sensor streams -- tracks, triangulation, robust single maps, descriptor
matching, RANSAC + MST -- to exact CM, checked against the BLS baseline and the truth."""
from __future__ import annotations

import numpy as np
import pytest

from bench.merge_sim import maps_from_sim, truth_positions_in_root
from hub.merge import MergeOptions, prepare, run_solves


@pytest.fixture(scope="module")
def merged():
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    cfg = load_scenario("building", duration_s=60.0, frames="own")
    result = simulate(cfg, 1)
    maps, common, info = maps_from_sim(result, seed=1)
    prep = prepare(maps, common, MergeOptions())
    return result, prep, info


def test_components_and_transforms_match_truth(merged):
    result, prep, info = merged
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


def test_exact_cm_equals_bls_and_improves_on_init(merged):
    result, prep, _ = merged
    tp = [truth_positions_in_root(result, prep.single, c) for c in prep.init.components]
    rows = run_solves(prep, ["exact", "init"], ("cm", "bls"), fresh_process=False, truth_positions=tp)
    for ci in {r["component"] for r in rows}:
        by = {(r["method"], r["grid"]): r for r in rows if r["component"] == ci}
        cm, bls, init = by[("cm", "exact")], by[("bls", "exact")], by[("cm", "init")]
        assert cm["converged"] and bls["converged"]
        # both converge to the same optimum (loose default tolerance: mm level)
        assert bls["rmsd_vs_exact_m"] < 5e-3
        # merging stays close to the truth (single-map drift over ~50 m paths)
        assert cm["rmsd_vs_truth_m"] < 0.5
        assert init["rmsd_vs_exact_m"] > cm["rmsd_vs_exact_m"]
