"""One-to-one binary descriptor matching between a query frame and one keyframe."""
from __future__ import annotations

import faiss
import numpy as np

HAMMING_BITS = 256


def _knn(base: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact Hamming k-NN (faiss flat): D, I (len(queries), k); missing -> D=257, I=-1."""
    index = faiss.IndexBinaryFlat(HAMMING_BITS)
    index.add(base)
    D, I = index.search(queries, k)
    D = D.astype(np.int64)
    D[I < 0] = HAMMING_BITS + 1
    return D, I


def match_descriptors(
    query: np.ndarray, keyframe: np.ndarray, max_hamming: int, ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-best, ratio-tested matches.

    query (N, 32), keyframe (M, 32) uint8. A pair (i, j) survives when j is i's nearest
    keyframe descriptor at distance <= max_hamming, strictly better than ratio times the
    second nearest (Lowe's test: look-alike descriptors inside one keyframe are
    ambiguous and dropped), and i is j's nearest query descriptor (mutual, so the
    result is one-to-one). All-zero descriptors (a corner the extractor could not describe,
    e.g. within ORB's image edge: 0 bits from each other) match nothing. Returns (qi, kj)
    int64 index arrays of equal length.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(query) == 0 or len(keyframe) == 0:
        return empty, empty
    q_ok, k_ok = query.any(axis=1), keyframe.any(axis=1)
    if not (q_ok.all() and k_ok.all()):
        q_idx, k_idx = np.flatnonzero(q_ok), np.flatnonzero(k_ok)
        if len(q_idx) == 0 or len(k_idx) == 0:
            return empty, empty
        qi, kj = match_descriptors(query[q_idx], keyframe[k_idx], max_hamming, ratio)
        return q_idx[qi], k_idx[kj]
    D, I = _knn(keyframe, query, 2)
    ok = (I[:, 0] >= 0) & (D[:, 0] <= max_hamming) & (D[:, 0] < ratio * D[:, 1])
    qi = np.flatnonzero(ok)
    kj = I[qi, 0].astype(np.int64)
    # Mutual check: the keyframe descriptor's own nearest query descriptor must be qi.
    _, back = _knn(query, keyframe[kj], 1)
    mutual = back[:, 0] == qi
    return qi[mutual].astype(np.int64), kj[mutual]
