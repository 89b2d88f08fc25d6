"""MSCKF visual-inertial estimator with FEJ SLAM features (CI-VIO paper §III, §IV-A/B).

Design notes (one place):
- Orientation error: LEFT/global, R_ItoG = Exp(dtheta) R_ItoG_hat (protocol/sensors.py);
  R_ItoG is stored; pose covariance out is [dtheta_global, dp] directly (no conversion).
  The paper's JPL equations were re-derived for this convention (features.py,
  propagator.py docstrings).
- State (state.py): IMU [R, p, v, bg, ba] (15) | optional extrinsics (6) and time offset
  (1) | clones [R, p] (6 each, default 11) | SLAM features (3 each).  state.py is the one
  owner of P; updaters hand over (H_order, H, r) with whitened (unit) noise.
- Observations: undistorted with cv2.undistortPoints to normalized coordinates; noise is
  whitened per observation with W = J_dist / sigma_px (J_dist = d pixel / d normalized, i.e.
  1/f scaling for an undistorted pinhole, and the exact local scaling with distortion).
- SLAM features: global XYZ.  Why: with the global orientation error, the yaw/position
  nullspace of a global point is [g]x p_f and I, so FEJ (Jacobians at the clone's and
  the feature's first estimates) keeps it exactly unobservable with no anchor bookkeeping;
  no anchor change is needed when clones are marginalized; delayed initialization from a
  full-window track gives a well-conditioned first estimate (the weakness of XYZ at low
  parallax is avoided by that delay).
"""
from agent.estimator.estimator import Estimator, FrameResult
from agent.estimator.options import EstimatorOptions
from agent.estimator.state import CovarianceError

__all__ = ["Estimator", "EstimatorOptions", "FrameResult", "CovarianceError"]
