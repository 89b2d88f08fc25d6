"""The per-device estimator: MSCKF VIO with FEJ SLAM features (CI-VIO §III, §IV-A/B).

Frame pipeline (OpenVINS order): propagate to the camera time (batched, eqs 8-11) ->
clone -> MSCKF update with tracks that were lost or reach the oldest clone (eqs 15-17)
-> FEJ SLAM update -> delayed SLAM initialization -> marginalize lost SLAM features and
the oldest clone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.dynamic_init import DynamicInitConfig, dynamic_initialize
from zenvio.agent.estimator.options import EstimatorOptions
from zenvio.agent.estimator.propagator import imu_segment, integrate
from zenvio.agent.estimator.slam_init import slam_initialize_inplace
from zenvio.agent.estimator.static_init import static_initialize
from zenvio.agent.estimator.updaters import Track, chi2_threshold, msckf_update_inplace, slam_update_inplace
from zenvio.agent.estimator.whitening import whitening
from zenvio.geometry.camera import undistort
from zenvio.geometry.so3 import quat_to_rot, rot_to_quat
from zenvio.sensors import Calibration, CameraFrame, InitialState


@dataclass
class FrameResult:
    """What one camera frame cost and did.

    propagate_s / update_s: wall time (s); msckf_used: MSCKF features in the update;
    slam_in_state: SLAM features after the frame; rejected_chi2: features gated out;
    slam_initialized / slam_marginalized: counts this frame; outlier_observations: single observations
    dropped by the per-observation gate before triangulation; zupt: a zero-velocity
    update was applied; initialized: the filter is
    running (False while waiting for a static interval or a window in motion);
    init_method: "static" or "dynamic" on the frame the filter started at ("" otherwise).
    """

    t: float
    propagate_s: float = 0.0
    update_s: float = 0.0
    msckf_used: int = 0
    slam_in_state: int = 0
    rejected_chi2: int = 0
    slam_initialized: int = 0
    slam_marginalized: int = 0
    triangulation_failed: int = 0
    outlier_observations: int = 0
    zupt: bool = False
    initialized: bool = True
    init_method: str = ""

    @property
    def total_s(self) -> float:
        return self.propagate_s + self.update_s


@dataclass
class _ImuBuffer:
    t: list = field(default_factory=list)
    g: list = field(default_factory=list)
    a: list = field(default_factory=list)
    _arr: tuple | None = None

    def append(self, t, g, a):
        self.t.append(np.atleast_1d(np.asarray(t, float)))
        self.g.append(np.atleast_2d(np.asarray(g, float)))
        self.a.append(np.atleast_2d(np.asarray(a, float)))
        self._arr = None

    def arrays(self):
        if self._arr is None:
            if self.t:
                t = np.concatenate(self.t)
                g = np.concatenate(self.g)
                a = np.concatenate(self.a)
            else:
                t, g, a = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
            self.t, self.g, self.a = [t], [g], [a]
            self._arr = (t, g, a)
        return self._arr

    def trim(self, t_keep: float):
        """Drop samples before the last one at or before t_keep."""
        t, g, a = self.arrays()
        i = max(int(np.searchsorted(t, t_keep, side="right")) - 1, 0)
        if i > 0:
            self.t, self.g, self.a = [t[i:]], [g[i:]], [a[i:]]
            self._arr = None


class Estimator:
    """MSCKF + FEJ SLAM estimator of one device (see module docstring)."""

    def __init__(self, calibration: Calibration, initial: InitialState | None,
                 options: EstimatorOptions | None = None, use_vision: bool = True,
                 max_slam: int | None = None):
        self.calib = calibration
        self.opts = options or EstimatorOptions()
        if self.opts.calib_intrinsics and calibration.camera.model != "radtan":
            raise ValueError(f"estimator option calib_intrinsics: online intrinsics calibration supports the "
                             f"radtan camera model only, not {calibration.camera.model!r}")
        self.use_vision = use_vision
        self.max_slam = self.opts.max_slam if max_slam is None else max_slam
        self.gravity = np.array([0.0, 0.0, -calibration.gravity_mps2])
        self.imu = _ImuBuffer()
        self.tracks: dict[int, Track] = {}
        self.st: sh.State | None = None
        self._last_imu_t = -np.inf
        self._last_w = np.zeros(3)
        # Optional hook (centralized fusion): callable(msckf: dict[track id, Track], stats)
        # -> dict, called with this frame's MSCKF tracks while every clone is in the state;
        # it may update with some of them itself and returns the ones left for the own
        # MSCKF update. None (default): unchanged single-agent behaviour.
        self.msckf_hook = None
        # Before initialization (init_mode dynamic / auto): the recent frames' bearings,
        # [(t_cam, track ids (M,), xn (M, 2))] over dynamic_window_s, and what the last
        # attempt said (init_attempts, last_init_reason, init_info: dynamic_init's diagnostics).
        self._pre_frames: list = []
        self.init_attempts = 0
        self.last_init_reason = ""
        self.init_info: dict = {}
        self.init_state: tuple | None = None
        if self.opts.init_mode == "given":
            if initial is None:
                raise ValueError("init_mode 'given' needs an InitialState, and this source has none (a dataset, or "
                                 "a recording without /init): use init_mode 'static' to start from the IMU at "
                                 "rest, the default when no options are given")
            self._init_from(initial.t, quat_to_rot(initial.q_ItoG), initial.p_IinG,
                            initial.v_IinG, initial.bg, initial.ba, initial.covariance)

    # ------------------------------------------------------------------ init
    def _init_from(self, t, R, p, v, bg, ba, cov):
        o = self.opts
        # what the filter started from (t, R_ItoG, p, v, bg, ba, cov15), for evaluation
        self.init_state = (float(t), np.array(R, float), np.array(p, float), np.array(v, float),
                           np.array(bg, float), np.array(ba, float), np.array(cov, float))
        self.st = sh.make_state(t, R, p, v, bg, ba, cov, self.calib.R_CtoI, self.calib.p_CinI,
                                self.calib.time_offset_s, o.calib_extrinsics,
                                o.calib_time_offset, o.sigma_extrinsic_rot_rad,
                                o.sigma_extrinsic_pos_m, o.sigma_time_offset_s,
                                o.calib_intrinsics, self.calib.camera, o.sigma_intrinsics,
                                self.calib.pixel_sigma)

    @property
    def initialized(self) -> bool:
        return self.st is not None

    # ------------------------------------------------------------------ input
    def feed_imu(self, t: float, gyro, accel) -> None:
        """One IMU sample (time order): gyro (3,) rad/s, accel (3,) m/s^2."""
        if t < self._last_imu_t:
            raise ValueError(f"IMU sample at t={t} is older than the previous one")
        self._last_imu_t = float(t)
        self.imu.append(t, gyro, accel)

    def feed_imu_batch(self, t, gyro, accel) -> None:
        """Many IMU samples at once: t (N,), gyro (N,3), accel (N,3)."""
        t = np.asarray(t, float)
        if len(t) == 0:
            return
        if t[0] < self._last_imu_t or np.any(np.diff(t) < 0):
            raise ValueError("IMU batch is not in time order")
        self._last_imu_t = float(t[-1])
        self.imu.append(t, gyro, accel)

    # ------------------------------------------------------------------ propagation
    def _propagate_to(self, t1: float) -> None:
        st = self.st
        if t1 <= st.t:
            return
        tb, gb, ab = self.imu.arrays()
        if len(tb) < 1 or tb[0] > st.t + 1e-9:
            raise ValueError(f"IMU data does not cover [{st.t:.6f}, {t1:.6f}] s")
        if tb[-1] < t1:
            # A positive camera-IMU time offset asks for a few ms past the newest sample:
            # hold the last reading (bounded so a missing IMU stream is still an error).
            if t1 - tb[-1] > 0.05:
                raise ValueError(f"IMU data ends at {tb[-1]:.6f} s, frame needs {t1:.6f} s")
            tb = np.append(tb, t1)
            gb = np.vstack([gb, gb[-1:]])
            ab = np.vstack([ab, ab[-1:]])
        dt, g, a = imu_segment(tb, gb, ab, st.t, t1)
        imu = st.imu
        fej = self.opts.use_fej
        R, p, v, Phi, Q = integrate(imu.R_ItoG, imu.p_IinG, imu.v_IinG, imu.bg, imu.ba, dt, g, a,
                                    self.gravity, self.calib.imu_noise,
                                    imu.p_fej if fej else None, imu.v_fej if fej else None)
        sh.propagate_covariance_inplace(st, Phi, Q)
        imu.R_ItoG, imu.p_IinG, imu.v_IinG = R, p, v
        imu.set_fej()
        st.t = t1
        self._last_w = g[-1] - imu.bg
        self.imu.trim(min(t1, self.imu.arrays()[0][-1]))

    # ------------------------------------------------------------------ frames
    def feed_frame(self, frame: CameraFrame) -> FrameResult:
        """Process one camera frame (all IMU samples up to frame.t already fed)."""
        res = FrameResult(t=float(frame.t))
        t0 = time.perf_counter()
        if self.st is None:
            method = self._try_init(frame)
            if not method:
                res.initialized = False
                res.propagate_s = time.perf_counter() - t0
                return res
            res.init_method = method
        st = self.st
        t_cam = float(frame.t) + st.time_offset
        if st.clones and t_cam <= next(reversed(st.clones)):
            raise ValueError(f"camera frame at t={frame.t:.6f} s is not after the previous frame")
        self._propagate_to(t_cam)
        t1 = time.perf_counter()
        res.propagate_s = t1 - t0
        if not self.use_vision:
            return res
        omega_G = st.imu.R_ItoG @ self._last_w
        sh.augment_clone_inplace(st, t_cam, omega_G)
        self._process_observations(frame, t_cam, res)
        res.slam_in_state = len(st.slam)
        res.update_s = time.perf_counter() - t1
        return res

    def _process_observations(self, frame: CameraFrame, t_cam: float, res: FrameResult):
        st, o = self.st, self.opts
        stats = {"rejected_chi2": 0, "triangulation_failed": 0}
        intr = st.intr_var is not None
        cam = st.camera if intr else self.calib.camera
        ids = np.asarray(frame.track_ids, dtype=np.int64)
        if len(ids):
            uv = np.asarray(frame.uv, float)
            xn = undistort(cam, uv)
            W = whitening(cam, xn, self.calib.pixel_sigma)
        seen = set()
        slam_obs: dict[int, Track] = {}
        tracks, slam = self.tracks, st.slam
        if len(ids):
            # Row views as the per-row indexing xn[k] gives them, made in one C loop.
            xn_rows, W_rows, uv_rows = list(xn), list(W), (list(uv) if intr else None)
        for k, tid in enumerate(ids.tolist()):
            if tid in seen:
                continue
            seen.add(tid)
            if tid in slam:
                slam_obs[tid] = Track([t_cam], [xn_rows[k]], [W_rows[k]], [uv_rows[k]] if intr else None)
                continue
            tr = tracks.get(tid)
            if tr is None:
                tr = tracks[tid] = Track([], [], [], [] if intr else None)
            tr.times.append(t_cam)
            tr.xn.append(xn_rows[k])
            tr.W.append(W_rows[k])
            if intr:
                tr.uv.append(uv_rows[k])

        if o.zupt:
            self._zero_velocity_update(res, stats)

        # MSCKF candidates: lost tracks, and tracks reaching the clone about to leave.
        lost = {tid: tr for tid, tr in self.tracks.items() if tid not in seen}
        marg_time = None
        clone_times = list(st.clones.keys())
        if len(clone_times) > o.num_clones:
            marg_time = clone_times[0]
        full = {}
        if marg_time is not None:
            full = {tid: tr for tid, tr in self.tracks.items()
                    if tid in seen and tr.times[0] == marg_time}
        slam_cand = {}
        if self.max_slam > 0:
            free = self.max_slam - len(st.slam)
            long_ = sorted((tid for tid, tr in full.items()
                            if len(tr.times) >= o.slam_track_length),
                           key=lambda i: -len(full[i].times))
            for tid in long_[:max(free, 0)]:
                slam_cand[tid] = full.pop(tid)
        msckf = {tid: tr for tid, tr in lost.items() if len(tr.times) >= o.min_track_length}
        msckf.update({tid: tr for tid, tr in full.items() if len(tr.times) >= o.min_track_length})
        if len(msckf) > o.max_msckf_per_update:
            keep = sorted(msckf, key=lambda i: -len(msckf[i].times))[:o.max_msckf_per_update]
            msckf = {i: msckf[i] for i in keep}
        if intr:
            self._refresh_tracks_inplace(msckf)
        if self.msckf_hook is not None and msckf:
            msckf = self.msckf_hook(msckf, stats)
        res.msckf_used = len(msckf_update_inplace(st, msckf, o, stats))
        for tid in lost:
            self.tracks.pop(tid, None)
        for tid in full:
            self.tracks.pop(tid, None)

        # SLAM update (FEJ), then delayed initialization.
        if slam_obs:
            if intr:
                self._refresh_tracks_inplace(slam_obs)
            rejected = set(slam_update_inplace(st, slam_obs, o, stats))
            for tid in slam_obs:
                f = st.slam[tid]
                f.last_seen = t_cam
                f.n_rejected = f.n_rejected + 1 if tid in rejected else 0
                if f.n_rejected >= 3:
                    # A feature the data keeps rejecting is wrong (bad triangulation or a
                    # switched track): free its slot rather than let it linger.
                    sh.marginalize_inplace(st, f.var)
                    res.slam_marginalized += 1
        if intr:
            self._refresh_tracks_inplace(slam_cand)
        for tid, tr in slam_cand.items():
            if slam_initialize_inplace(st, tid, tr, o, stats):
                res.slam_initialized += 1
            self.tracks.pop(tid, None)
        # Marginalize SLAM features that were lost.
        for tid in [t for t in st.slam if t not in seen]:
            sh.marginalize_inplace(st, st.slam[tid].var)
            res.slam_marginalized += 1
        # Marginalize the oldest clone and forget its observations.
        if marg_time is not None:
            sh.marginalize_inplace(st, st.clones[marg_time].var)
            for tid in list(self.tracks):
                tr = self.tracks[tid]
                if tr.times and tr.times[0] == marg_time:
                    del tr.times[0], tr.xn[0], tr.W[0]
                    if tr.uv is not None:
                        del tr.uv[0]
                    if not tr.times:
                        del self.tracks[tid]
        res.rejected_chi2 = stats["rejected_chi2"]
        res.triangulation_failed = stats["triangulation_failed"]
        res.outlier_observations = stats.get("outlier_obs", 0)

    def _refresh_tracks_inplace(self, tracks: dict) -> None:
        """Re-undistort the raw pixels of ``tracks`` with the current intrinsics estimate.

        Online intrinsics (calib_intrinsics): tracks keep their raw pixels; before every
        use the normalized observations (for triangulation, gating, the batched layout)
        are recomputed with the current zeta_hat, so distort(zeta_hat, xn) returns the
        raw pixels exactly and the updaters form the residual in RAW PIXELS
        (camera.pixel_residual_system, Jacobians at the prediction).  Why pixels and not
        the normalized residual: its whitening J_dist(xn_observed) / sigma depends on the
        noisy observation, which with distortion biases the focal length (whitening.py).
        Option off: none of this runs; the normalized path is bit-for-bit unchanged.
        Cost: one cv2.undistortPoints over the observations used per update.
        """
        trs = [tr for tr in tracks.values() if tr.uv]
        if not trs:
            return
        cam = self.st.camera
        uv = np.concatenate([np.asarray(tr.uv) for tr in trs])
        xn = undistort(cam, uv)
        W = whitening(cam, xn, self.calib.pixel_sigma)
        k = 0
        for tr in trs:
            m = len(tr.uv)
            tr.xn = list(xn[k:k + m])
            tr.W = list(W[k:k + m])
            k += m

    # ------------------------------------------------------------------ zero velocity
    def _zero_velocity_update(self, res, stats) -> None:
        """v = 0 update when the image says the device is still (OpenVINS-style ZUPT).

        Disparity: per track seen in the newest frame and zupt_window frames before it,
        |z_n(now) - z_n(then)| * f in pixels; static if the median is below the threshold
        (pixel noise alone gives ~1.7 px for 1 px sigma).  Gated by chi2 (3 dof).
        """
        o, st = self.opts, self.st
        K = o.zupt_window
        xs = [tr.xn for tr in self.tracks.values() if len(tr.times) > K]
        if len(xs) < 10:
            return
        dz = np.stack([x[-1] for x in xs]) - np.stack([x[-1 - K] for x in xs])
        d = np.sqrt(dz[:, 0] * dz[:, 0] + dz[:, 1] * dz[:, 1])
        f = 0.5 * (self.calib.camera.fx + self.calib.camera.fy)
        if np.median(d) * f / self.calib.pixel_sigma > o.zupt_max_disparity_px:
            return
        H = np.zeros((3, 15))
        H[:, 6:9] = np.eye(3)
        r = -st.imu.v_IinG / o.zupt_sigma_mps
        Hw = H / o.zupt_sigma_mps
        if sh.chi2_value(st, [st.imu_var], Hw, r) > chi2_threshold(3, o.chi2_multiplier):
            return
        sh.ekf_update_inplace(st, [st.imu_var], Hw, r)
        res.zupt = True

    # ------------------------------------------------------------------ initialization
    def _try_init(self, frame: CameraFrame) -> str:
        """Start the filter at this frame if the init mode's data allow: "static",
        "dynamic", or "" (not yet). auto: static when the device is still (the static
        window passes, its mean gyro is below static_gyro_thresh — a steady turn is not
        rest — and the tracks barely moved over it), else dynamic."""
        mode = self.opts.init_mode
        if mode == "static":
            return "static" if self._try_static_init(frame.t) else ""
        self._buffer_frame(frame)
        if mode == "auto" and self._is_still() and self._try_static_init(frame.t):
            self._pre_frames = []
            return "static"
        return "dynamic" if self._try_dynamic_init(float(frame.t) + self.calib.time_offset_s) else ""

    def _buffer_frame(self, frame: CameraFrame) -> None:
        """Keep this frame's bearings for the dynamic window, and the IMU both windows need."""
        o = self.opts
        t_cam = float(frame.t) + self.calib.time_offset_s
        ids = np.asarray(frame.track_ids, dtype=np.int64)
        xn = undistort(self.calib.camera, np.asarray(frame.uv, float)) if len(ids) else np.zeros((0, 2))
        self._pre_frames.append((t_cam, ids, xn))
        while self._pre_frames and self._pre_frames[0][0] < t_cam - o.dynamic_window_s - 1e-9:
            self._pre_frames.pop(0)
        self.imu.trim(t_cam - max(o.dynamic_window_s, o.static_window_s) - 0.5)

    def _is_still(self) -> bool:
        """auto mode: no steady turn in the static window's IMU and no image motion across it."""
        o = self.opts
        tb, gb, _ = self.imu.arrays()
        if not len(tb) or not self._pre_frames:
            return False
        t_end = self._pre_frames[-1][0]
        m = tb >= t_end - o.static_window_s
        if not m.any() or np.linalg.norm(gb[m].mean(axis=0)) > o.static_gyro_thresh:
            return False
        old = [f for f in self._pre_frames if f[0] >= t_end - o.static_window_s]
        if len(old) >= 2:
            (_, ia, xa), (_, ib, xb) = old[0], old[-1]
            common, ja, jb = np.intersect1d(ia, ib, return_indices=True)
            if len(common) >= 10:
                f = 0.5 * (self.calib.camera.fx + self.calib.camera.fy)
                if np.median(np.linalg.norm(xa[ja] - xb[jb], axis=1)) * f > 2.0 * o.zupt_max_disparity_px:
                    return False
        return True

    def _try_dynamic_init(self, t_cam: float) -> bool:
        """Visual-inertial initialization in motion over the last dynamic_window_s of
        buffered frames (dynamic_init.py): the state at t_cam, gravity-aligned with yaw 0
        and p = 0."""
        o = self.opts
        tb, gb, ab = self.imu.arrays()
        if (not self._pre_frames or len(tb) < 2 or t_cam - self._pre_frames[0][0] < 0.9 * o.dynamic_window_s
                or tb[0] > self._pre_frames[0][0] or tb[-1] < t_cam - 1e-9):
            self.last_init_reason = "window not full yet"
            return False
        cam = self.calib.camera
        cfg = DynamicInitConfig(min_tracks=o.dynamic_min_tracks, min_parallax_deg=o.dynamic_min_parallax_deg,
                                sigma_bg=o.dynamic_sigma_bg, sigma_ba=o.dynamic_sigma_ba,
                                max_sigma_tilt_deg=o.dynamic_max_sigma_tilt_deg,
                                max_sigma_v_mps=o.dynamic_max_sigma_v_mps, cov_inflation=o.dynamic_cov_inflation)
        self.init_attempts += 1
        out = dynamic_initialize(self._pre_frames, tb, gb, ab, self.calib.R_CtoI, self.calib.p_CinI,
                                 self.calib.gravity_mps2, self.calib.pixel_sigma / (0.5 * (cam.fx + cam.fy)), cfg,
                                 self.calib.imu_noise.gyro_white, self.calib.imu_noise.accel_white)
        self.last_init_reason = out.reason
        self.init_info = out.info
        if not out.ok:
            return False
        self._init_from(out.t, out.R_ItoG, np.zeros(3), out.v_IinG, out.bg, out.ba, out.cov15)
        self.imu.trim(self.st.t)
        self._pre_frames = []
        return True

    def _try_static_init(self, t: float) -> bool:
        tb, gb, ab = self.imu.arrays()
        out = static_initialize(tb, gb, ab, t, self.opts.static_window_s,
                                self.opts.static_gyro_thresh, self.calib.gravity_mps2)
        if out is None:
            return False
        R, bg, ba, cov = out
        self._init_from(float(t) + self.calib.time_offset_s, R, np.zeros(3), np.zeros(3), bg, ba,
                        cov)
        self.imu.trim(self.st.t)
        return True

    # ------------------------------------------------------------------ output
    def pose(self):
        """(t, q_ItoG (4,), p_IinG (3,), cov (6,6) over [dtheta_global, dp])."""
        st = self.st
        if st is None:
            raise RuntimeError("estimator not initialized yet")
        i = st.imu_var.idx
        cov = sh.marginal(st, np.arange(i, i + 6))
        return st.t, rot_to_quat(st.imu.R_ItoG), st.imu.p_IinG.copy(), cov

    def imu_state(self):
        """(R_ItoG, p, v, bg, ba, cov15) of the current IMU state (copies)."""
        st = self.st
        i = st.imu_var.idx
        im = st.imu
        return (im.R_ItoG.copy(), im.p_IinG.copy(), im.v_IinG.copy(), im.bg.copy(),
                im.ba.copy(), sh.marginal(st, np.arange(i, i + 15)))
