"""Cooperative fusion: CI-EKF over common features and historical loop closures (CI-VIO §IV).

ci.py: the CI-EKF and projection math (eqs 19-29); views.py: multi-robot feature
geometry (triangulation over robots, per-robot systems of eq 23); cooperative.py: one agent
(own VIO + common-feature CI updates, association through places/); history.py: the
others' stored windows and 1 Hz keyframes for loop closures (§IV-F, dc-full-history);
inprocess.py: the lockstep fleet behind ``zenvio run`` (run_fleet_inprocess);
centralized.py: the ce-* references (one joint EKF; its covariance is
zenvio.agent.estimator.state.JointCovariance); peer_frames.py and own_frames.py: each
peer's 4-dof transform in own frames; options.py: FusionOptions. What an agent shares is
built in zenvio.agent.shares; the variants' names are in zenvio.agent.variants.
"""
