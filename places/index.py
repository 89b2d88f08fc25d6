"""A faiss binary index over the descriptors of a set of keyframes, rows mapped to keyframes.

faiss hash indexes cannot remove rows, so removal is a tombstone (the keyframe's serial
is marked dead by the owner and its rows are skipped at query time) and the index is
rebuilt from the live keyframes once enough rows are dead. Labels returned by faiss are
row numbers; ``row_serial`` maps them to keyframe serial numbers.
"""
from __future__ import annotations

import faiss
import numpy as np

from zenvio.places.matching import HAMMING_BITS
from zenvio.places.options import PlacesOptions


def make_binary_index(opts: PlacesOptions) -> faiss.IndexBinary:
    """An empty 256-bit faiss binary index of the kind opts.index names."""
    if opts.index == "flat":
        return faiss.IndexBinaryFlat(HAMMING_BITS)
    if opts.index == "hash":
        index = faiss.IndexBinaryHash(HAMMING_BITS, opts.hash_bits)
        index.nflip = opts.hash_flips
        return index
    if opts.index == "multihash":
        index = faiss.IndexBinaryMultiHash(HAMMING_BITS, opts.hash_tables, opts.hash_bits)
        index.nflip = opts.multihash_flips
        return index
    raise ValueError(f"zenvio.places.index: unknown kind {opts.index!r}")


class _Grow:
    """An append-only 1-D int64 buffer with amortised O(1) appends."""

    def __init__(self) -> None:
        self.buf = np.zeros(1024, dtype=np.int64)
        self.n = 0

    def extend(self, values: np.ndarray) -> None:
        need = self.n + len(values)
        if need > len(self.buf):
            new = np.zeros(max(need, 2 * len(self.buf)), dtype=np.int64)
            new[: self.n] = self.buf[: self.n]
            self.buf = new
        self.buf[self.n : need] = values
        self.n = need

    @property
    def view(self) -> np.ndarray:
        return self.buf[: self.n]


class DescriptorIndex:
    """Descriptors of many keyframes in one faiss binary index (one per agent in the DB)."""

    def __init__(self, opts: PlacesOptions) -> None:
        self.opts = opts
        self._reset()

    def _reset(self) -> None:
        self.index = make_binary_index(self.opts)
        self.row_serial = _Grow()
        self.n_dead_rows = 0

    @property
    def n_rows(self) -> int:
        return self.row_serial.n

    def add(self, serial: int, descriptors: np.ndarray) -> None:
        """Append one keyframe's (M, 32) uint8 descriptors under its serial number."""
        m = len(descriptors)
        if m == 0:
            return
        self.index.add(np.ascontiguousarray(descriptors, dtype=np.uint8))
        self.row_serial.extend(np.full(m, serial, dtype=np.int64))

    def mark_dead(self, n_rows: int) -> None:
        """Count n_rows more rows as belonging to removed keyframes."""
        self.n_dead_rows += n_rows

    def needs_rebuild(self) -> bool:
        return self.n_rows > 0 and self.n_dead_rows >= self.opts.rebuild_fraction * self.n_rows

    def rebuild(self, live: list[tuple[int, np.ndarray]]) -> None:
        """Rebuild from the live keyframes [(serial, descriptors), ...]."""
        self._reset()
        if not live:
            return
        descs = np.concatenate([d for _, d in live])
        if len(descs):
            self.index.add(np.ascontiguousarray(descs, dtype=np.uint8))
        for serial, d in live:
            self.row_serial.extend(np.full(len(d), serial, dtype=np.int64))

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest rows per query: D (N, k) bits, serial (N, k) (-1 where none)."""
        n = len(queries)
        if self.n_rows == 0 or n == 0:
            return np.zeros((n, k), np.int64), np.full((n, k), -1, np.int64)
        D, I = self.index.search(np.ascontiguousarray(queries, dtype=np.uint8), k)
        serial = np.where(I >= 0, self.row_serial.view[np.maximum(I, 0)], -1)
        return D.astype(np.int64), serial
