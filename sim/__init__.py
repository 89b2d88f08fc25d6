"""Multi-agent visual-inertial simulator (worlds, trajectories, IMU, camera)."""
