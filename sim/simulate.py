"""The multi-agent visual-inertial simulator: ``simulate(config, seed) -> SimResult``.

Per agent: a continuous-time spline trajectory (procedural or from a file), IMU samples
on a uniform grid (synthesized as exact spline derivatives plus Table-I noise, or a
real recording replayed: then the trajectory is the recorded ground truth itself,
interpolated, see zenvio.sim.trajectory.SampledTrajectory, the estimator gets the imu.real_*
noise and, for pose-only files, an honest bias prior, see _unknown_bias_prior), camera frames on the IMU grid (every rate/fps-th sample)
with tracks, noisy distorted pixels, ORB-like descriptors and outliers.

Time: every agent's first camera frame is at t = 0 + its start time (file
trajectories are rebased unless ``trajectory.keep_clocks``); the IMU stream starts at
the first frame and ends at the last. Truth is given at every IMU sample.

Random streams: the world and the trajectories come from ``layout_seed`` (so the
scenario stays frozen across Monte Carlo seeds, as in the papers' tables; -1 = use the
run seed); IMU noise, tracks, pixel noise, descriptors and the initial-state draw come
from the run seed. Same (config, seed) -> identical result.

Initial state (AgentSensors.initial): the true state at the first frame with prior
covariance diag(sigma_theta^2 I3, sigma_p^2 I3, sigma_v^2 I3, sigma_bg^2 I3, sigma_ba^2 I3)
(defaults 1e-4 rad, 1 mm, 1 cm/s, 1e-3 rad/s, 1e-2 m/s^2); ``init.perturb`` draws the
estimate from that covariance (left perturbation, zenvio.sensors).
"""
from __future__ import annotations

import dataclasses as dc
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from zenvio.geometry.camera import undistort_coarse
from zenvio.sensors import AgentSensors, Calibration, CameraFrame, ImuData, ImuNoise, InitialState
from zenvio.sim import camera_synthesis as camsim
from zenvio.sim import imu as imusim
from zenvio.sim import trajectory as tr
from zenvio.sim import world as worlds
from zenvio.sim.scenario import ScenarioConfig, validate
from zenvio.sim.types import AgentTruth, Landmarks


@dataclass
class SimResult:
    """Output of ``simulate``. ``obs_landmark_ids[k][j]`` (M,) int64 and
    ``obs_outlier[k][j]`` (M,) bool give, per agent k and frame j, the true landmark
    of each observation and whether it is an outlier (ground truth: sim/eval only)."""

    config: ScenarioConfig
    seed: int
    sensors: list[AgentSensors]
    truth: list[AgentTruth]
    landmarks: Landmarks
    obs_landmark_ids: list[list[np.ndarray]] = field(default_factory=list)
    obs_outlier: list[list[np.ndarray]] = field(default_factory=list)

    def track_landmarks(self) -> list[dict[int, int]]:
        """Per agent: local track id -> true landmark id of its first observation
        (ground truth, for scoring associations in tests and benchmarks)."""
        out = []
        for k, sensors in enumerate(self.sensors):
            ids: dict[int, int] = {}
            for j, frame in enumerate(sensors.frames):
                for tid, lm in zip(frame.track_ids.tolist(), self.obs_landmark_ids[k][j].tolist()):
                    ids.setdefault(tid, lm)
            out.append(ids)
        return out


@dataclass
class _Motion:
    """One agent's motion and sample grid on the simulation clock."""

    traj: tr.SplineTrajectory
    t_imu: np.ndarray
    frame_idx: np.ndarray
    imu_rate_hz: float
    real_gyro: np.ndarray | None = None
    real_accel: np.ndarray | None = None
    file_bg: np.ndarray | None = None
    file_ba: np.ndarray | None = None
    preroll_gyro: np.ndarray | None = None  # real IMU samples before the first frame (M, 3)


EDGE_MARGIN_S = 1.0  # skipped at both ends of a file trajectory's spline
PREROLL_S = 2.0  # real IMU before the first frame used for a static gyro-bias estimate


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, *stream])


