"""MSCKF visual-inertial estimator with FEJ SLAM features (CI-VIO paper §III, §IV-A/B).

Design notes (one place):
- Orientation error: LEFT/global, R_ItoG = Exp(dtheta) R_ItoG_hat (zenvio.sensors, core/sensors.py);
  R_ItoG is stored; pose covariance out is [dtheta_global, dp] directly (no conversion).
  The paper's JPL equations were re-derived for this convention (features.py,
  propagator.py docstrings).
- State (state.py): IMU [R, p, v, bg, ba] (15) | optional extrinsics (6), time offset (1)
  and intrinsics (8) | clones [R, p] (6 each, default 11) | SLAM features (3 each).  state.py is the one
  owner of P; updaters hand over (H_order, H, r) with whitened (unit) noise.
- Observations: undistorted to normalized coordinates (zenvio.geometry.camera); noise is
  whitened per observation with W = J_dist / sigma_px (J_dist = d pixel / d normalized, i.e.
  1/f scaling for an undistorted pinhole, and the exact local scaling with distortion).
- Online intrinsics (option calib_intrinsics, off by default): zeta = (fx, fy, cx, cy, k1,
  k2, p1, p2) additive (8) after the other calibration variables, current estimate in
  State.camera.  Tracks then also keep raw pixels, re-undistorted with zeta_hat before each
  update, and the residual is formed in raw pixels (uv - h_dist(zeta, z_n)) / sigma with
  all Jacobians at the prediction (camera.pixel_residual_system): the normalized whitening
  at the noisy observation biases f (errors-in-variables).  Option off: unchanged.
- SLAM features: global XYZ.  Why: with the global orientation error, the yaw/position
  nullspace of a global point is [g]x p_f and I, so FEJ (Jacobians at the clone's and
  the feature's first estimates) keeps it exactly unobservable with no anchor bookkeeping;
  no anchor change is needed when clones are marginalized; delayed initialization from a
  full-window track gives a well-conditioned first estimate (the weakness of XYZ at low
  parallax is avoided by that delay).
"""
from zenvio.agent.estimator.estimator import Estimator, FrameResult
from zenvio.agent.estimator.options import EstimatorOptions
from zenvio.agent.estimator.state import CovarianceError

__all__ = ["Estimator", "EstimatorOptions", "FrameResult", "CovarianceError"]
