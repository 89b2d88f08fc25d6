"""Every estimator variant by name (CI-VIO paper §V), each a configuration of the same code.

The one table of variants: ``zenvio run``, ``zenvio agent``, ``zenvio fleet`` and the demo
read it, and an unknown name's error lists every variant. Single-agent variants are built
here (``make_estimator``); the distributed cooperative ones (dc-*) add CI fusion of the peers'
shares on top of indp-slam (zenvio.agent.fusion.cooperative); the centralized references
(ce-*) run one joint EKF over the whole fleet in one process (zenvio.agent.fusion.centralized).
"""
from __future__ import annotations

from zenvio.agent.estimator import Estimator, EstimatorOptions
from zenvio.sensors import Calibration, InitialState

SINGLE_AGENT: tuple[str, ...] = ("imu-only", "indp", "indp-slam")
DISTRIBUTED: tuple[str, ...] = ("dc-cmsckf", "dc-cmsckf-cslam", "dc-full-window", "dc-full-history")
CENTRALIZED: tuple[str, ...] = ("ce-cmsckf", "ce-cmsckf-cslam")
ALL: tuple[str, ...] = SINGLE_AGENT + DISTRIBUTED + CENTRALIZED

DESCRIPTIONS: dict[str, str] = {
    "imu-only": "propagation only: the dead-reckoning floor",
    "indp": "MSCKF features only, each agent alone",
    "indp-slam": "MSCKF + FEJ SLAM features, each agent alone",
    "dc-cmsckf": "distributed CI fusion of common MSCKF features seen now",
    "dc-cmsckf-cslam": "dc-cmsckf + the peers' common SLAM features",
    "dc-full-window": "dc-cmsckf-cslam + common features across the peers' whole sliding windows",
    "dc-full-history": "dc-full-window + loop closures against the peers' history",
    "ce-cmsckf": "centralized reference: one joint EKF, common MSCKF features",
    "ce-cmsckf-cslam": "centralized reference: one joint EKF, common MSCKF and SLAM features",
}


def check_variant(name: str, allowed: tuple[str, ...] = ALL, what: str = "variant") -> str:
    """``name`` if it is in ``allowed``; otherwise a ValueError that lists every variant."""
    if name in allowed:
        return name
    listing = "; ".join(f"{v} ({DESCRIPTIONS[v]})" for v in ALL)
    if name in ALL:
        raise ValueError(f"{what} {name!r} is not one of {', '.join(allowed)} here; all variants: {listing}")
    raise ValueError(f"unknown {what} {name!r}; variants: {listing}")


def is_distributed(name: str) -> bool:
    """A dc-* variant: fuses the peers' shares (over Zenoh in a fleet, in lockstep in process)."""
    return name in DISTRIBUTED


def make_estimator(variant: str, sensors_calibration: Calibration, initial: InitialState,
                   options: EstimatorOptions | None = None) -> Estimator:
    """An estimator for one device, for a single-agent variant.

    imu-only: propagation only (the dead-reckoning floor); indp: MSCKF features only;
    indp-slam: MSCKF + FEJ SLAM features (options.max_slam of them). initial None (a source
    without one) and no options: init_mode "auto" (static at rest, else the visual-inertial
    initialization in motion: EstimatorOptions.init_mode).
    """
    check_variant(variant, SINGLE_AGENT, "single-agent estimator variant")
    # a source without an initial state (a dataset) starts from the IMU at rest, or in motion
    opts = options or EstimatorOptions(init_mode="auto" if initial is None else "given")
    if variant == "imu-only":
        return Estimator(sensors_calibration, initial, opts, use_vision=False, max_slam=0)
    if variant == "indp":
        return Estimator(sensors_calibration, initial, opts, max_slam=0)
    return Estimator(sensors_calibration, initial, opts)
