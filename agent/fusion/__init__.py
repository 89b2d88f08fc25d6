"""Cooperative fusion: CI-EKF over common features and historical loop closures (CI-VIO §IV)."""
