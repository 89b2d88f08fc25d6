"""The camera models (geometry/camera.py): radtan and equidistant (Kannala-Brandt).

For both: distort . undistort over the image to < 1e-9 px, distort_jacobian against
central differences, agreement with OpenCV's projections; the r -> 0 limit of the
equidistant model; bad models and coefficients raise; online intrinsics stay radtan only.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from zenvio.agent.estimator import Estimator, EstimatorOptions
from zenvio.geometry.camera import (
    OBSERVATION_CRITERIA,
    camera_from_intrinsics,
    distort,
    distort_jacobian,
    distort_jacobian_intrinsics,
    intrinsics_vector,
    project,
    undistort,
    undistort_coarse,
    undistort_jacobian_intrinsics,
)
from zenvio.sensors import Calibration, CameraModel, InitialState

EUROC = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375,
                    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
# TUM-VI cam0 (Kalibr, equidistant): its image corners lie beyond theta = 90 degrees.
TUMVI = CameraModel(512, 512, 190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504,
                    (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
                     0.00020293673591811182), "equidistant")
# A milder fisheye whose whole image, corners included, is within theta < 90 degrees.
FISHEYE = CameraModel(640, 480, 350.0, 348.0, 322.0, 236.0, (-0.013, 0.021, -0.012, 0.0025), "equidistant")
CAMERAS = {"euroc-radtan": EUROC, "tumvi-equidistant": TUMVI, "fisheye-equidistant": FISHEYE}


def _pixel_grid(cam: CameraModel, n: int = 120) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, n), np.linspace(0, cam.height - 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def _theta_d(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    return np.hypot((uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy)


def _theta_d_max(cam: CameraModel) -> float:
    """theta_d at theta = 90 degrees (every polynomial here is increasing up to it)."""
    t = np.pi / 2
    return t * (1 + sum(k * t ** (2 * i + 2) for i, k in enumerate(cam.distortion)))


def _normalized(cam: CameraModel, rng, n: int = 400) -> np.ndarray:
    """Normalized points seen by the camera: up to its image corners (radtan), up to
    theta = 80 degrees (equidistant), and a few near the axis."""
    if cam.model == "radtan":
        xn = rng.uniform([-0.75, -0.5], [0.75, 0.5], (n, 2))
    else:
        theta = rng.uniform(0.0, np.deg2rad(80.0), n)
        phi = rng.uniform(-np.pi, np.pi, n)
        xn = np.tan(theta)[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    return np.vstack([xn, [[0.0, 0.0], [1e-9, -2e-9], [3e-5, 1e-5], [-2e-4, 1e-4]]])


# ----------------------------------------------------------------------------- both models


@pytest.mark.parametrize("name", CAMERAS)
def test_distort_undistort_round_trip_over_the_image(name):
    """Every pixel the model can make comes back to itself within 1e-9 px (TUM-VI: its
    image circle and beyond, up to theta = 90 degrees); the corners of TUM-VI's square,
    which no ray in front of the camera reaches, undistort to NaN."""
    cam = CAMERAS[name]
    uv = _pixel_grid(cam)
    if name == "tumvi-equidistant":
        inside = _theta_d(cam, uv) < _theta_d_max(cam) * (1 - 1e-6)
        assert 0.5 < inside.mean() < 1.0
        xn = undistort(cam, uv)
        assert np.isnan(xn[~inside]).all() and np.isfinite(xn[inside]).all()
        uv = uv[inside]
    xn = undistort(cam, uv)
    assert np.isfinite(xn).all()
    assert np.abs(distort(cam, xn) - uv).max() < 1e-9
    # ... and from normalized coordinates: undistort . distort = identity (relative).
    xn = _normalized(cam, np.random.default_rng(1))
    back = undistort(cam, distort(cam, xn))
    assert np.abs(back - xn).max() < 1e-11 * (1 + np.abs(xn).max())


@pytest.mark.parametrize("name", CAMERAS)
def test_distort_jacobian_against_central_differences(name):
    cam = CAMERAS[name]
    xn = _normalized(cam, np.random.default_rng(2))
    J = distort_jacobian(cam, xn)
    assert J.shape == (len(xn), 2, 2)
    eps = 1e-6 * np.maximum(1.0, np.abs(xn))  # relative steps far from the axis
    num = np.empty_like(J)
    for j in range(2):
        e = np.zeros_like(xn)
        e[:, j] = eps[:, j]
        num[:, :, j] = (distort(cam, xn + e) - distort(cam, xn - e)) / (2 * eps[:, j:j + 1])
    np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("name", CAMERAS)
def test_projection_agrees_with_opencv(name):
    """project == cv2.projectPoints (radtan) / cv2.fisheye.projectPoints (equidistant),
    distort == cv2.fisheye.distortPoints, undistort == OpenCV's with OBSERVATION_CRITERIA."""
    cam = CAMERAS[name]
    rng = np.random.default_rng(3)
    xn = _normalized(cam, rng)
    p_FinC = np.hstack([xn, np.ones((len(xn), 1))]) * rng.uniform(0.5, 20.0, (len(xn), 1))
    obj = p_FinC.reshape(-1, 1, 3)
    if cam.model == "radtan":
        ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    else:
        ref, _ = cv2.fisheye.projectPoints(obj, np.zeros((3, 1)), np.zeros((3, 1)), cam.K, cam.dist_coeffs)
        dp = cv2.fisheye.distortPoints(xn.reshape(-1, 1, 2), cam.K, cam.dist_coeffs).reshape(-1, 2)
        np.testing.assert_allclose(distort(cam, xn), dp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(project(cam, p_FinC), ref.reshape(-1, 2), rtol=0, atol=1e-9)
    uv = distort(cam, xn)
    fn = cv2.undistortPoints if cam.model == "radtan" else cv2.fisheye.undistortPoints
    ref = fn(uv.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, None, None, None, OBSERVATION_CRITERIA)
    np.testing.assert_allclose(undistort(cam, uv), ref.reshape(-1, 2), rtol=1e-12, atol=1e-12)
    # The simulator's coarse rule: OpenCV's default iterations, within a few px of exact.
    assert np.abs(distort(cam, undistort_coarse(cam, uv)) - uv).max() < 1.0


def test_radtan_undistort_is_opencvs_bit_for_bit():
    """The radtan path is OpenCV's call as before (estimator trajectories are checksummed)."""
    uv = _pixel_grid(EUROC, 40)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), EUROC.K, EUROC.dist_coeffs, None, None, None,
                              OBSERVATION_CRITERIA).reshape(-1, 2)
    assert np.array_equal(undistort(EUROC, uv), ref)
    undist = dataclasses.replace(EUROC, distortion=(0.0, 0.0, 0.0, 0.0))
    assert np.array_equal(undistort(undist, uv), (uv - [EUROC.cx, EUROC.cy]) / [EUROC.fx, EUROC.fy])
    assert undistort(EUROC, np.zeros((0, 2))).shape == (0, 2)


