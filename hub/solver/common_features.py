"""Candidate common features between agents by binary-descriptor matching (faiss
IndexBinaryFlat, Hamming), with a ratio test and mutual consistency. Geometric
verification follows in zenvio.hub.solver.spanning_tree (4-dof RANSAC per agent pair).
"""
from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np

from zenvio.hub.solver.problem import AgentMap, CommonFeatures


@dataclass(frozen=True)
class MatchOptions:
    """max_hamming: accepted distance (of 256 bits); ratio: best/second-best test."""

    max_hamming: int = 60
    ratio: float = 0.8

    def __post_init__(self) -> None:
        if not 0 < self.max_hamming <= 256:
            raise ValueError("MatchOptions.max_hamming: expected in (0, 256]")
        if not 0 < self.ratio <= 1:
            raise ValueError("MatchOptions.ratio: expected in (0, 1]")


def _knn(db: np.ndarray, q: np.ndarray, k: int):
    index = faiss.IndexBinaryFlat(db.shape[1] * 8)
    index.add(np.ascontiguousarray(db))
    D, I = index.search(np.ascontiguousarray(q), k)
    return D, I


def match_pair(da: np.ndarray, db: np.ndarray, options: MatchOptions | None = None) -> np.ndarray:
    """(M, 2) index pairs (i in a, j in b) of mutual best matches passing the tests."""
    opts = options or MatchOptions()
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), int)
    D, I = _knn(db, da, 2)
    ok = (D[:, 0] <= opts.max_hamming) & (D[:, 0] < opts.ratio * np.maximum(D[:, 1], 1))
    D2, I2 = _knn(da, db, 1)
    ia = np.flatnonzero(ok)
    jb = I[ia, 0]
    mutual = I2[jb, 0] == ia
    return np.column_stack([ia[mutual], jb[mutual]])


def match_agents(maps: list[AgentMap], options: MatchOptions | None = None) -> tuple[CommonFeatures, dict]:
    """Candidate constraints over all agent pairs, as representative/duplicate rows.

    Matches are merged into clusters (union-find); each cluster keeps at most one
    feature per agent, its lowest agent's feature is the representative. Returns
    (common, {"pairs": {"a-b": matches}}).
    """
    offs = np.cumsum([0] + [m.n_feat for m in maps])
    parent = np.arange(offs[-1])

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    stats = {}
    for a in range(len(maps)):
        for b in range(a + 1, len(maps)):
            if maps[a].feat_desc is None or maps[b].feat_desc is None:
                continue
            pr = match_pair(maps[a].feat_desc, maps[b].feat_desc, options)
            stats[f"{a}-{b}"] = int(len(pr))
            for i, j in pr:
                ra, rb = find(offs[a] + i), find(offs[b] + j)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(x) for x in range(offs[-1])], int)
    agent_of = np.searchsorted(offs, np.arange(offs[-1]), side="right") - 1
    rows = []
    order = np.lexsort((np.arange(offs[-1]), roots))
    r_s = roots[order]
    starts = np.r_[0, np.flatnonzero(np.diff(r_s)) + 1, len(r_s)]
    for s, e in zip(starts[:-1], starts[1:]):
        if e - s < 2:
            continue
        members = order[s:e]
        seen = {}
        for x in members:  # sorted by global index = by agent
            seen.setdefault(int(agent_of[x]), int(x))
        if len(seen) < 2:
            continue
        ag = sorted(seen)
        rep = seen[ag[0]]
        for b in ag[1:]:
            rows.append((ag[0], rep - offs[ag[0]], b, seen[b] - offs[b]))
    arr = np.array(rows, int).reshape(-1, 4)
    return CommonFeatures(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]), {"pairs": stats}
