"""From an agent's sensor stream (zenvio.sensors.AgentSensors) to a single-map problem
(zenvio.hub.solver.problem.AgentMap): keyframes, feature tracks, triangulated inverse-depth points,
IMU preintegration, the first-keyframe prior, and robust outlier gating.

Initial keyframe states come from outside (``KeyframeInit``): the agent's estimator on
the same recording, or -- until that exists -- a stand-in that tests/bench build.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.agent.pipeline import AgentPipeline, imu_slices
from zenvio.geometry.camera import undistort
from zenvio.geometry.triangulation import intersect_rays, rays_in_G
from zenvio.hub.solver.bls import GaussNewtonOptions, solve_single_map
from zenvio.hub.solver.common_features import match_agents
from zenvio.hub.solver.imu_preint import preintegrate
from zenvio.hub.solver.problem import AgentMap, linearize_single
from zenvio.protocol.recording import read_sensors, recording_t0_ns
from zenvio.sensors import AgentSensors, ImuData, InitialState


@dataclass(frozen=True)
class IngestOptions:
    """keyframe_every: every n-th camera frame is a keyframe; min_observations: keyframes
    a track needs to become a feature; min/max_depth_m and min_parallax_deg gate the
    triangulation; init_gate_px: reprojection error (px) against the initial poses above
    which an observation is dropped before the first solve; gate_chi2: squared whitened reprojection error (2 dof) above which an
    observation is an outlier (99 %: 9.21)."""

    keyframe_every: int = 5
    min_observations: int = 3
    min_depth_m: float = 0.2
    max_depth_m: float = 40.0
    min_parallax_deg: float = 1.0
    gate_chi2: float = 9.21
    init_gate_px: float = 15.0

    def __post_init__(self) -> None:
        if self.keyframe_every < 1:
            raise ValueError("IngestOptions.keyframe_every: expected >= 1")
        if self.min_observations < 2:
            raise ValueError("IngestOptions.min_observations: expected >= 2")


@dataclass
class KeyframeInit:
    """Initial IMU states at the keyframe times: t (K,), R_ItoG (K,3,3), p_IinG, v_IinG,
    bg, ba (K,3)."""

    t: np.ndarray
    R_ItoG: np.ndarray
    p_IinG: np.ndarray
    v_IinG: np.ndarray
    bg: np.ndarray
    ba: np.ndarray


def keyframe_times(sensors: AgentSensors, options: IngestOptions | None = None) -> np.ndarray:
    """(K,) times of the keyframes the hub uses for this agent."""
    opts = options or IngestOptions()
    return np.array([f.t for f in sensors.frames[:: opts.keyframe_every]])


def _majority_descriptor(d: np.ndarray) -> np.ndarray:
    """(n, 32) uint8 -> (32,) bitwise majority vote (a robust 'median' descriptor)."""
    bits = np.unpackbits(d, axis=1)
    return np.packbits(bits.mean(axis=0) >= 0.5)


def _points_in_G(anchor, param, R_CtoG, p_CinG):
    """(F,3) points from anchor-camera inverse depth."""
    pc = np.column_stack([param[:, 0], param[:, 1], np.ones(len(param))]) / np.where(
        param[:, 2:3] == 0, 1e-9, param[:, 2:3])
    return np.einsum("nij,nj->ni", R_CtoG[anchor], pc) + p_CinG[anchor]


def _triangulate(feat, kf, z, active, n_feat, R_CtoG, p_CinG, opts):
    """Least-squares ray intersection per feature over its active observations
    (zenvio.geometry.triangulation), gated by parallax and depth.

    Returns anchor (F,) (first active keyframe), param (F,3) inverse depth, good (F,).
    """
    anchor = np.zeros(n_feat, int)
    param = np.zeros((n_feat, 3))
    good = np.zeros(n_feat, bool)
    idx = np.flatnonzero(active)
    order = idx[np.lexsort((kf[idx], feat[idx]))]
    if not len(order):
        return anchor, param, good
    fs, ks = feat[order], kf[order]
    starts = np.r_[0, np.flatnonzero(np.diff(fs)) + 1]
    counts = np.diff(np.r_[starts, len(fs)])
    d, c = rays_in_G(R_CtoG[ks], p_CinG[ks], z[order])
    x, ok, min_cos = intersect_rays(d, c, starts)
    ok &= (counts >= opts.min_observations) & (min_cos <= np.cos(np.deg2rad(opts.min_parallax_deg)))
    a = ks[starts]  # the anchor: each feature's first observing keyframe
    pC = np.einsum("nji,nj->ni", R_CtoG[a], x - p_CinG[a])
    ok &= (opts.min_depth_m < pC[:, 2]) & (pC[:, 2] < opts.max_depth_m)
    f = fs[starts][ok]
    anchor[f] = a[ok]
    param[f] = np.column_stack([pC[ok, 0] / pC[ok, 2], pC[ok, 1] / pC[ok, 2], 1.0 / pC[ok, 2]])
    good[f] = True
    return anchor, param, good


def build_agent_map(sensors: AgentSensors, init: KeyframeInit, options: IngestOptions | None = None) -> AgentMap:
    """Single-map problem of one agent (features triangulated from the initial poses)."""
    opts = options or IngestOptions()
    cal = sensors.calibration
    frames = sensors.frames[:: opts.keyframe_every]
    if len(frames) != len(init.t) or not np.allclose([f.t for f in frames], init.t, atol=1e-6):
        raise ValueError(f"agent {sensors.agent_id}: KeyframeInit times do not match keyframe_times()")
    of, ok, oz, od = [], [], [], []
    for k, f in enumerate(frames):
        if len(f.track_ids) == 0:
            continue
        und = undistort(cal.camera, f.uv)
        of.append(np.asarray(f.track_ids, np.int64))
        ok.append(np.full(len(f.track_ids), k))
        oz.append(und)
        od.append(f.descriptors)
    tid, kf, z, desc = np.concatenate(of), np.concatenate(ok), np.concatenate(oz), np.concatenate(od)
    uniq, feat, counts = np.unique(tid, return_inverse=True, return_counts=True)
    keep = counts[feat] >= opts.min_observations
    tid, kf, z, desc, feat = tid[keep], kf[keep], z[keep], desc[keep], feat[keep]
    _, feat = np.unique(feat, return_inverse=True)
    n_feat = feat.max() + 1 if len(feat) else 0
    # camera poses from the initial IMU poses
    R_CtoG = init.R_ItoG @ cal.R_CtoI
    p_CinG = init.p_IinG + init.R_ItoG @ cal.p_CinI
    fdesc = np.zeros((n_feat, desc.shape[1]), np.uint8)
    active = np.ones(len(feat), bool)
    for _pass in range(2):
        anchor, param, good = _triangulate(feat, kf, z, active, n_feat, R_CtoG, p_CinG, opts)
        # gate observations far from the triangulated point (outliers, wrong tracks)
        pG = _points_in_G(anchor, param, R_CtoG, p_CinG)
        pc = np.einsum("nji,nj->ni", R_CtoG[kf], pG[feat] - p_CinG[kf])
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(pc[:, :2] / pc[:, 2:3] - z, axis=1) * cal.camera.fx
        active &= good[feat] & (pc[:, 2] > 0) & (err < opts.init_gate_px)
    anchor, param, good = _triangulate(feat, kf, z, active, n_feat, R_CtoG, p_CinG, opts)
    order = np.argsort(feat, kind="stable")
    fs = feat[order]
    starts = np.r_[0, np.flatnonzero(np.diff(fs)) + 1, len(fs)]
    for s_, e_ in zip(starts[:-1], starts[1:]):
        fdesc[fs[s_]] = _majority_descriptor(desc[order[s_:e_]])
    feat = np.where(active, feat, -1)
    # drop untriangulated features and renumber
    remap = -np.ones(n_feat + 1, int)  # index -1 (gated observation) maps to -1
    remap[np.flatnonzero(good)] = np.arange(good.sum())
    sel = remap[feat] >= 0
    t_imu = sensors.imu.t
    pre = preintegrate(t_imu, sensors.imu.gyro, sensors.imu.accel, init.t, init.bg[:-1], init.ba[:-1],
                       cal.imu_noise)
    prior_cov = np.asarray(sensors.initial.covariance, float)
    prior_cov = 0.5 * (prior_cov + prior_cov.T) + 1e-12 * np.eye(15)
    return AgentMap(
        agent_id=sensors.agent_id, t_kf=init.t.copy(), R_ItoG=init.R_ItoG.copy(), p_IinG=init.p_IinG.copy(),
        v_IinG=init.v_IinG.copy(), bg=init.bg.copy(), ba=init.ba.copy(), feat_anchor=anchor[good],
        feat_param=param[good], obs_feat=remap[feat[sel]], obs_kf=kf[sel], obs_z=z[sel],
        sigma_z=cal.pixel_sigma / cal.camera.fx, R_CtoI=np.asarray(cal.R_CtoI, float),
        p_CinI=np.asarray(cal.p_CinI, float), pre=pre,
        prior_mean=(init.R_ItoG[0].copy(), init.p_IinG[0].copy(), init.v_IinG[0].copy(),
                    init.bg[0].copy(), init.ba[0].copy()),
        prior_cov=prior_cov, gravity=cal.gravity_mps2, feat_desc=fdesc[good],
    )


def drop_observations(m: AgentMap, keep_obs: np.ndarray, min_observations: int = 2) -> AgentMap:
    """Copy of m without the observations where keep_obs is False; features left with fewer
    than min_observations (or without their anchor observation) are removed."""
    m = m.copy()
    of, ok, oz = m.obs_feat[keep_obs], m.obs_kf[keep_obs], m.obs_z[keep_obs]
    cnt = np.bincount(of, minlength=m.n_feat)
    has_anchor = np.zeros(m.n_feat, bool)
    has_anchor[of[ok == m.feat_anchor[of]]] = True
    good = (cnt >= min_observations) & has_anchor
    remap = -np.ones(m.n_feat, int)
    remap[good] = np.arange(good.sum())
    sel = remap[of] >= 0
    m.obs_feat, m.obs_kf, m.obs_z = remap[of[sel]], ok[sel], oz[sel]
    m.feat_anchor, m.feat_param = m.feat_anchor[good], m.feat_param[good]
    if m.feat_desc is not None:
        m.feat_desc = m.feat_desc[good]
    return m


def robust_single_map(m: AgentMap, gn: GaussNewtonOptions | None = None,
                      options: IngestOptions | None = None, rounds: int = 2) -> tuple[AgentMap, dict]:
    """Single-map BLS with chi-square gating of outlier observations between rounds.

    Returns (estimate, {"outliers_removed": n, "features": F}). The returned map holds the
    gated measurements, so every later problem (CM and BLS) uses the same ones.
    """
    opts = options or IngestOptions()
    removed = 0
    for _ in range(rounds):
        m, _, _ = solve_single_map(m, gn)
        J, r = linearize_single(m)
        n_obs = len(m.obs_feat)
        rr = r[len(r) - 2 * n_obs:].reshape(-1, 2)
        bad = np.sum(rr * rr, axis=1) > opts.gate_chi2
        # also drop points that ended behind a camera
        if not bad.any():
            break
        removed += int(bad.sum())
        m = drop_observations(m, ~bad, 2)
    return m, {"outliers_removed": removed, "features": m.n_feat}


# ------------------------------------------------------------------ the whole problem

DEFAULT_VARIANT = "indp-slam"


def keyframe_init_from_estimator(sensors, variant: str = DEFAULT_VARIANT, ingest=None,
                                 estimator_options=None, progress=None):
    """Run the agent's own estimator (zenvio.agent.pipeline.AgentPipeline) over its stream and
    read its IMU state (R, p, v, bg, ba) after each keyframe's frame: the initial values
    of the single-map BLS (CM paper §V-A: each user's own estimate).

    Keyframes before the estimator is initialized (static start) are dropped: the
    returned sensors start at the first keyframe that has a state, and its prior
    covariance is the estimator's there. Returns (sensors, KeyframeInit, info).
    """
    opts = ingest or IngestOptions()
    frames = sensors.frames
    if len(frames) < 2 * opts.keyframe_every:
        raise ValueError(f"agent {sensors.agent_id}: only {len(frames)} camera frames; too short to merge")
    pipe = AgentPipeline(variant, sensors.calibration, sensors.initial, estimator_options)
    times = np.array([f.t for f in frames])
    states = {}
    t0 = time.perf_counter()
    for k, (imu, frame) in enumerate(zip(imu_slices(sensors.imu, times), frames)):
        pipe.process_frame(imu, frame)
        if k % opts.keyframe_every == 0 and pipe.estimator.initialized:
            states[k] = pipe.estimator.imu_state()
        if progress and (k + 1) % 500 == 0:
            progress(f"agent {sensors.agent_id}: estimator at frame {k + 1}/{len(frames)}")
    est_s = time.perf_counter() - t0
    if len(states) < 3:
        raise ValueError(f"agent {sensors.agent_id}: the {variant} estimator produced "
                         f"{len(states)} keyframe states (needs >= 3)")
    k0 = min(states)
    keep = sorted(states)
    if k0 > 0:  # trim to the first keyframe with an estimate (kept keyframes stay every n-th)
        R, p, v, bg, ba, cov = states[k0]
        t_start = frames[k0].t
        sel = sensors.imu.t >= frames[k0 - 1].t
        sensors = replace(
            sensors, frames=frames[k0:],
            imu=ImuData(sensors.imu.t[sel], sensors.imu.gyro[sel], sensors.imu.accel[sel]),
            initial=InitialState(t_start, Rotation.from_matrix(R).as_quat(), p, v, bg, ba, cov))
    st = [states[k] for k in keep]
    init = KeyframeInit(t=np.array([frames[k].t for k in keep]), R_ItoG=np.stack([x[0] for x in st]),
                        p_IinG=np.stack([x[1] for x in st]), v_IinG=np.stack([x[2] for x in st]),
                        bg=np.stack([x[3] for x in st]), ba=np.stack([x[4] for x in st]))
    return sensors, init, {"variant": variant, "estimator_s": est_s, "keyframes": len(keep),
                           "first_keyframe_frame": int(k0)}


def problem_from_sensors(sensors_list, variant: str = DEFAULT_VARIANT, ingest=None, match=None,
                         gn: GaussNewtonOptions | None = None, progress=None):
    """(maps, candidate common features, info) from every agent's sensor stream:
    estimator-initialized keyframes, tracks -> triangulated features, robust single-map
    BLS (zenvio.hub.batch.recording_problem), descriptor matching (zenvio.hub.solver.common_features)."""
    maps, info = [], {"agents": []}
    for s in sensors_list:
        s2, init, einfo = keyframe_init_from_estimator(s, variant, ingest, progress=progress)
        m = build_agent_map(s2, init, ingest)
        m, st = robust_single_map(m, gn, ingest)
        maps.append(m)
        info["agents"].append(dict(einfo, **st, agent_id=int(s.agent_id), observations=int(len(m.obs_feat))))
        if progress:
            progress(f"agent {s.agent_id}: {einfo['keyframes']} keyframes from {variant} "
                     f"({einfo['estimator_s']:.1f} s), {m.n_feat} features")
    common, mstats = match_agents(maps, match)
    info["matching"] = mstats
    # the source clock at the maps' t = 0 (their times are relative to it): outputs keep epoch time
    info["t0_ns"] = recording_t0_ns(list(sensors_list))
    return maps, common, info


def problem_from_recording(path, variant: str = DEFAULT_VARIANT, ingest=None, match=None,
                           gn: GaussNewtonOptions | None = None, progress=None):
    """problem_from_sensors on the sensor channels of a recording (`zenvio sim` MCAP)."""
    return problem_from_sensors(read_sensors(path), variant, ingest, match, gn, progress)
