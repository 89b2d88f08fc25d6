"""Other agents' history for loop closures (CI-VIO §IV-F, eq 30).

Each agent keeps, per other agent, the non-overlapping sliding windows it received
(clone poses, their joint (6K, 6K) covariance as the owner estimated it, and every
observation at those clones) and that agent's keyframe descriptors at about 1 Hz in a
KeyframeDatabase with no age limit (bounded by a count). A verified match of the current
frame against an old keyframe links one of my tracks to (agent, their track); the
observations of that track are read back from the stored windows, and every stored
window involved is its own covariance-intersection component in the update (the
cross-correlations between windows are unknown too, so each gets its own CI weight).

Non-overlap: a window is stored whole when its first clone is newer than the newest
stored clone of that agent (the paper's rule). When an agent shares more often than its
window length, consecutive windows overlap; the clones a newer window no longer holds
would then be lost, so just before that happens the previous window is stored trimmed
to its clones newer than the newest stored one (an exact marginal: the covariance
sub-block and the observations at those clones). Stored windows therefore never share a
clone and cover the agent's path without gaps, at any share rate.
"""
from __future__ import annotations

import bisect
import dataclasses
from collections import OrderedDict, defaultdict

import numpy as np

from zenvio.places import KeyframeDatabase, PlaceKeyframe, PlacesOptions
from zenvio.protocol.messages import HistoryWindow
from zenvio.protocol.messages import Keyframe as WireKeyframe


def trim_window(w: HistoryWindow, keep: np.ndarray) -> HistoryWindow:
    """The sub-window of the clones ``keep`` (K,) bool: covariance sub-block, their
    observations (clone indices renumbered), SLAM features dropped (not used from history)."""
    keep = np.asarray(keep, bool)
    idx = np.flatnonzero(keep)
    K = len(w.clone_t)
    cols = (6 * idx[:, None] + np.arange(6)[None, :]).reshape(-1)
    renum = np.full(K, -1, np.int64)
    renum[idx] = np.arange(len(idx))
    sel = keep[np.asarray(w.obs_clone, np.int64)] if len(w.obs_clone) else np.zeros(0, bool)
    desc = w.obs_descriptors[sel] if len(w.obs_descriptors) == len(w.obs_clone) else w.obs_descriptors[:0]
    return dataclasses.replace(
        w, t_start=float(w.clone_t[idx[0]]), t_end=float(w.clone_t[idx[-1]]),
        clone_t=np.asarray(w.clone_t)[idx], clone_q_ItoG=np.asarray(w.clone_q_ItoG)[idx],
        clone_p_IinG=np.asarray(w.clone_p_IinG)[idx],
        clone_covariance=np.asarray(w.clone_covariance)[np.ix_(cols, cols)],
        slam_ids=np.zeros(0, np.int64), slam_p_FinG=np.zeros((0, 3)),
        obs_clone=renum[np.asarray(w.obs_clone, np.int64)[sel]], obs_track_ids=np.asarray(w.obs_track_ids)[sel],
        obs_uv=np.asarray(w.obs_uv).reshape(-1, 2)[sel], obs_descriptors=desc,
    )


