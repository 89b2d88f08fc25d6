"""MSCKF visual-inertial estimator with FEJ SLAM features (CI-VIO paper §III, §IV-A/B)."""
