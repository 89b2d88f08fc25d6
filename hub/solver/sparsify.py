"""Common-feature sparsification (CM paper §V-D): floors by K-means on feature heights,
an x-y grid per floor, at most 2 common features per cell, most-observed first.

Dropping a constraint keeps every measurement: the two copies are just treated as
different points (43), so the sparse solution stays consistent.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.vq import kmeans2

from zenvio.hub.solver.problem import AgentMap, CommonFeatures, Transforms


@dataclass(frozen=True)
class SparsifyOptions:
    """per_cell: features kept per grid cell (paper: 2, the 4-dof minimum);
    max_floors: K tried for K-means on heights; floor_separation_m: cluster centres
    closer than this are one floor."""

    per_cell: int = 2
    max_floors: int = 8
    floor_separation_m: float = 2.0

    def __post_init__(self) -> None:
        if self.per_cell < 1:
            raise ValueError("SparsifyOptions.per_cell: expected >= 1")
        if self.max_floors < 1:
            raise ValueError("SparsifyOptions.max_floors: expected >= 1")


def find_floors(z: np.ndarray, rng: np.random.Generator, options: SparsifyOptions | None = None) -> np.ndarray:
    """Floor label (n,) per height z (n,): the largest K whose K-means centres are all at
    least floor_separation_m apart (gaps between floors make this unambiguous)."""
    opts = options or SparsifyOptions()
    z = np.asarray(z, float)
    if len(z) == 0:
        return np.zeros(0, int)
    best = np.zeros(len(z), int)
    for k in range(2, min(opts.max_floors, len(np.unique(z))) + 1):
        cent, lab = _kmeans(z, k, rng)
        c = np.sort(cent.ravel())
        if np.any(np.diff(c) < opts.floor_separation_m) or len(np.unique(lab)) < k:
            continue
        order = np.argsort(np.argsort(cent.ravel()))
        best = order[lab]
    return best


def _kmeans(z, k, rng):
    try:
        return kmeans2(z[:, None], k, minit="++", seed=rng)
    except Exception:  # empty-cluster corner cases: report as "not k floors"
        return np.zeros((k, 1)), np.zeros(len(z), int)


def common_feature_table(maps: list[AgentMap], common: CommonFeatures, tau: Transforms):
    """Per constraint row: cluster id (one per physical feature = its representative),
    position in the root frame (n,3), and the cluster's total observation count."""
    key = common.agent_a * 10_000_000 + common.feat_a
    uniq, cluster = np.unique(key, return_inverse=True)
    n_c = len(uniq)
    pos = np.zeros((n_c, 3))
    nobs = np.zeros(n_c)
    counts = [m.feature_counts() for m in maps]
    pts = [m.features_in_G() for m in maps]
    first = np.full(n_c, -1)
    for i, c in enumerate(cluster):
        if first[c] < 0:
            first[c] = i
            a, fa = common.agent_a[i], common.feat_a[i]
            pos[c] = tau.to_root(a, pts[a][fa])
            nobs[c] += counts[a][fa]
        nobs[c] += counts[common.agent_b[i]][common.feat_b[i]]
    return cluster, pos, nobs


def sparsify(
    maps: list[AgentMap], common: CommonFeatures, tau: Transforms, grid_m: float | None,
    rng: np.random.Generator, options: SparsifyOptions | None = None,
) -> tuple[CommonFeatures, dict]:
    """Constraint rows kept for a grid of cell size grid_m (None: all = exact CM).

    Returns (kept, info) with info = {"floors": int, "cells": int, "features": int}.
    """
    opts = options or SparsifyOptions()
    cluster, pos, nobs = common_feature_table(maps, common, tau)
    if grid_m is None:
        return common, {"floors": None, "cells": None, "features": int(len(pos))}
    if not grid_m > 0:
        raise ValueError(f"sparsify: grid size must be > 0 m, got {grid_m}")
    floors = find_floors(pos[:, 2], rng, opts)
    cx = np.floor(pos[:, 0] / grid_m).astype(np.int64)
    cy = np.floor(pos[:, 1] / grid_m).astype(np.int64)
    # order by (floor, cell) then observation count descending; keep the first per_cell
    order = np.lexsort((-nobs, cy, cx, floors))
    cell = np.stack([floors[order], cx[order], cy[order]], axis=1)
    new = np.r_[True, np.any(cell[1:] != cell[:-1], axis=1)]
    start = np.maximum.accumulate(np.where(new, np.arange(len(order)), 0))
    rank = np.arange(len(order)) - start
    keep_cluster = np.zeros(len(pos), bool)
    keep_cluster[order[rank < opts.per_cell]] = True
    kept = common.subset(keep_cluster[cluster])
    info = {"floors": int(floors.max() + 1) if len(floors) else 0, "cells": int(new.sum()),
            "features": int(keep_cluster.sum())}
    return kept, info