def _grid(cfg: ScenarioConfig, start_s: float, end_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform IMU grid from start to end (both snapped to the grid) and frame indices."""
    rate = cfg.imu.rate_hz
    step = int(round(rate / cfg.camera.fps))
    i0 = int(np.ceil(start_s * rate - 1e-9))
    i1 = int(np.floor(end_s * rate + 1e-9))
    n_frames = (i1 - i0) // step + 1
    n = (n_frames - 1) * step + 1  # the IMU ends exactly at the last frame
    t = (i0 + np.arange(n)) / rate
    return t, np.arange(0, n, step)


def _file_motions(cfg: ScenarioConfig, R_CtoI, p_CinI) -> list[_Motion]:
    tcfg, icfg = cfg.trajectory, cfg.imu
    tracks = [tr.read_pose_file(f) for f in tcfg.files]
    imus = [imusim.read_euroc_imu(f) for f in icfg.files] if icfg.files else None
    # The first frame time (ns) of each agent: the trajectory start, or the first IMU
    # sample at or after it (frames lie on the IMU's own clock/grid).
    # Spline ends are less accurate (end conditions, smoothing): skip EDGE_MARGIN_S.
    # Real IMU: the camera follows the recorded ground truth itself (interpolated, no
    # spline ends to skip), so frames start at the first IMU sample inside the track.
    margin_ns = int(EDGE_MARGIN_S * 1e9) if imus is None else 0
    first_ns = []
    for k, track in enumerate(tracks):
        if track.t_ns[-1] - track.t_ns[0] <= 2 * margin_ns + 1e9:
            raise ValueError(f"{track.path}: trajectory too short ({(track.t_ns[-1] - track.t_ns[0]) * 1e-9:.2f} s), "
                             f"need > {2 * margin_ns * 1e-9 + 1:.0f} s")
        if imus is None:
            first_ns.append(int(track.t_ns[0]) + margin_ns)
        else:
            imu = imus[k]
            j = int(np.searchsorted(imu.t_ns, track.t_ns[0] + margin_ns))
            if j == 0 and imu.t_ns[0] > track.t_ns[0] + margin_ns + int(1.5e9 / imu.rate_hz):
                raise ValueError(
                    f"{imu.path}: IMU starts at {imu.t_ns[0] * 1e-9:.3f} s, after the trajectory "
                    f"{track.path} starts ({track.t_ns[0] * 1e-9:.3f} s): it does not cover the trajectory")
            if j >= len(imu.t_ns):
                raise ValueError(f"{imu.path}: IMU ends before the trajectory {track.path} starts")
            first_ns.append(int(imu.t_ns[j]))
    common = min(first_ns)
    motions = []
    for k, track in enumerate(tracks):
        offset = common if tcfg.keep_clocks else first_ns[k]
        if imus is None:
            traj = tr.fit_track(track, tcfg.knot_spacing_s, offset)
        else:
            # The real IMU measured the recorded motion, not a smoothed one (see
            # SampledTrajectory): camera poses and truth come from the samples themselves.
            traj = tr.sample_track(track, offset)
        start = (first_ns[k] - offset) * 1e-9
        end = min(traj.t_end - (EDGE_MARGIN_S if imus is None else 0.0), start + cfg.duration_s)
        if imus is None:
            t, fidx = _grid(cfg, start, end)
            motions.append(_Motion(traj, t, fidx, cfg.imu.rate_hz))
        else:
            imu = imus[k]
            t_all = (imu.t_ns - offset) * 1e-9
            tol = 1.5 / imu.rate_hz
            if t_all[-1] < end - tol:
                raise ValueError(
                    f"{imu.path}: IMU ends {end - t_all[-1]:.3f} s before the needed span of trajectory "
                    f"{track.path} ([{start:.3f}, {end:.3f}] s after rebasing): it does not cover the trajectory")
            sel = np.flatnonzero((t_all >= start - 1e-12) & (t_all <= end + 1e-12))
            step = max(1, int(round(imu.rate_hz / cfg.camera.real_imu_fps)))
            n = ((len(sel) - 1) // step) * step + 1
            sel = sel[:n]
            # Times from integer ns so they survive the recording round trip exactly.
            t = (imu.t_ns[sel] - offset) / 1e9
            m = _Motion(traj, t, np.arange(0, n, step), imu.rate_hz,
                        imu.gyro[sel].copy(), imu.accel[sel].copy())
            pre = np.flatnonzero((t_all < start - 1e-12) & (t_all >= start - PREROLL_S))
            m.preroll_gyro = imu.gyro[pre].copy()
            if track.bg is not None:
                tt = (track.t_ns - offset) / 1e9
                m.file_bg = np.column_stack([np.interp(t, tt, track.bg[:, i]) for i in range(3)])
                m.file_ba = np.column_stack([np.interp(t, tt, track.ba[:, i]) for i in range(3)])
            motions.append(m)
    return motions


def _unknown_bias_prior(preroll_gyro: np.ndarray | None, n) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(bg0, ba0, sigma_bg, sigma_ba) for a real IMU whose biases the file does not give.

    If the device sat still over the pre-roll (>= 0.5 s of IMU before the first frame,
    per-axis gyro std <= n.real_static_gyro_std), the gyro bias is its mean gyro (the
    static initialisation of a real device); else 0 with a wide prior. The accelerometer
    bias is not separable from gravity at rest without the attitude: 0, wide prior.
    """
    if (preroll_gyro is not None and len(preroll_gyro) >= 100
            and np.all(preroll_gyro.std(axis=0) <= n.real_static_gyro_std)):
        bg0, s_bg = preroll_gyro.mean(axis=0), max(n.sigma_bg, n.real_static_sigma_bg)
    else:
        bg0, s_bg = np.zeros(3), n.real_unknown_sigma_bg
    return bg0, np.zeros(3), s_bg, n.real_unknown_sigma_ba


def _start_times(cfg: ScenarioConfig) -> list[float]:
    a = cfg.agents
    return list(a.start_times_s) if a.start_times_s else [0.0] * a.count


def _room_loop(rng: np.random.Generator, height: float, length_m: float) -> np.ndarray:
    """Default procedural path for a `room` scenario without files: a wobbly closed
    loop (random start and direction), repeated so the walker never turns back."""
    ang = rng.uniform(0, 2 * np.pi) + rng.choice([-1.0, 1.0]) * np.linspace(0, 2 * np.pi, 13)[:-1]
    r = 3.0 + rng.uniform(-0.8, 0.8, len(ang))
    loop = np.column_stack([r * np.cos(ang) * 1.3, r * np.sin(ang), np.full(len(ang), height)])
    per = float(np.sum(np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1)))
    reps = int(np.ceil(length_m / per)) + 1
    return np.vstack([loop] * reps + [loop[:1]])


