"""The keyframe database: store keyframes, find and verify the ones a query frame sees.

CI-VIO paper §IV-C.2 and Fig. 1 (keyframe-aided 2D-to-2D matching): each agent keeps a
database of the other agents' keyframe descriptors, queries its current frame against
it, verifies a candidate with a two-view geometric check and then reads feature
correspondences off the matched keypoints' track ids. §IV-F uses the same lookup over
historical keyframes (loop closures). The hub's history queries use this same class.

Query pipeline:
1. vote: every query descriptor's ``vote_k`` nearest stored descriptors (faiss binary
   index, one per agent, so excluding an agent costs nothing) within ``max_hamming``
   vote once for their keyframe;
2. the best-voted keyframes (``candidates``, at least ``min_votes``) are matched one to
   one (ratio test + mutual best, zenvio.places.matching);
3. the matches are verified with RANSAC on normalized keypoints (zenvio.places.verify) and
   accepted by inlier count and inlier ratio; the inliers' track ids are the result.
"""
from __future__ import annotations

import functools
import heapq
import threading
from collections import Counter

import numpy as np

from zenvio.places.index import DescriptorIndex
from zenvio.places.keyframe import PlaceKeyframe, PlaceMatch, _as_features
from zenvio.places.matching import match_descriptors
from zenvio.places.options import PlacesOptions
from zenvio.places.verify import iterations_needed, verify_two_view


