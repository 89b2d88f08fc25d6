"""Online camera intrinsics (calib_intrinsics): finite-difference checks of every new
Jacobian, batched == reference with the intrinsics columns, and a no-op check."""
from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.unit.reference_updaters import reference_msckf_update_inplace
from tests.unit.test_estimator_world import make_world, run
from zenvio.agent.estimator import EstimatorOptions
from zenvio.agent.estimator import state as sh
from zenvio.agent.estimator.features import predict
from zenvio.agent.estimator.slam_init import feature_system
from zenvio.agent.estimator.updaters import Track, msckf_update_inplace
from zenvio.agent.estimator.whitening import whitening
from zenvio.geometry.camera import (
    camera_from_intrinsics,
    distort,
    distort_jacobian_intrinsics,
    intrinsics_vector,
    undistort,
    undistort_jacobian_intrinsics,
)
from zenvio.geometry.so3 import exp_so3
from zenvio.sensors import CameraModel

EUROC = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)


def _fd(f, zeta, eps):
    """(M,2,8) central differences of f(zeta) -> (M,2)."""
    cols = []
    for i in range(8):
        e = np.zeros(8)
        e[i] = eps[i]
        cols.append((f(zeta + e) - f(zeta - e)) / (2 * eps[i]))
    return np.stack(cols, axis=2)


# Steps scaled to each parameter (px for f, c; unitless for k, p).
EPS = np.array([1e-4, 1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7, 1e-7])


@pytest.mark.parametrize("dist", [(0.0, 0.0, 0.0, 0.0), EUROC])
def test_distortion_and_undistortion_intrinsics_jacobians(dist):
    cam = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375, dist)
    zeta = intrinsics_vector(cam)
    rng = np.random.default_rng(5)
    xn = rng.uniform([-0.7, -0.45], [0.7, 0.45], (100, 2))
    num = _fd(lambda z: distort(camera_from_intrinsics(cam, z), xn), zeta, EPS)
    assert np.allclose(distort_jacobian_intrinsics(cam, xn), num, rtol=1e-6, atol=1e-5)
    # Undistortion at fixed pixels (implicit function theorem), in normalized units.
    uv = distort(cam, xn)
    num = _fd(lambda z: undistort(camera_from_intrinsics(cam, z), uv), zeta, EPS)
    ana = undistort_jacobian_intrinsics(cam, undistort(cam, uv))
    assert np.allclose(ana, num, rtol=1e-4, atol=1e-8)
    # p1, p2 and k2 columns matter: a wrong sign in any one would fail here.
    assert np.abs(ana[:, :, 4:]).max() > 1e-2


def _window_state(cam, rng, n_clones=5):
    """A state with intrinsics calibrated and a few clones along a short arc."""
    R_CtoI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p_CinI = np.array([0.03, -0.01, 0.02])
    st = sh.make_state(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                       np.eye(15) * 1e-4, R_CtoI, p_CinI, 0.0, calib_extrinsics=True,
                       calib_intrinsics=True, camera=cam, pixel_sigma=0.7)
    for k in range(n_clones):
        st.imu.R_ItoG = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
        st.imu.p_IinG = np.array([0.0, 0.1 * k, 0.02 * k])
        sh.augment_clone_inplace(st, float(k))
    return st


def test_feature_system_intrinsics_block_matches_finite_difference():
    """With intrinsics on, feature_system returns the raw-pixel residual
    r = (uv - h_dist(zeta, z_n(x))) / sigma; its zeta block and a clone's pose block equal
    -dr/d(estimate) numerically, and the zeta block also matches the re-undistorted
    normalized residual W (undistort(uv; zeta) - z_n) to first order."""
    cam = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375, EUROC)
    rng = np.random.default_rng(8)
    st = _window_state(cam, rng)
    cl = st.clone_list()
    R = np.stack([c.R_ItoG for c in cl])
    p = np.stack([c.p_IinG for c in cl])
    pf = p[0] + R[0] @ (st.R_CtoI @ np.array([0.6, -0.4, 3.0]) + st.p_CinI)
    _, pC, z = predict(R, p, pf, st.R_CtoI, st.p_CinI)
    uv = distort(cam, z) + rng.normal(0, 0.7, (len(cl), 2))
    xn = undistort(cam, uv)
    W = whitening(cam, xn, st.pixel_sigma)
    tr = Track([c.t for c in cl], list(xn), list(W), list(uv))
    order, H_x, H_f, r, _ = feature_system(st, tr, pf, pf, False)
    assert order[-1] is st.intr_var and order[-2] is st.extr_var
    Hz = H_x[:, -8:].reshape(len(cl), 2, 8)
    zeta = intrinsics_vector(cam)

    def r_pix(zt, R=R):
        zz = predict(R, p, pf, st.R_CtoI, st.p_CinI)[2]
        return (uv - distort(camera_from_intrinsics(cam, zt), zz)) / st.pixel_sigma

    assert np.allclose(r.reshape(-1, 2), r_pix(zeta), atol=1e-6)
    assert np.allclose(Hz, -_fd(r_pix, zeta, EPS), rtol=1e-5, atol=1e-6)
    # Orientation of clone 2 (left/global error): pixel whitening J_dist(z) / sigma.
    k = 2
    num = []
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        Rp, Rm = R.copy(), R.copy()
        Rp[k] = exp_so3(e) @ R[k]
        Rm[k] = exp_so3(-e) @ R[k]
        num.append((r_pix(zeta, Rp) - r_pix(zeta, Rm))[k] / 2e-6)
    assert np.allclose(H_x[2 * k:2 * k + 2, 6 * k:6 * k + 3], -np.stack(num, 1), rtol=1e-5,
                       atol=1e-4)

    def r_norm(zt):
        return np.einsum("mij,mj->mi", W, undistort(camera_from_intrinsics(cam, zt), uv) - z)

    # Exact derivative of the re-undistorted residual vs ours: O(noise) apart.
    Hn = -_fd(r_norm, zeta, EPS)
    rel = np.linalg.norm(Hz - Hn, axis=(1, 2)) / np.linalg.norm(Hn, axis=(1, 2))
    assert rel.max() < 3e-2, rel
    # The EKF correction moves the camera estimate by exactly dx's intrinsics slice.
    dx = np.zeros(st.n)
    dx[st.intr_var.idx:st.intr_var.idx + 8] = [1.5, -1.0, 0.5, 0.25, 1e-3, -2e-3, 1e-4, 2e-4]
    sh.apply_correction_inplace(st, dx)
    assert np.allclose(intrinsics_vector(st.camera), zeta + dx[st.intr_var.idx:st.intr_var.idx + 8])
    assert (st.camera.width, st.camera.height) == (cam.width, cam.height)


