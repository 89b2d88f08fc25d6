"""Cooperative fusion: CI-EKF over common features and historical loop closures (CI-VIO §IV).

ci.py: the CI-EKF and projection math (eqs 19-29); views.py: multi-robot feature
geometry (triangulation over robots, per-robot systems of eq 23); exchange.py: what an
agent shares after a frame (zenvio.protocol.messages); cooperative.py: one agent
(own VIO + common-feature CI updates, association through places/); history.py: the
others' stored windows and 1 Hz keyframes for loop closures (§IV-F, dc-full-history);
inprocess.py: the lockstep fleet behind ``zenvio run`` (run_fleet_inprocess); centralized.py
and centralized_state.py: the ce-* references (one joint EKF); peer_frames.py and
own_frames.py: each peer's 4-dof transform in own frames; options.py: FusionOptions.
The variants' names are in zenvio.agent.variants.
"""
