"""Cooperative fusion: CI-EKF over common features and historical loop closures (CI-VIO §IV).

ci.py: the CI-EKF and projection math (eqs 19-29); common.py: multi-robot feature
geometry (triangulation over robots, per-robot systems of eq 23); exchange.py: what an
agent shares after a frame (protocol/codec dataclasses); cooperative.py: one agent
(own VIO + common-feature CI updates, association through places/); history.py: the
others' stored windows and 1 Hz keyframes for loop closures (§IV-F, dc-full-history);
inprocess.py: the lockstep fleet behind ``zenvio run`` (COOPERATIVE_VARIANTS, run_fleet_inprocess);
options.py: FusionOptions. Submodules are imported on demand (the estimator is heavy).
"""