# ----------------------------------------------------------------------------- equidistant


@pytest.mark.parametrize("cam", [TUMVI, FISHEYE, dataclasses.replace(FISHEYE, distortion=(0.0,) * 4)],
                         ids=["tumvi", "fisheye", "no-distortion"])
def test_equidistant_near_the_axis_is_the_pinhole(cam):
    """r -> 0: theta_d / r -> 1, so pixels = K xn and the Jacobian -> diag(fx, fy); the
    Jacobian's series below r = 1e-4 and its closed form above meet; undistort near the
    principal point is the identity."""
    K2 = np.array([cam.fx, cam.fy])
    c = np.array([cam.cx, cam.cy])
    xn = np.array([[0.0, 0.0], [1e-300, 0.0], [5e-324, -5e-324], [1e-12, 2e-12], [-3e-9, 1e-9]])
    # theta_d / r rounds to 1 below r ~ 1e-8: exactly the pinhole's pixels, 0 included.
    np.testing.assert_array_equal(distort(cam, xn), K2 * xn + c)
    J = distort_jacobian(cam, xn)
    assert np.isfinite(J).all()
    np.testing.assert_allclose(J, np.broadcast_to(np.diag(K2), J.shape), rtol=1e-15, atol=1e-12)
    # Continuity across the switch to the series (r = 1e-4), in every direction.
    phi = np.linspace(0, 2 * np.pi, 13)[:, None]
    d = np.hstack([np.cos(phi), np.sin(phi)])
    below, above = distort_jacobian(cam, d * (1e-4 * (1 - 1e-9))), distort_jacobian(cam, d * (1e-4 * (1 + 1e-9)))
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-13 * cam.fx)  # ~eps of the diagonal
    # Exactly the limit s = 1 + (k1 - 1/3) r^2: at r = 1e-3 the r^4 term is ~1e-12.
    k1 = cam.distortion[0]
    r = 1e-3
    got = (distort(cam, np.array([[r, 0.0]]))[0, 0] - cam.cx) / (cam.fx * r)
    assert abs(got - (1 + (k1 - 1 / 3) * r * r)) < 1e-11
    uv = c + np.array([[0.0, 0.0], [1e-7, 0.0], [0.0, -3e-8], [2e-6, 1e-6]])
    xn = undistort(cam, uv)
    np.testing.assert_allclose(xn * K2, uv - c, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(xn[0], [0.0, 0.0])


def test_equidistant_is_not_radtan():
    """Same coefficients, other model: different pixels (the model is carried, not ignored)."""
    rad = dataclasses.replace(FISHEYE, model="radtan")
    xn = np.array([[0.4, -0.3]])
    assert np.abs(distort(rad, xn) - distort(FISHEYE, xn)).max() > 1.0


# ----------------------------------------------------------------------------- checks


@pytest.mark.parametrize("kw, match", [
    ({"model": "fisheye"}, "camera model 'fisheye'"),
    ({"model": ""}, "camera model ''"),
    ({"distortion": (0.1, 0.0, 0.0)}, "expected 4 coefficients"),
    ({"distortion": (0.1, 0.0, 0.0, 0.0, 0.0)}, "expected 4 coefficients"),
    ({"model": "equidistant", "distortion": (0.1,) * 5}, "4 coefficients for equidistant"),
])
def test_bad_model_or_coefficient_count_raises(kw, match):
    with pytest.raises(ValueError, match=match):
        CameraModel(640, 480, 300.0, 300.0, 320.0, 240.0, **{"distortion": (0.0,) * 4, **kw})


def test_the_geometry_refuses_a_model_it_does_not_know():
    """A model name that slipped past CameraModel's check is refused, not taken for radtan."""
    cam = dataclasses.replace(EUROC)
    object.__setattr__(cam, "model", "omni")
    for fn in (distort, distort_jacobian, undistort, undistort_coarse):
        with pytest.raises(ValueError, match="camera model 'omni'"):
            fn(cam, np.zeros((1, 2)))


def test_online_intrinsics_calibration_is_radtan_only():
    xn = np.array([[0.1, 0.2]])
    for call in (lambda: intrinsics_vector(FISHEYE), lambda: camera_from_intrinsics(FISHEYE, np.zeros(8)),
                 lambda: distort_jacobian_intrinsics(FISHEYE, xn),
                 lambda: undistort_jacobian_intrinsics(FISHEYE, xn)):
        with pytest.raises(ValueError, match="radtan camera model only, not 'equidistant'"):
            call()
    assert intrinsics_vector(EUROC).shape == (8,)  # radtan: unchanged
    calib = Calibration(camera=FISHEYE, R_CtoI=np.eye(3), p_CinI=np.zeros(3))
    init = InitialState(0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                        np.eye(15) * 1e-4)
    with pytest.raises(ValueError, match="calib_intrinsics.*radtan camera model only"):
        Estimator(calib, init, EstimatorOptions(calib_intrinsics=True))
    assert Estimator(calib, init, EstimatorOptions()).initialized  # without it, equidistant runs
    pinhole = dataclasses.replace(calib, camera=EUROC)
    assert Estimator(pinhole, init, EstimatorOptions(calib_intrinsics=True)).initialized