class PeerHistory:
    """Per other agent: stored non-overlapping windows and 1 Hz keyframes (see module doc).

    max_windows: windows kept per agent (oldest evicted first); keyframe_period_s: at most
    one keyframe per agent per this many seconds goes into the history database;
    places: options of that database (its max_keyframes bounds it; no age limit).
    """

    def __init__(self, places: PlacesOptions, max_windows: int = 600, keyframe_period_s: float = 1.0):
        self.max_windows = int(max_windows)
        self.keyframe_period_s = float(keyframe_period_s)
        self.db = KeyframeDatabase(places.replace(max_age_s=0.0))
        self.windows: dict[int, OrderedDict[int, HistoryWindow]] = {}   # agent -> serial -> window (by time)
        self._starts: dict[int, list[float]] = {}   # agent -> sorted first-clone times (bisect)
        self._serial_of: dict[int, list[int]] = {}  # agent -> serials in the order of _starts
        self._next = 0
        self._tracks: dict[int, dict[int, list[int]]] = {}   # agent -> track -> serials holding it
        self._pending: dict[int, HistoryWindow] = {}
        self._last_kf_t: dict[int, float] = {}
        self.stats: defaultdict = defaultdict(int)

    # ------------------------------------------------------------------ windows
    def _covered(self, a: int, t: np.ndarray) -> np.ndarray:
        """(K,) bool: clone times already inside a stored window of agent a."""
        starts = self._starts.get(a)
        out = np.zeros(len(t), bool)
        if not starts:
            return out
        wins = self.windows[a]
        serials = self._serial_of[a]
        for k, tk in enumerate(np.asarray(t, float).tolist()):
            j = bisect.bisect_right(starts, tk + 1e-9) - 1
            if j >= 0 and tk <= float(wins[serials[j]].clone_t[-1]) + 1e-9:
                out[k] = True
        return out

    def add_window(self, w: HistoryWindow, in_order: bool = True) -> int:
        """Store what ``w`` adds (see module doc); returns the number of clones stored.

        in_order: w is the newest window of a live stream (a share); False for history
        fetched from a hub or a peer's history query (stored where it does not overlap).
        """
        a = int(w.agent_id)
        K = len(w.clone_t)
        if K == 0:
            return 0
        if np.shape(w.clone_covariance) != (6 * K, 6 * K):
            raise ValueError(f"history window (agent {a}, id {w.window_id}): clone_covariance has shape "
                             f"{np.shape(w.clone_covariance)}, expected ({6 * K}, {6 * K})")
        stored = 0
        new = ~self._covered(a, w.clone_t)
        if in_order:
            pend = self._pending.pop(a, None) if new.any() else None
            if pend is not None:
                p_new = ~self._covered(a, pend.clone_t)
                # The clones of the previous window that w no longer holds would be lost.
                if p_new.any() and np.asarray(w.clone_t)[new].min() > np.asarray(pend.clone_t)[p_new].min() + 1e-9:
                    stored += self._store(trim_window(pend, p_new) if not p_new.all() else pend)
                    new = ~self._covered(a, w.clone_t)
            if not new.any():
                return stored
            if new.all():
                return stored + self._store(w)
            self._pending[a] = w
            return stored
        if new.sum() < 2:
            return 0
        return self._store(w if new.all() else trim_window(w, new))

    def _store(self, w: HistoryWindow) -> int:
        a = int(w.agent_id)
        serial = self._next
        self._next += 1
        wins = self.windows.setdefault(a, OrderedDict())
        starts = self._starts.setdefault(a, [])
        serials = self._serial_of.setdefault(a, [])
        t0 = float(w.clone_t[0])
        j = bisect.bisect_right(starts, t0)
        starts.insert(j, t0)
        serials.insert(j, serial)
        wins[serial] = w
        tracks = self._tracks.setdefault(a, {})
        for tid in np.unique(np.asarray(w.obs_track_ids, np.int64)).tolist():
            tracks.setdefault(tid, []).append(serial)
        self.stats["windows_stored"] += 1
        self.stats["clones_stored"] += len(w.clone_t)
        while len(wins) > self.max_windows:
            self._evict_oldest(a)
        return len(w.clone_t)

    def _evict_oldest(self, a: int) -> None:
        serial = self._serial_of[a].pop(0)
        self._starts[a].pop(0)
        w = self.windows[a].pop(serial)
        tracks = self._tracks[a]
        for tid in np.unique(np.asarray(w.obs_track_ids, np.int64)).tolist():
            lst = tracks.get(tid)
            if lst is not None:
                lst.remove(serial)
                if not lst:
                    del tracks[tid]
        self.stats["windows_evicted"] += 1

    def window(self, a: int, serial: int) -> HistoryWindow:
        return self.windows[a][serial]

    def n_windows(self, a: int | None = None) -> int:
        if a is not None:
            return len(self.windows.get(a, ()))
        return sum(len(w) for w in self.windows.values())

    def has_track(self, a: int, track: int) -> bool:
        return track in self._tracks.get(a, {})

    def track_observations(self, a: int, track: int, t_before: float, max_windows: int):
        """Observations of agent a's track in stored windows, at clones older than t_before.

        Returns [(serial, clone indices (M,), xy_n (M, 2))] for at most max_windows windows
        (those holding the most observations), in time order; [] if none.
        """
        out = []
        for serial in self._tracks.get(a, {}).get(track, []):
            w = self.windows[a][serial]
            sel = np.asarray(w.obs_track_ids) == track
            idx = np.asarray(w.obs_clone, np.int64)[sel]
            xy = np.asarray(w.obs_uv).reshape(-1, 2)[sel]
            old = np.asarray(w.clone_t)[idx] < t_before - 1e-9
            if old.any():
                out.append((serial, idx[old], xy[old]))
        if len(out) > max_windows:
            out = sorted(out, key=lambda o: -len(o[1]))[:max_windows]
        return sorted(out, key=lambda o: float(self.windows[a][o[0]].clone_t[0]))

    # ------------------------------------------------------------------ keyframes
    def add_keyframe(self, kf: WireKeyframe, force: bool = False) -> bool:
        """Put a keyframe into the history database, at most one per agent per
        keyframe_period_s (force: regardless of the rate, e.g. hub history). Returns True if
        stored."""
        a = int(kf.agent_id)
        if not len(kf.track_ids):
            return False
        last = self._last_kf_t.get(a, -np.inf)
        if not force and kf.t < last + self.keyframe_period_s - 1e-6:
            return False
        self._last_kf_t[a] = max(last, float(kf.t))
        self.db.add(PlaceKeyframe(a, int(kf.frame_id), float(kf.t), kf.keypoints, kf.descriptors, kf.track_ids))
        self.stats["keyframes_stored"] += 1
        return True
