"""Estimator variants by name (CI-VIO paper §V), each a configuration of the same code.

Only the single-agent variants live here; the cooperative ones (dc-*, ce-*) build on
them in agent/fusion.
"""
from __future__ import annotations

from agent.estimator import Estimator, EstimatorOptions
from protocol.sensors import Calibration, InitialState

VARIANTS: tuple[str, ...] = ("imu-only", "indp", "indp-slam")


def make_estimator(variant: str, sensors_calibration: Calibration, initial: InitialState,
                   options: EstimatorOptions | None = None) -> Estimator:
    """An estimator for one device.

    imu-only: propagation only (the dead-reckoning floor); indp: MSCKF features only;
    indp-slam: MSCKF + FEJ SLAM features (options.max_slam of them).
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown estimator variant {variant!r}; valid: {', '.join(VARIANTS)}")
    opts = options or EstimatorOptions()
    if variant == "imu-only":
        return Estimator(sensors_calibration, initial, opts, use_vision=False, max_slam=0)
    if variant == "indp":
        return Estimator(sensors_calibration, initial, opts, max_slam=0)
    return Estimator(sensors_calibration, initial, opts)
