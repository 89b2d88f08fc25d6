"""An agent's sensors from a recorded dataset: its images through the front-end, its IMU
and calibration, in the agent's own gravity-aligned frame.

A dataset has no initial state: the estimator initializes from the IMU at rest (static
initialization, the default when ``AgentSensors.initial`` is None). Times inside are seconds
since the source's first stamp; ``AgentSensors.t0_ns`` keeps the dataset's clock for every
time written to a file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from zenvio.agent.frontend.options import FrontendOptions
from zenvio.agent.frontend.source_tracks import track_source
from zenvio.sensors import AgentSensors
from zenvio.sources.asl import open_asl


@dataclass(frozen=True)
class DatasetOptions:
    """camera: which camera folder of mav0/ (cam0); calibration: a Kalibr camchain-imucam
    YAML overriding the folder's sensor.yaml camera and extrinsics (TUM-VI); frontend: the
    tracker's options."""

    camera: str = "cam0"
    calibration: str | None = None
    frontend: FrontendOptions = field(default_factory=FrontendOptions)


def dataset_sensors(path: str | Path, agent_id: int, options: DatasetOptions | None = None,
                    progress=None) -> tuple[AgentSensors, dict]:
    """(AgentSensors, front-end report) of a dataset folder (EuRoC / TUM-VI ASL layout).

    progress: optional callable(images done, images listed) while the front-end runs.
    The report: frames tracked, tracks_per_frame_mean, ms_per_frame_mean / p95,
    survival_mean, skipped (by reason) — zenvio.agent.frontend.source_tracks.track_source.
    """
    o = options or DatasetOptions()
    source = open_asl(path, o.camera, o.calibration)
    total = len(source)
    frames, report = track_source(source, agent_id, o.frontend,
                                  None if progress is None else (lambda k, _frame: progress(k, total)))
    if not frames:
        raise ValueError(f"{source.name}: no image could be tracked (skipped: {dict(source.skipped)})")
    sensors = AgentSensors(agent_id=int(agent_id), calibration=source.calibration, initial=None, imu=source.imu,
                           frames=frames, frame_mode="own", t0_ns=int(source.t0_ns))
    return sensors, report


def add_dataset_args(parser) -> None:
    """The dataset-source flags: --dataset PATH (repeatable: one agent each), --camera, --calibration."""
    g = parser.add_argument_group("dataset source (EuRoC / TUM-VI ASL folders)")
    g.add_argument("--dataset", action="append", default=[], metavar="PATH",
                   help="a dataset folder in the ASL layout (holding mav0/); repeat for several agents")
    g.add_argument("--camera", default="cam0", help="the camera folder of mav0/ to track (default cam0)")
    g.add_argument("--calibration", metavar="YAML",
                   help="a Kalibr camchain-imucam YAML overriding the folders' camera and extrinsics (TUM-VI)")


def dataset_options_from_args(args) -> DatasetOptions:
    return DatasetOptions(camera=args.camera, calibration=args.calibration)
