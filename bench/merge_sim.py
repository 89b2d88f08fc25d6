"""Merge problems from the simulator (zenvio.sim.simulate) for tests and benchmarks.

Initial keyframe states: ground truth at the keyframe times plus noise -- the documented
stand-in (``truth_keyframe_init``) for the agents' estimator output; only bench/tests
read truth. Everything after that is what the hub does with real data: tracks ->
triangulated features, robust single-map BLS, descriptor matching, RANSAC + MST.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.geometry.so3 import exp_so3
from zenvio.hub.batch.recording_problem import (
    IngestOptions,
    KeyframeInit,
    build_agent_map,
    keyframe_times,
    robust_single_map,
)
from zenvio.hub.solver.bls import GaussNewtonOptions
from zenvio.hub.solver.common_features import MatchOptions, match_agents


def truth_keyframe_init(truth, t_kf: np.ndarray, rng: np.random.Generator, sigma_p: float = 0.02,
                        sigma_th: float = 0.002) -> KeyframeInit:
    """Truth at t_kf (nearest truth sample) with white noise; keyframe 0 exact."""
    idx = np.clip(np.searchsorted(truth.t, t_kf - 1e-9), 0, len(truth.t) - 1)
    R = Rotation.from_quat(truth.q_ItoG[idx]).as_matrix()
    K = len(idx)
    dth = rng.normal(scale=sigma_th, size=(K, 3))
    dp = rng.normal(scale=sigma_p, size=(K, 3))
    dth[0] = 0
    dp[0] = 0
    return KeyframeInit(t=np.asarray(t_kf, float), R_ItoG=exp_so3(dth) @ R, p_IinG=truth.p_IinG[idx] + dp,
                        v_IinG=truth.v_IinG[idx] + rng.normal(scale=0.02, size=(K, 3)) * (np.arange(K) > 0)[:, None],
                        bg=truth.bg[idx].copy(), ba=truth.ba[idx].copy())


def maps_from_sim(result, seed: int = 0, ingest: IngestOptions | None = None,
                  match: MatchOptions | None = None, gn: GaussNewtonOptions | None = None, progress=None):
    """(initial maps after robust single-map BLS, candidate common features, info)."""
    rng = np.random.default_rng(seed)
    maps, info = [], {"agents": []}
    for s, tr in zip(result.sensors, result.truth):
        t_kf = keyframe_times(s, ingest)
        init = truth_keyframe_init(tr, t_kf, rng)
        m = build_agent_map(s, init, ingest)
        m, st = robust_single_map(m, gn, ingest)
        maps.append(m)
        info["agents"].append(dict(st, keyframes=m.n_kf, observations=int(len(m.obs_feat))))
        if progress:
            progress(f"agent {s.agent_id}: {m.n_kf} keyframes, {m.n_feat} features, {st}")
    common, mstats = match_agents(maps, match)
    info["matching"] = mstats
    return maps, common, info


def truth_positions_in_root(result, maps, comp) -> np.ndarray:
    """True keyframe positions of the component's agents in the root agent's frame."""
    r = comp[0]
    T_r = result.truth[r].T_ownToWorld
    out = []
    for j in comp:
        tr = result.truth[j]
        idx = np.clip(np.searchsorted(tr.t, maps[j].t_kf - 1e-9), 0, len(tr.t) - 1)
        p = tr.p_IinG[idx]
        pw = p @ tr.T_ownToWorld[:3, :3].T + tr.T_ownToWorld[:3, 3]
        out.append((pw - T_r[:3, 3]) @ T_r[:3, :3])
    return np.concatenate(out)
