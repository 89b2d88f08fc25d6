"""Sparsification (§V-D) and the resource model / budget choice."""
from __future__ import annotations

import numpy as np
import pytest

from zenvio.hub.solver.budget import CostModel, choose, parse_size
from zenvio.hub.solver.problem import CommonFeatures, Transforms
from zenvio.hub.solver.sparsify import find_floors, sparsify


def test_find_floors_separates_levels_by_height_gaps():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.uniform(-1.5, 2.5, 300), rng.uniform(2.5 + 2.5, 9, 200)])
    lab = find_floors(z, np.random.default_rng(1))
    assert len(np.unique(lab)) == 2
    assert np.all(lab[:300] == lab[0]) and np.all(lab[300:] == lab[-1]) and lab[0] < lab[-1]
    assert len(np.unique(find_floors(rng.uniform(0, 3, 200), np.random.default_rng(1)))) == 1


class _FakeMap:
    """Just what sparsify reads: feature positions and observation counts."""

    def __init__(self, pts, counts):
        self._p, self._c = pts, counts

    def features_in_G(self):
        return self._p

    def feature_counts(self):
        return self._c


def _two_map_common(rng, n=400):
    pts = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 20, n),
                           np.where(rng.random(n) < 0.5, rng.uniform(0, 2.5, n), rng.uniform(6, 8.5, n))])
    counts_a = rng.integers(2, 30, n)
    counts_b = rng.integers(2, 30, n)
    maps = [_FakeMap(pts, counts_a), _FakeMap(pts, counts_b)]
    idx = np.arange(n)
    common = CommonFeatures(np.zeros(n, int), idx, np.ones(n, int), idx)
    tau = Transforms(np.zeros(2), np.zeros((2, 3)), np.array([False, True]))
    return maps, common, tau, pts, counts_a + counts_b


def test_sparsify_keeps_at_most_two_best_observed_per_cell_per_floor():
    rng = np.random.default_rng(2)
    maps, common, tau, pts, nobs = _two_map_common(rng)
    sizes = []
    for g in (1.0, 4.0, 8.0):
        kept, info = sparsify(maps, common, tau, g, np.random.default_rng(0))
        assert info["floors"] == 2
        sizes.append(len(kept))
        f = kept.feat_a
        floor = (pts[f, 2] > 4).astype(int)
        cell = np.column_stack([floor, np.floor(pts[f, :2] / g)])
        _, per_cell = np.unique(cell, axis=0, return_counts=True)
        assert per_cell.max() <= 2
        # in every cell, no dropped feature is better observed than a kept one
        allcell = np.column_stack([(pts[:, 2] > 4).astype(int), np.floor(pts[:, :2] / g)])
        keptset = set(f.tolist())
        for c in np.unique(cell, axis=0)[:20]:
            members = np.flatnonzero((allcell == c).all(1))
            k = [i for i in members if i in keptset]
            d = [i for i in members if i not in keptset]
            if d:
                assert min(nobs[k]) >= max(nobs[d])
    assert sizes[0] > sizes[1] > sizes[2] > 0
    exact, _ = sparsify(maps, common, tau, None, np.random.default_rng(0))
    assert len(exact) == len(common)


def test_budget_picks_the_finest_sparsification_that_fits():
    model = CostModel(t_fixed=1.0, a1=1e-4, a2=1e-7, a3=1e-10, P_fixed=50e6, b1=20e3)
    cands = [{"grid": "exact", "constraint_dim": 6000}, {"grid": 2.0, "constraint_dim": 3000},
             {"grid": 4.0, "constraint_dim": 1500}, {"grid": 8.0, "constraint_dim": 600},
             {"grid": "init", "constraint_dim": 0}]
    picked = []
    for budget in (10e6, 80e6, 150e6, 250e6, 1e9):
        chosen, rows = choose(cands, model, budget)
        assert chosen["predicted_peak_bytes"] * 1.1 <= budget
        i = [r["grid"] for r in rows].index(chosen["grid"])
        assert all(not r["fits"] for r in rows[:i])  # nothing finer fits
        picked.append(chosen["grid"])
    assert picked[0] == "init" and picked[-1] == "exact" and len(set(picked)) >= 4
    # a time budget can only make the choice coarser
    chosen, _ = choose(cands, model, 1e9, time_budget=2.0)
    assert chosen["predicted_time_per_iter_s"] * 1.1 <= 2.0 and chosen["grid"] != "exact"


def test_memory_lean_model_keeps_KtK_apart_from_the_factorizations():
    """Memory-lean probes (packed KᵀK, resident figure reported): the peak is the larger
    of the factorization phase (P_fixed + b1 m) and the KᵀK phase (P_K + b1 m + 4 m²);
    without the resident figure the model falls back to the overlapping sum."""
    def probe(m, peak, resident):
        return {"constraint_dim": m, "peak_rss_bytes": peak, "cpu_per_iter_s": 2.0,
                "blocks_s": {"K": 1e-3 * m, "KtK": 0.0, "T11": 0.0},
                "resident_before_KtK_bytes": resident}

    probes = [probe(300, 60e6 + 300 * 2e3, 5e6), probe(1200, 60e6 + 1200 * 2e3, 7e6)]
    lean = CostModel.calibrate(probes, a3=1e-11, packed=True)
    assert lean.P_K == 7e6 and lean.kk == 4.0
    np.testing.assert_allclose([lean.P_fixed, lean.b1], [60e6, 2e3], rtol=1e-6)
    small, big = 1000, 20000
    assert lean.peak_bytes(small) == lean.P_fixed + lean.b1 * small  # factorizations dominate
    assert lean.peak_bytes(big) == lean.P_K + lean.b1 * big + 4.0 * big**2  # KᵀK dominates
    old = CostModel.calibrate([dict(p, resident_before_KtK_bytes=None) for p in probes], 1e-11, packed=True)
    assert old.P_K is None
    assert old.peak_bytes(big) == old.P_fixed + old.b1 * big + 4.0 * big**2 > lean.peak_bytes(big)


def test_parse_size():
    assert parse_size("512MB") == 512_000_000
    assert parse_size("1.5GiB") == int(1.5 * 2**30)
    assert parse_size("800M") == 800_000_000
    with pytest.raises(ValueError, match="memory-budget"):
        parse_size("lots")