def test_batched_msckf_with_intrinsics_matches_reference():
    """Padded batched system (varied track lengths) == per-feature reference."""
    w = make_world(duration=4.0, seed=3, distortion=(-0.2, 0.05, 1e-3, -5e-4))
    _, _, est = run(w, "indp-slam", EstimatorOptions(calib_intrinsics=True, calib_extrinsics=True))
    st = est.st
    assert st.intr_var is not None
    cam = st.camera
    calib = w.sensors.calibration
    rng = np.random.default_rng(0)
    tracks = {}
    for tid, L in enumerate(w.landmarks[rng.permutation(len(w.landmarks))[:400]]):
        times, uvs = [], []
        for c in st.clone_list()[rng.integers(0, 5):]:
            Rt, pt, *_ = w.truth_at(c.t)
            pC = calib.R_CtoI.T @ (Rt.T @ (L - pt) - calib.p_CinI)
            if pC[2] < 0.5:
                continue
            uv = distort(calib.camera, (pC[:2] / pC[2])[None])[0] + rng.normal(0, 1.0, 2)
            if not (0 < uv[0] < cam.width and 0 < uv[1] < cam.height):
                continue
            times.append(c.t)
            uvs.append(uv)
        if len(times) >= 4:
            xn = undistort(cam, np.asarray(uvs))
            tracks[tid] = Track(times, list(xn), list(whitening(cam, xn, 1.0)), uvs)
        if len(tracks) == 6:
            break
    assert len({len(t.times) for t in tracks.values()}) > 1      # padding exercised
    o = EstimatorOptions()
    a, b = copy.deepcopy(st), copy.deepcopy(st)
    s = {"rejected_chi2": 0, "triangulation_failed": 0}
    ua = reference_msckf_update_inplace(a, tracks, o, dict(s))
    ub = msckf_update_inplace(b, tracks, o, dict(s))
    assert sorted(ua) == sorted(ub) and len(ua) >= 3
    assert np.allclose(sh.covariance(a), sh.covariance(b), atol=1e-12, rtol=1e-6)
    za, zb = intrinsics_vector(a.camera), intrinsics_vector(b.camera)
    assert np.allclose(za, zb, atol=1e-9)
    assert not np.allclose(za, intrinsics_vector(cam), atol=1e-6)   # the update moved zeta


def test_intrinsics_on_with_a_pinned_prior_reproduces_option_off():
    """A ~zero prior on zeta makes online calibration a no-op: the trajectory matches the
    option-off run to within the normalized-vs-pixel residual difference (second order,
    mm), which checks the re-undistortion, column bookkeeping and the marginalization of
    the stored raw pixels (a misaligned pixel would cost tens of px)."""
    w = make_world(duration=6.0, seed=2, distortion=EUROC)
    _, poses_off, est_off = run(w, "indp-slam")
    tiny = EstimatorOptions(calib_intrinsics=True, sigma_intrinsic_focal_px=1e-9,
                            sigma_intrinsic_center_px=1e-9, sigma_intrinsic_radial=1e-12,
                            sigma_intrinsic_tangential=1e-12)
    _, poses_on, est_on = run(w, "indp-slam", tiny)
    assert est_off.st.intr_var is None and est_off.st.camera is None
    assert est_on.st.n == est_off.st.n + 8
    p_off = np.stack([p for _, _, p, _ in poses_off])
    p_on = np.stack([p for _, _, p, _ in poses_on])
    assert np.abs(p_on - p_off).max() < 0.01
    assert np.allclose(est_on.pose()[3], est_off.pose()[3], rtol=0.05, atol=1e-9)
    assert np.abs(intrinsics_vector(est_on.st.camera)
                  - intrinsics_vector(w.sensors.calibration.camera)).max() < 1e-6


def test_intrinsics_options_validated():
    with pytest.raises(ValueError, match="sigma_intrinsic_radial"):
        EstimatorOptions(sigma_intrinsic_radial=0.0)
    o = EstimatorOptions.from_dict({"calib_intrinsics": True, "sigma_intrinsic_focal_px": 2})
    assert o.sigma_intrinsics[:2] == (2.0, 2.0)
    with pytest.raises(ValueError, match="calib_intrinsics"):
        EstimatorOptions.from_dict({"calib_intrinsics": 1})