def _dense_enough_room(cfg: ScenarioConfig, rng_w: np.random.Generator, motions: list[_Motion],
                       paths: list[np.ndarray], R_CtoI: np.ndarray, p_CinI: np.ndarray) -> worlds.World:
    """Room world whose density gives the tracked-feature count (ARCHITECTURE.md "Scenarios").

    Builds with the configured densities, counts visible landmarks on ~40 sample
    frames, and rebuilds with scaled densities (at most twice, up to 4x each) while
    the 10th percentile is below twice camera.max_features.
    """

    w = cfg.world
    samples = []
    for m in motions:
        t = m.t_imu[m.frame_idx][:: max(1, len(m.frame_idx) // max(1, 40 // len(motions)))]
        R = m.traj.rotation(t).as_matrix()
        samples += [(Ri @ R_CtoI, pi + Ri @ p_CinI) for Ri, pi in zip(R, m.traj.position(t))]
    need = 2 * cfg.camera.max_features
    for _ in range(3):
        world = worlds.build_room(rng_w, w, cfg.descriptors, paths)
        sim = camsim.CameraSim(cfg.camera, world)
        p10 = np.percentile([len(sim.visible(R, p)[0]) for R, p in samples], 10)
        if p10 >= need:
            break
        f = float(np.clip(need / max(p10, 1.0), 1.5, 4.0))
        w = dc.replace(w, wall_density=w.wall_density * f, clutter_density=w.clutter_density * f)
    return world


def build_scene(cfg: ScenarioConfig, layout_seed: int):
    """World and per-agent motions for a scenario (deterministic in layout_seed)."""
    c = cfg.camera
    R_CtoI, p_CinI = np.asarray(c.R_CtoI, float), np.asarray(c.p_CinI, float)
    w = cfg.world
    rng_w = _rng(layout_seed, 0)
    starts = _start_times(cfg)
    motions: list[_Motion] = []
    world = None
    if cfg.trajectory.kind == "file":
        motions = _file_motions(cfg, R_CtoI, p_CinI)
    if w.kind == "ar_table":
        world = worlds.build_ar_table(rng_w, w, cfg.descriptors)
        if not motions:
            half = np.asarray(w.table_size_m) / 2
            r_max = 0.5 * min(w.room_size_m[0], w.room_size_m[1]) - 0.6
            radius = (min(cfg.trajectory.radius_m[0], r_max), min(cfg.trajectory.radius_m[1], r_max))
            for k in range(cfg.agents.count):
                t, fidx = _grid(cfg, starts[k], cfg.duration_s)
                traj = tr.table_orbit(_rng(layout_seed, 1, k), t[0], t[-1], np.zeros(3), half, radius,
                                      cfg.trajectory.speed_mps, cfg.trajectory.height_m,
                                      cfg.trajectory.look_jitter_deg, R_CtoI, p_CinI)
                motions.append(_Motion(traj, t, fidx, cfg.imu.rate_hz))
    elif w.kind == "building":
        world, lay = worlds.build_building(rng_w, w, cfg.descriptors)
        if not motions:
            for k in range(cfg.agents.count):
                t, fidx = _grid(cfg, starts[k], cfg.duration_s)
                rng_k = _rng(layout_seed, 1, k)
                length = cfg.trajectory.speed_mps * (t[-1] - t[0] + 4.0) * 1.3 + 5.0
                way = worlds.building_route(rng_k, lay, k, cfg.agents.count, length, cfg.trajectory.height_m)
                traj = tr.walk_path(rng_k, t[0], t[-1], way, cfg.trajectory.speed_mps,
                                    cfg.trajectory.look_jitter_deg, R_CtoI, p_CinI)
                motions.append(_Motion(traj, t, fidx, cfg.imu.rate_hz))
    else:  # room
        if not motions:
            for k in range(cfg.agents.count):
                t, fidx = _grid(cfg, starts[k], cfg.duration_s)
                rng_k = _rng(layout_seed, 1, k)
                length = cfg.trajectory.speed_mps * (t[-1] - t[0] + 4.0) * 1.5 + 5.0
                traj = tr.walk_path(rng_k, t[0], t[-1], _room_loop(rng_k, cfg.trajectory.height_m, length),
                                    cfg.trajectory.speed_mps, cfg.trajectory.look_jitter_deg, R_CtoI, p_CinI)
                motions.append(_Motion(traj, t, fidx, cfg.imu.rate_hz))
        paths = [m.traj.position(m.t_imu[:: max(1, len(m.t_imu) // 2000)]) for m in motions]
        world = _dense_enough_room(cfg, rng_w, motions, paths, R_CtoI, p_CinI)
    if w.landmarks == "openvins":
        world = worlds.World(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool),
                                 np.zeros((0, 32), np.uint8), np.zeros(0), world.occluders,
                             world.bounds_lo, world.bounds_hi)
    return world, motions


def _own_frame(q_ItoG0: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """T_ownToWorld: the first pose with roll/pitch removed (yaw + position kept)."""
    R = Rotation.from_quat(q_ItoG0).as_matrix()
    yaw = np.arctan2(R[1, 0], R[0, 0])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = p0
    return T


def _spawn_openvins_inplace(world: worlds.World, sim: camsim.CameraSim, rng: np.random.Generator,
                            R_CtoG: np.ndarray, p_CinG: np.ndarray, n: int, cfg: ScenarioConfig) -> None:
    """OpenVINS-style: n new points at spawn_range_m along rays through random pixels."""

    c = cfg.camera
    b = c.border_px + 1
    px = rng.uniform([b, b], [c.width - 1 - b, c.height - 1 - b], size=(n, 2))
    und = undistort_coarse(sim.cam, px)
    ray = np.column_stack([und, np.ones(n)])
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    dist = rng.uniform(cfg.world.spawn_range_m[0], cfg.world.spawn_range_m[1], n)
    p = p_CinG + (ray * dist[:, None]) @ R_CtoG.T
    to_cam = p_CinG - p
    world.extend_inplace(p, to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True), dist,
                         np.zeros(n, bool), worlds.make_descriptors(rng, n, cfg.descriptors),
                         rng.random(n))


def simulate(config: ScenarioConfig, seed: int,
             progress: Callable[[str], None] | None = None) -> SimResult:
    """Simulate every agent of ``config`` with run seed ``seed`` (deterministic)."""
    validate(config, config.source or config.name)
    cfg = config
    layout_seed = cfg.layout_seed if cfg.layout_seed >= 0 else seed
    world, motions = build_scene(cfg, layout_seed)
    c = cfg.camera
    R_CtoI, p_CinI = np.asarray(c.R_CtoI, float), np.asarray(c.p_CinI, float)
    noise = ImuNoise(cfg.imu.gyro_white, cfg.imu.gyro_walk, cfg.imu.accel_white, cfg.imu.accel_walk)
    sim = camsim.CameraSim(c, world)
    sensors, truths, obs_ids, obs_out = [], [], [], []
    for k, m in enumerate(motions):
        if progress:
            progress(f"agent {k}: {len(m.frame_idx)} frames, {len(m.t_imu)} IMU samples")
        traj = m.traj
        # --- IMU and truth at every IMU sample.
        R_all = traj.rotation(m.t_imu)
        q_all = R_all.as_quat()
        p_all = traj.position(m.t_imu)
        v_all = traj.velocity(m.t_imu)
        if m.real_gyro is None:
            syn = imusim.synthesize(traj, m.t_imu, cfg.imu, _rng(seed, 2, k))
            gyro, accel, bg, ba = syn.gyro, syn.accel, syn.bg, syn.ba
        else:
            gyro, accel = m.real_gyro, m.real_accel
            n = len(m.t_imu)
            bg = m.file_bg if m.file_bg is not None else np.zeros((n, 3))
            ba = m.file_ba if m.file_ba is not None else np.zeros((n, 3))
        # --- Camera.
        rng_c = _rng(seed, 3, k)
        # Own streams: pixel noise and outlier pixels on/off leave the tracks unchanged.
        rng_px, rng_out = _rng(seed, 5, k), _rng(seed, 6, k)
        tracks = camsim.TrackModel(c, rng_c, world)
        R_ItoG_f = R_all[m.frame_idx].as_matrix()
        R_CtoG_f = R_ItoG_f @ R_CtoI
        p_CinG_f = p_all[m.frame_idx] + R_ItoG_f @ p_CinI
        frames, ids_k, out_k = [], [], []
        batch = None
        if cfg.world.landmarks != "openvins" and world.storey is None:
            # Static world: all frames' visibility at once.
            batch = sim.visible_batch(R_CtoG_f, p_CinG_f)
        quarter = max(1, len(m.frame_idx) // 4)
        for j, fi in enumerate(m.frame_idx):
            if progress and j and j % quarter == 0 and len(m.frame_idx) > 2000:
                progress(f"agent {k}: frame {j}/{len(m.frame_idx)}")
            if cfg.world.landmarks == "openvins":
                idx, uv, _ = sim.visible(R_CtoG_f[j], p_CinG_f[j])
                if len(idx) < c.max_features:
                    _spawn_openvins_inplace(world, sim, rng_c, R_CtoG_f[j], p_CinG_f[j],
                                            c.max_features - len(idx), cfg)
                    idx, uv, _ = sim.visible(R_CtoG_f[j], p_CinG_f[j])
                lm, tid = tracks.step(idx)
            else:
                # Occlusion tested lazily on what would be observed (same result, faster).
                if batch is not None:
                    idx, uv = batch[j]
                else:
                    idx, uv, _ = sim.visible(R_CtoG_f[j], p_CinG_f[j], occlusion=False)
                pc = p_CinG_f[j]
                lm, tid = tracks.step(idx, lambda ii, pc=pc: sim.unblocked(pc, ii))
            uv_obs = uv[np.searchsorted(idx, lm)].copy()
            if c.noise and c.pixel_sigma > 0:
                uv_obs += rng_px.normal(0.0, c.pixel_sigma, uv_obs.shape)
            out = rng_c.random(len(lm)) < cfg.descriptors.outlier_rate
            if np.any(out):
                uv_obs[out] = rng_out.uniform([0, 0], [c.width - 1, c.height - 1], size=(int(out.sum()), 2))
            desc = camsim.observe_descriptors(rng_c, world, lm, p_CinG_f[j], cfg.descriptors)
            frames.append(CameraFrame(float(m.t_imu[fi]), tid, uv_obs, desc))
            ids_k.append(lm)
            out_k.append(out)
        # --- Frame mode.
        T = np.eye(4)
        if cfg.frames == "own":
            T = _own_frame(q_all[0], p_all[0])
            R_wo = T[:3, :3]
            p_all = (p_all - T[:3, 3]) @ R_wo
            v_all = v_all @ R_wo
            q_all = (Rotation.from_matrix(R_wo.T) * R_all).as_quat()
        truth = AgentTruth(k, m.t_imu.copy(), q_all, p_all, v_all, bg, ba, T)
        # --- Initial state.
        n = cfg.init
        sig = np.repeat([n.sigma_theta, n.sigma_p, n.sigma_v, n.sigma_bg, n.sigma_ba], 3)
        P0 = np.diag(sig**2)
        q0, p0, v0, bg0, ba0 = q_all[0].copy(), p_all[0].copy(), v_all[0].copy(), bg[0].copy(), ba[0].copy()
        if m.real_gyro is not None and m.file_bg is None:
            # Real IMU, biases unknown (pose-only ground truth): an honest prior, not a
            # true value we do not have.
            bg0, ba0, s_bg, s_ba = _unknown_bias_prior(m.preroll_gyro, n)
            sig[9:12], sig[12:15] = s_bg, s_ba
            P0 = np.diag(sig**2)
        if n.perturb:
            d = _rng(seed, 4, k).normal(0.0, sig)
            q0 = (Rotation.from_rotvec(d[0:3]) * Rotation.from_quat(q0)).as_quat()
            p0, v0, bg0, ba0 = p0 + d[3:6], v0 + d[6:9], bg0 + d[9:12], ba0 + d[12:15]
        init = InitialState(float(m.t_imu[0]), q0, p0, v0, bg0, ba0, P0)
        ic = cfg.imu
        noise_k = noise if m.real_gyro is None else ImuNoise(ic.real_gyro_white, ic.real_gyro_walk,
                                                              ic.real_accel_white, ic.real_accel_walk)
        calib = Calibration(
            camera=sim.cam, R_CtoI=R_CtoI.copy(), p_CinI=p_CinI.copy(), imu_noise=noise_k,
            pixel_sigma=c.pixel_sigma, imu_rate_hz=float(m.imu_rate_hz),
            camera_rate_hz=float(m.imu_rate_hz / (m.frame_idx[1] - m.frame_idx[0]) if len(m.frame_idx) > 1 else c.fps),
            gravity_mps2=cfg.imu.gravity_mps2,
        )
        imu = ImuData(m.t_imu.copy(), np.ascontiguousarray(gyro), np.ascontiguousarray(accel))
        sensors.append(AgentSensors(k, calib, init, imu, frames, cfg.frames))
        truths.append(truth)
        obs_ids.append(ids_k)
        obs_out.append(out_k)
    landmarks = Landmarks(world.ids, world.p_FinW.copy())
    return SimResult(cfg, seed, sensors, truths, landmarks, obs_ids, obs_out)
