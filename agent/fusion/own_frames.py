"""frames = "own" for CooperativeAgent: the peers' transforms and mapping their data.

Mixed into zenvio.agent.fusion.cooperative.CooperativeAgent (it reads and sets that agent's
``raw_latest``, ``latest``, ``peer_frames``, ``history``, ``est`` …; see its docstring,
"Frames"): per peer a PeerFrame (zenvio.agent.fusion.peer_frames) is fed pairs of the common
features triangulated separately in both frames, and once aligned the peer's shares and
stored windows are mapped into this agent's frame with the transform's covariance.
"""
from __future__ import annotations

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.agent.fusion.peer_frames import PeerFrame, transform_share, transform_window, view_point
from zenvio.agent.fusion.views import View


class OwnFramesMixin:
    """The frames = "own" half of CooperativeAgent (no state of its own)."""

    def _hwindow(self, a: int, serial: int):
        """Stored window ``serial`` of agent a, in this agent's frame (frames = "own": mapped
        with a's current transform, cached until it changes)."""
        w = self.history.window(a, serial)
        if not self.own_frames:
            return w
        pf = self.peer_frames[a]
        got = self._hw_cache.get((a, serial))
        if got is None or got[0] != pf.version or got[1] is not w:
            if len(self._hw_cache) > 4 * self.opts.history_max_windows:
                self._hw_cache.clear()   # (bounded: windows the store dropped stay out)
            got = self._hw_cache[(a, serial)] = (pf.version, w, transform_window(w, pf.transform))
        return got[2]

    def _map_peer(self, a: int) -> None:
        """latest[a] = a's newest share mapped into this frame, if a is aligned."""
        pf = self.peer_frames.get(a)
        raw = self.raw_latest.get(a)
        if pf is not None and pf.aligned and raw is not None:
            self.latest[a] = transform_share(raw, pf.transform)
        else:
            self.latest.pop(a, None)

    def _align_peers(self, before: dict, consumed: list[int]) -> None:
        """frames = "own": pairs of the consumed linked tracks -> each peer's PeerFrame.

        For a consumed track of mine linked to a peer's track in the peer's window, the
        feature triangulated from my observations and clones alone (my frame) and from the
        peer's alone (its frame, its clone poses as sent), each with its noise and pose
        covariance parts (peer_frames.view_point); one pair per peer track. Then every
        peer frame with enough new pairs re-estimates; a changed transform re-maps that
        peer's share and drops its mapped history windows. Runs whether or not the peer is
        aligned (T is refined as both drift)."""
        st = self.est.st
        clones = st.clone_list()
        k_of = {c.t: k for k, c in enumerate(clones)}
        clone_cols = st.cols([c.var for c in clones])
        P_cc = None
        eo = self.est.opts
        tri = dict(iters=eo.max_triangulation_iters, min_depth=eo.triangulation_min_depth_m,
                   max_depth=eo.triangulation_max_depth_m)
        for tid in consumed:
            links = self.assoc.get(tid)
            if not links:
                continue
            todo = [(a, b) for a, b in sorted(links.items()) if (a, b) not in self._align_links]
            if not todo:
                continue
            tr = before[tid]
            keep = [m for m, t in enumerate(tr.times) if t in k_of]
            if len(keep) < 2:
                continue
            if P_cc is None:
                P_cc = sh.marginal(st, clone_cols)
            idx = np.array([k_of[tr.times[m]] for m in keep])
            mine = View(np.stack([clones[k].R_ItoG for k in idx]), np.stack([clones[k].p_IinG for k in idx]),
                        np.asarray([tr.xn[m] for m in keep]), np.asarray([tr.W[m] for m in keep]),
                        st.R_CtoI, st.p_CinI, idx)
            own_pt = view_point(mine, P_cc, self._obs_gate, **tri)
            if own_pt is None:
                continue
            for a, their in todo:
                v = self._other_view(a, their, raw=True)
                if v is None:
                    continue
                raw = self.raw_latest[a]
                peer_pt = view_point(v, raw.window.clone_covariance, self._obs_gate, **tri)
                if peer_pt is None:
                    continue
                pf = self.peer_frames.get(a)
                if pf is None:
                    pf = self.peer_frames[a] = PeerFrame(a, self.opts.peer_frame_options(),
                                                         seed=1000 * self.agent_id + a)
                # Same own clones and same peer window this frame: one group of known
                # joint pose covariance (PeerFrame.add_pair).
                joint = ((self.seq, raw.seq), own_pt[3], P_cc, peer_pt[3], raw.window.clone_covariance)
                if pf.add_pair(st.t, *own_pt[:3], *peer_pt[:3], joint=joint):
                    self._align_links.add((a, their))
                    self.counters["align_pairs"] += 1
        if len(self._align_links) > 200_000:
            self._align_links.clear()   # (bounded; a repeated pair of an old track is harmless)
        for a, pf in self.peer_frames.items():
            was = pf.aligned
            if pf.update(st.t):
                self.counters["align_updates"] += 1
                if not was:
                    self.counters[f"aligned_peer{a}_at_s"] = float(pf.aligned_at)
                self._hw_cache = {k: v for k, v in self._hw_cache.items() if k[0] != a}
                self._map_peer(a)