def _locked(method):
    """Run a public method under the database's lock (adds may arrive on a Zenoh
    callback thread while the estimator thread queries)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


class KeyframeDatabase:
    """Keyframes of any number of agents, searchable by descriptor.

    Retention (PlacesOptions.max_keyframes, max_keyframes_per_agent, max_age_s): after
    every ``add`` the database holds at most that many keyframes, evicting the oldest
    (smallest t) first. Adding a keyframe whose (agent_id, frame_id) is already held
    replaces it (a re-delivered message is harmless). Public methods are thread-safe.
    """

    def __init__(self, options: PlacesOptions | None = None) -> None:
        self.options = options if options is not None else PlacesOptions()
        self._lock = threading.RLock()
        self._kf: dict[int, PlaceKeyframe] = {}  # serial -> keyframe (live only)
        self._by_key: dict[tuple[int, int], int] = {}
        self._index: dict[int, DescriptorIndex] = {}  # agent -> its descriptor index
        self._heap: dict[int, list[tuple[float, int]]] = {}  # agent -> (t, serial), lazy
        self._t_of = np.zeros(1024)  # serial -> t (for vectorised time filters)
        self._alive = np.zeros(1024, dtype=bool)
        self._next_serial = 0
        self._t_newest = -np.inf
        self._count: Counter = Counter()  # agent -> live keyframes
        self.stats: Counter = Counter()
        # A candidate is accepted only with >= min_inlier_ratio inliers, so RANSAC needs
        # no more iterations than finding such a set takes; this bounds the time spent
        # on wrong candidates (which otherwise run to the cap).
        o = self.options
        sample = 5 if o.verify == "essential" else 7
        self._ransac_iters = min(
            o.ransac_max_iters,
            iterations_needed(max(o.min_inlier_ratio, 0.3), sample, o.ransac_confidence),
        )

    # ------------------------------------------------------------------ storage

    def __len__(self) -> int:
        return len(self._kf)

    def __contains__(self, key: tuple[int, int]) -> bool:
        return tuple(key) in self._by_key

    @_locked
    def get(self, agent_id: int, frame_id: int) -> PlaceKeyframe | None:
        serial = self._by_key.get((int(agent_id), int(frame_id)))
        return None if serial is None else self._kf[serial]

    @_locked
    def agents(self) -> list[int]:
        """Agent ids with at least one stored keyframe, ascending."""
        return sorted({kf.agent_id for kf in self._kf.values()})

    @_locked
    def keyframes(
        self, agent_id: int | None = None, t_range: tuple[float, float] | None = None
    ) -> list[PlaceKeyframe]:
        """Stored keyframes (of one agent, with t_range[0] <= t <= t_range[1]), by t."""
        out = [
            kf for kf in self._kf.values()
            if (agent_id is None or kf.agent_id == agent_id)
            and (t_range is None or t_range[0] <= kf.t <= t_range[1])
        ]
        return sorted(out, key=lambda kf: (kf.t, kf.agent_id, kf.frame_id))

    @_locked
    def add(self, kf: PlaceKeyframe) -> list[PlaceKeyframe]:
        """Store kf; returns the keyframes evicted by retention (oldest first)."""
        if not isinstance(kf, PlaceKeyframe):
            raise TypeError(f"KeyframeDatabase.add: expected a PlaceKeyframe, got {type(kf).__name__}")
        if kf.key in self._by_key:
            self.remove(*kf.key)
        serial = self._next_serial
        self._next_serial += 1
        if serial >= len(self._t_of):
            self._t_of = np.concatenate([self._t_of, np.zeros(len(self._t_of))])
            self._alive = np.concatenate([self._alive, np.zeros(len(self._alive), bool)])
        self._t_of[serial] = kf.t
        self._alive[serial] = True
        self._kf[serial] = kf
        self._by_key[kf.key] = serial
        if kf.agent_id not in self._index:
            self._index[kf.agent_id] = DescriptorIndex(self.options)
            self._heap[kf.agent_id] = []
        self._index[kf.agent_id].add(serial, kf.descriptors)
        heapq.heappush(self._heap[kf.agent_id], (kf.t, serial))
        self._count[kf.agent_id] += 1
        self._t_newest = max(self._t_newest, kf.t)
        self.stats["added"] += 1
        return self._enforce_retention()

    @_locked
    def remove(self, agent_id: int, frame_id: int) -> bool:
        """Drop one keyframe; False if it was not held."""
        serial = self._by_key.pop((int(agent_id), int(frame_id)), None)
        if serial is None:
            return False
        self._drop(serial)
        return True

    @_locked
    def remove_agent(self, agent_id: int) -> int:
        """Drop every keyframe of one agent (e.g. it left); returns how many."""
        agent_id = int(agent_id)
        serials = [s for s, kf in self._kf.items() if kf.agent_id == agent_id]
        for s in serials:
            del self._by_key[self._kf[s].key]
            self._alive[s] = False
            del self._kf[s]
        self._index.pop(agent_id, None)
        self._heap.pop(agent_id, None)
        self._count.pop(agent_id, None)
        return len(serials)

    def _drop(self, serial: int) -> PlaceKeyframe:
        kf = self._kf.pop(serial)
        self._by_key.pop(kf.key, None)
        self._alive[serial] = False
        self._count[kf.agent_id] -= 1
        index = self._index[kf.agent_id]
        index.mark_dead(len(kf))
        if index.needs_rebuild():
            live = [(s, k.descriptors) for s, k in sorted(self._kf.items()) if k.agent_id == kf.agent_id]
            index.rebuild(live)
            self.stats["rebuilds"] += 1
        return kf

    def _oldest(self, agent_id: int | None) -> int | None:
        """Serial of the oldest live keyframe (of one agent, or of all)."""
        best = None
        for a in ([agent_id] if agent_id is not None else list(self._heap)):
            heap = self._heap.get(a, [])
            while heap and not self._alive[heap[0][1]]:
                heapq.heappop(heap)  # lazily discard removed entries
            if heap and (best is None or heap[0] < best):
                best = heap[0]
        return None if best is None else best[1]

    def _evict(self, serial: int, evicted: list[PlaceKeyframe]) -> None:
        evicted.append(self._drop(serial))
        self.stats["evicted"] += 1

    def _enforce_retention(self) -> list[PlaceKeyframe]:
        o = self.options
        evicted: list[PlaceKeyframe] = []
        if o.max_age_s > 0:
            while (s := self._oldest(None)) is not None and self._t_of[s] < self._t_newest - o.max_age_s:
                self._evict(s, evicted)
        if o.max_keyframes_per_agent > 0:
            for a in list(self._heap):
                while self._count[a] > o.max_keyframes_per_agent:
                    self._evict(self._oldest(a), evicted)
        if o.max_keyframes > 0:
            while len(self._kf) > o.max_keyframes:
                self._evict(self._oldest(None), evicted)
        return evicted

    # ------------------------------------------------------------------ queries

    def query_keyframe(self, kf: PlaceKeyframe, **kwargs) -> list[PlaceMatch]:
        """query() with a PlaceKeyframe's features; never returns kf itself."""
        matches = self.query(kf.xy_n, kf.descriptors, kf.track_ids, **kwargs)
        return [m for m in matches if m.keyframe.key != kf.key]

    @_locked
    def query(
        self,
        xy_n: np.ndarray,
        descriptors: np.ndarray,
        track_ids: np.ndarray,
        *,
        agents: list[int] | None = None,
        exclude_agent: int | list[int] | None = None,
        t_min: float | None = None,
        t_max: float | None = None,
        top_k: int | None = None,
        max_per_agent: int | None = None,
        relative_pose: bool = True,
    ) -> list[PlaceMatch]:
        """Verified matches of a query frame, best first (at most top_k).

        xy_n (N, 2) normalized keypoints, descriptors (N, 32) uint8, track_ids (N,)
        int64 of the query frame. Only keyframes of ``agents`` (default all) minus
        ``exclude_agent``, with t_min <= t <= t_max, are considered; max_per_agent caps
        the matches (and candidates) per stored agent. relative_pose False: matches without
        R_QtoK / p_QinK_unit (None; same inliers and pairs), for callers that use the pairs only.
        """
        o = self.options
        xy_n, descriptors, track_ids = _as_features(xy_n, descriptors, track_ids, "query")
        top_k = o.top_k if top_k is None else int(top_k)
        self.stats["queries"] += 1
        n = len(track_ids)
        if n == 0 or not self._kf:
            return []
        excluded = set() if exclude_agent is None else (
            {int(exclude_agent)} if np.isscalar(exclude_agent) else {int(a) for a in exclude_agent}
        )
        wanted = [a for a in sorted(self._index) if (agents is None or a in agents) and a not in excluded]

        # 1. voting over every wanted agent's index. An all-zero descriptor (nothing
        # described) votes for nothing: it would be 0 bits from every other one.
        described = descriptors.any(axis=1)
        codes = []
        for a in wanted:
            D, serial = self._index[a].search(descriptors, o.vote_k)
            ok = (serial >= 0) & (D <= o.max_hamming) & described[:, None]
            ok &= self._alive[np.maximum(serial, 0)]
            t = self._t_of[np.maximum(serial, 0)]
            if t_min is not None:
                ok &= t >= t_min
            if t_max is not None:
                ok &= t <= t_max
            qi = np.broadcast_to(np.arange(n)[:, None], serial.shape)
            codes.append(serial[ok] * n + qi[ok])  # one vote per (keyframe, query row)
        if not codes:
            return []
        voters = np.unique(np.concatenate(codes)) // n
        cand, votes = np.unique(voters, return_counts=True)
        keep = votes >= o.min_votes
        cand, votes = cand[keep], votes[keep]
        order = np.lexsort((cand, -votes))  # most votes first, ties by age of insertion
        chosen: list[tuple[int, int]] = []
        per_agent: Counter = Counter()
        for i in order:
            a = self._kf[int(cand[i])].agent_id
            if max_per_agent is not None and per_agent[a] >= max_per_agent * 2:
                continue  # leave verification budget for the other agents
            per_agent[a] += 1
            chosen.append((int(cand[i]), int(votes[i])))
            if len(chosen) >= o.candidates:
                break

        # 2-3. one-to-one matching and geometric verification of the candidates.
        results = []
        for serial, n_votes in chosen:
            self.stats["verified"] += 1
            match = self._verify(self._kf[serial], n_votes, xy_n, descriptors, track_ids, relative_pose)
            if match is not None:
                results.append(match)
        results.sort(key=lambda m: (-m.score, m.agent_id, m.frame_id))
        if max_per_agent is not None:
            count: Counter = Counter()
            kept = []
            for m in results:
                if count[m.agent_id] < max_per_agent:
                    count[m.agent_id] += 1
                    kept.append(m)
            results = kept
        self.stats["accepted"] += len(results[:top_k])
        return results[:top_k]

    def _verify(self, kf: PlaceKeyframe, n_votes: int, xy_n, descriptors, track_ids,
                relative_pose: bool = True) -> PlaceMatch | None:
        o = self.options
        qi, kj = match_descriptors(descriptors, kf.descriptors, o.max_hamming, o.ratio)
        if len(qi) < o.min_matches:
            self.stats["rejected_matches"] += 1
            return None
        v = verify_two_view(
            xy_n[qi], kf.xy_n[kj], model=o.verify, threshold=o.ransac_threshold,
            confidence=o.ransac_confidence, max_iters=self._ransac_iters, seed=o.seed,
            relative_pose=relative_pose,
        )
        n_in = v.n_inliers
        ratio = n_in / len(qi)
        if n_in < o.min_inliers:
            self.stats["rejected_inliers"] += 1
            return None
        if ratio < o.min_inlier_ratio:
            self.stats["rejected_ratio"] += 1
            return None
        qi, kj = qi[v.inliers], kj[v.inliers]
        pairs = np.stack([track_ids[qi], kf.track_ids[kj]], axis=1).astype(np.int64)
        return PlaceMatch(
            keyframe=kf, n_votes=n_votes, n_matches=len(v.inliers), n_inliers=n_in,
            inlier_ratio=ratio, score=n_in * ratio, pairs=pairs, query_index=qi,
            keyframe_index=kj, R_QtoK=v.R_QtoK, p_QinK_unit=v.p_QinK_unit,
        )
