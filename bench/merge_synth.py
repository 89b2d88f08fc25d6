"""Synthetic merge problems built straight into zenvio.hub.solver.problem.AgentMap (no simulator).

Agents walk circles (with wiggles) through one volume of random points, each in its own
gravity-aligned frame (random yaw + translation from the world). IMU is generated so that
zero-order-hold integration reproduces the true keyframe states exactly, then noise is
added. Initial values = perturbed ground truth, behind ``perturbed_initial`` (the one
function to swap for the agents' estimator output). Only tests/bench use this module.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenvio.geometry.so3 import exp_so3
from zenvio.hub.solver.imu_preint import preintegrate
from zenvio.hub.solver.problem import AgentMap, CommonFeatures
from zenvio.sensors import ImuNoise

G = 9.81


@dataclass
class SynthTruth:
    """World-frame truth: per agent R (K,3,3), p (K,3) in the AGENT's frame and the
    agent-to-world 4-dof (yaw_w (N,), t_w (N,3)); landmark positions (L,3) world."""

    R: list
    p: list
    yaw_w: np.ndarray
    t_w: np.ndarray
    landmarks: np.ndarray
    feat_landmark: list


def _rz(y):
    c, s = np.cos(y), np.sin(y)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def make_problem(
    seed: int, n_agents: int = 3, n_kf: int = 30, kf_dt: float = 0.5, imu_hz: float = 100.0,
    n_landmarks: int = 400, radius: float = 4.0, spread: float = 3.0, pixel_sigma: float = 1.0,
    focal: float = 400.0, max_range: float = 12.0, init_noise: float = 0.02,
    noise: ImuNoise | None = None, layout: str = "ring", center_dist: float = 0.0,
    floor_height: float = 4.0,
):
    """Returns (maps, common, truth, true_maps). common: all true cross-agent matches.

    layout "ring": all agents circle one volume (heavy overlap). "building": agent j
    circles around its own centre (center_dist from the origin, so neighbours overlap a
    little) and climbs or descends one floor half-way; landmarks lie in two floor slabs
    and a camera sees only its own floor's landmarks (floors occlude).
    """
    rng = np.random.default_rng(seed)
    noise = noise or ImuNoise()
    h = 1.0 / imu_hz
    steps = int(round(kf_dt * imu_hz))
    n_imu = steps * (n_kf - 1) + 1
    building = layout == "building"
    centers = np.zeros((n_agents, 2))
    if building:
        ang = 2 * np.pi * np.arange(n_agents) / n_agents
        centers = center_dist * np.column_stack([np.cos(ang), np.sin(ang)])
    ext = radius + spread + 4 + center_dist
    if building:  # landmarks in a band around each path ("corridor walls")
        per = n_landmarks // n_agents
        ang = rng.uniform(0, 2 * np.pi, (n_agents, per))
        off = rng.choice([-1, 1], (n_agents, per)) * rng.uniform(1.2, 1.2 + spread, (n_agents, per))
        rad = radius + off
        lm = np.column_stack([(centers[:, :1] + rad * np.cos(ang)).ravel(),
                              (centers[:, 1:] + rad * np.sin(ang)).ravel(), np.zeros(per * n_agents)])
    else:
        lm = rng.uniform([-ext, -ext, -1.5], [ext, ext, 3.0], size=(n_landmarks, 3))
    lm_floor = np.zeros(len(lm), int)
    if building:
        lm_floor = (rng.random(len(lm)) < 0.5).astype(int)
        lm[:, 2] = rng.uniform(-1.2, 2.0, len(lm)) + floor_height * lm_floor
    # keep landmarks off the paths and within range of some path
    d = np.stack([np.abs(np.linalg.norm(lm[:, :2] - c, axis=1) - radius) for c in centers])
    ok_lm = (d.min(axis=0) > 1.2) & (d.min(axis=0) < max_range)
    lm, lm_floor = lm[ok_lm], lm_floor[ok_lm]
    R_CtoI = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])  # camera looks along body x
    p_CinI = np.array([0.05, 0.0, 0.02])
    maps, true_maps, feat_lm = [], [], []
    yaw_w = rng.uniform(-np.pi, np.pi, n_agents)
    t_w = rng.uniform(-3, 3, (n_agents, 3)) * [1, 1, 0.2]
    yaw_w[0], t_w[0] = 0.0, 0.0
    Rt_list, pt_list = [], []
    for j in range(n_agents):
        speed = 1.0
        rate = speed / radius * (1 if j % 2 == 0 else -1)
        phase = 2 * np.pi * j / n_agents
        psi0 = phase + np.sign(rate) * np.pi / 2
        # world truth by ZOH integration of chosen IMU signals
        t = np.arange(n_imu) * h
        gyro = np.zeros((n_imu, 3))
        gyro[:, 2] = rate
        gyro[:, 0] = 0.15 * np.sin(1.3 * t + j)
        gyro[:, 1] = 0.1 * np.cos(0.9 * t + 2 * j)
        acc_b = np.zeros((n_imu, 3))
        R = _rz(psi0)
        z0 = 1.0 + (floor_height * (j % 2) if building else 0.3 * j)
        z1 = z0 + (floor_height * (1 - 2 * (j % 2)) if building else 0.0)
        T_run = (n_imu - 1) * h

        def z_target(tt, z0=z0, z1=z1, T_run=T_run):
            s_ = np.clip((tt - 0.5 * T_run) / 20.0 + 0.5, 0.0, 1.0)
            return z0 + (z1 - z0) * s_ * s_ * (3 - 2 * s_)

        p = np.array([centers[j, 0] + radius * np.cos(phase), centers[j, 1] + radius * np.sin(phase), z0])
        v = R @ np.array([speed, 0, 0])
        bg = rng.normal(scale=0.005, size=3)
        ba = rng.normal(scale=0.02, size=3)
        Rs, ps, vs = [R], [p], [v]
        g = np.array([0, 0, -G])
        for k in range(n_imu - 1):
            # steer: centripetal + small vertical wiggle, expressed in body
            a_w = np.cross([0, 0, rate], v) + [0, 0, 0.2 * np.sin(0.7 * t[k]) - 0.5 * (p[2] - z_target(t[k])) - 1.0 * v[2]]
            acc_b[k] = R.T @ (a_w - g)
            p = p + v * h + 0.5 * a_w * h * h
            v = v + a_w * h
            R = R @ exp_so3(gyro[k] * h)
            Rs.append(R), ps.append(p), vs.append(v)
        acc_b[-1] = acc_b[-2]
        Rs, ps, vs = np.array(Rs), np.array(ps), np.array(vs)
        meas_g = gyro + bg + rng.normal(scale=noise.gyro_white / np.sqrt(h), size=gyro.shape)
        meas_a = acc_b + ba + rng.normal(scale=noise.accel_white / np.sqrt(h), size=acc_b.shape)
        kfi = np.arange(n_kf) * steps
        # into the agent's own frame: x_own = Rz(yaw)ᵀ (x_w - t)
        Rw = _rz(yaw_w[j])
        R_own = Rw.T @ Rs[kfi]
        p_own = (ps[kfi] - t_w[j]) @ Rw
        v_own = vs[kfi] @ Rw
        lm_own = (lm - t_w[j]) @ Rw
        # observations
        of, ok, oz = [], [], []
        for k in range(n_kf):
            pI = (lm_own - p_own[k]) @ R_own[k]
            pC = (pI - p_CinI) @ R_CtoI
            z = pC[:, 2]
            uv = pC[:, :2] / np.where(z > 0.1, z, 1.0)[:, None]
            vis = (z > 0.5) & (np.linalg.norm(pC, axis=1) < max_range) & (np.abs(uv) < 0.7).all(1)
            if building:  # floors occlude: only the camera's floor is visible
                cam_floor = int(np.floor((ps[kfi[k], 2] + 1.0) / floor_height + 0.25))
                vis &= lm_floor == cam_floor
            idx = np.flatnonzero(vis)
            of.append(idx)
            ok.append(np.full(len(idx), k))
            oz.append(uv[idx] + rng.normal(scale=pixel_sigma / focal, size=(len(idx), 2)))
        of, ok, oz = np.concatenate(of), np.concatenate(ok), np.concatenate(oz)
        counts = np.bincount(of, minlength=len(lm))
        used = np.flatnonzero(counts >= 3)
        remap = -np.ones(len(lm), int)
        remap[used] = np.arange(len(used))
        keep = remap[of] >= 0
        of, ok, oz = remap[of[keep]], ok[keep], oz[keep]
        anchor = np.array([ok[of == f].min() for f in range(len(used))])
        pI = np.einsum("fji,fj->fi", R_own[anchor], lm_own[used] - p_own[anchor])
        pC = (pI - p_CinI) @ R_CtoI
        param = np.column_stack([pC[:, 0] / pC[:, 2], pC[:, 1] / pC[:, 2], 1 / pC[:, 2]])
        pre = preintegrate(t[: n_imu], meas_g, meas_a, t[kfi], np.zeros((n_kf - 1, 3)),
                           np.zeros((n_kf - 1, 3)), noise, midpoint=False)
        prior_cov = np.diag([1e-4] * 3 + [1e-3] * 3 + [1e-2] * 3 + [1e-2] * 3 + [1e-1] * 3) ** 2
        tm = AgentMap(
            agent_id=j, t_kf=t[kfi], R_ItoG=R_own, p_IinG=p_own, v_IinG=v_own,
            bg=np.tile(bg, (n_kf, 1)), ba=np.tile(ba, (n_kf, 1)), feat_anchor=anchor,
            feat_param=param, obs_feat=of, obs_kf=ok, obs_z=oz, sigma_z=pixel_sigma / focal,
            R_CtoI=R_CtoI, p_CinI=p_CinI, pre=pre,
            prior_mean=(R_own[0], p_own[0], v_own[0], bg * 0, ba * 0), prior_cov=prior_cov,
        )
        true_maps.append(tm)
        maps.append(perturbed_initial(tm, rng, init_noise))
        feat_lm.append(used)
        Rt_list.append(R_own)
        pt_list.append(p_own)
    # common features: the lowest agent observing a landmark is the representative
    rows = []
    owner = {}
    for j in range(n_agents):
        for f, l in enumerate(feat_lm[j]):
            if l in owner:
                rows.append((owner[l][0], owner[l][1], j, f))
            else:
                owner[l] = (j, f)
    arr = np.array(rows, int).reshape(-1, 4)
    common = CommonFeatures(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
    truth = SynthTruth(Rt_list, pt_list, yaw_w, t_w, lm, feat_lm)
    return maps, common, truth, true_maps


def perturbed_initial(true_map: AgentMap, rng: np.random.Generator, sigma: float) -> AgentMap:
    """Initial values: ground truth with noise (sigma m / rad-ish), keyframe 0 kept at the
    prior. The documented stand-in for the agents' own estimator output."""
    m = true_map.copy()
    K = m.n_kf
    d = rng.normal(scale=sigma, size=(K, 15)) * np.r_[[0.1] * 3, [1] * 3, [0.5] * 3, [0.01] * 3, [0.1] * 3]
    d[0] = 0
    m.retract_inplace(np.concatenate([d.ravel(), np.zeros(3 * m.n_feat)]))
    m.feat_param = m.feat_param * (1 + rng.normal(scale=sigma, size=m.feat_param.shape))
    return m


def truth_tau(truth: SynthTruth):
    """True transforms of each agent's frame into agent 0's (root) frame."""
    n = len(truth.yaw_w)
    yaw = truth.yaw_w - truth.yaw_w[0]
    Rz0 = _rz(truth.yaw_w[0])
    t = (truth.t_w - truth.t_w[0]) @ Rz0
    return yaw, t, n


if __name__ == "__main__":
    import argparse

    from zenvio.hub.batch.problem_files import save_problem

    ap = argparse.ArgumentParser(description="write a synthetic merge problem directory")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--kf", type=int, default=30)
    ap.add_argument("--landmarks", type=int, default=400)
    ap.add_argument("--layout", default="ring", choices=["ring", "building"])
    a = ap.parse_args()
    kw = dict(radius=15.0, center_dist=20.0) if a.layout == "building" else {}
    maps_, common_, _, _ = make_problem(a.seed, n_agents=a.agents, n_kf=a.kf, n_landmarks=a.landmarks,
                                        layout=a.layout, **kw)
    save_problem(a.out, maps_, common_)
    print(f"wrote {a.out}: {len(maps_)} agents, {len(common_)} matches")
