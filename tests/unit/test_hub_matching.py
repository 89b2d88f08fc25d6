"""Descriptor matching across agents (faiss binary, ratio + mutual tests, clusters)."""
from __future__ import annotations

import numpy as np

from zenvio.hub.solver.common_features import match_agents, match_pair


def _flip(rng, d, nbits):
    bits = np.unpackbits(d, axis=1)
    for row in bits:
        row[rng.choice(256, nbits, replace=False)] ^= 1
    return np.packbits(bits, axis=1)


class _M:
    def __init__(self, desc):
        self.feat_desc = desc
        self.n_feat = len(desc)


def test_match_pair_finds_shared_descriptors_and_rejects_random():
    rng = np.random.default_rng(0)
    shared = rng.integers(0, 256, (100, 32), dtype=np.uint8)
    da = np.vstack([shared, rng.integers(0, 256, (150, 32), dtype=np.uint8)])
    db = np.vstack([rng.integers(0, 256, (120, 32), dtype=np.uint8), _flip(rng, shared, 20)])
    pr = match_pair(da, db)
    correct = (pr[:, 0] < 100) & (pr[:, 1] == pr[:, 0] + 120)
    assert correct.sum() >= 95 and (~correct).sum() <= 2


def test_match_agents_builds_one_representative_per_cluster():
    rng = np.random.default_rng(1)
    shared = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    maps = [_M(np.vstack([shared, rng.integers(0, 256, (30, 32), dtype=np.uint8)])),
            _M(_flip(rng, shared, 15)),
            _M(np.vstack([rng.integers(0, 256, (10, 32), dtype=np.uint8), _flip(rng, shared, 15)]))]
    common, stats = match_agents(maps)
    assert set(zip(common.agent_a, common.agent_b)) == {(0, 1), (0, 2)}
    # every duplicate appears once, no representative is a duplicate
    dups = set(zip(common.agent_b.tolist(), common.feat_b.tolist()))
    reps = set(zip(common.agent_a.tolist(), common.feat_a.tolist()))
    assert len(dups) == len(common) and not (dups & reps)
    ok = ((common.agent_b == 1) & (common.feat_b == common.feat_a)) | \
         ((common.agent_b == 2) & (common.feat_b == common.feat_a + 10))
    assert ok.mean() > 0.95 and len(common) >= 95
