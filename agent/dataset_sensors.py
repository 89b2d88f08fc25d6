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
from zenvio.sources.open_source import open_source


@dataclass(frozen=True)
class DatasetOptions:
    """camera: which camera folder of mav0/ (cam0); calibration: a Kalibr camchain-imucam
    YAML overriding the folder's sensor.yaml camera and extrinsics (TUM-VI); frontend: the
    tracker's options. For an MCAP file (zenvio.sources.mcap_bag): calibration is a Kalibr
    camchain-imucam YAML or an ASL mav0 folder (else the file's CameraInfo and /tf_static),
    camera the camera it names; image_topic / imu_topic pick the channels (None: the single
    one)."""

    camera: str = "cam0"
    calibration: str | None = None
    frontend: FrontendOptions = field(default_factory=FrontendOptions)
    image_topic: str | None = None
    imu_topic: str | None = None


def open_dataset(path: str | Path, options: DatasetOptions | None = None):
    """The ImageSource of ``path``: a file ending in .mcap -> zenvio.sources.mcap_bag, else an
    ASL dataset folder (zenvio.sources.asl)."""
    o = options or DatasetOptions()
    return open_source(path, o.camera, o.calibration, o.image_topic, o.imu_topic)


def dataset_sensors(path: str | Path, agent_id: int, options: DatasetOptions | None = None,
                    progress=None) -> tuple[AgentSensors, dict]:
    """(AgentSensors, front-end report) of a dataset folder (EuRoC / TUM-VI ASL layout) or an
    MCAP file (ROS 2 / Foxglove images and sensor_msgs/Imu).

    progress: optional callable(images done, images listed) while the front-end runs.
    The report: frames tracked, tracks_per_frame_mean, ms_per_frame_mean / p95,
    survival_mean, skipped (by reason) — zenvio.agent.frontend.source_tracks.track_source.
    """
    o = options or DatasetOptions()
    source = open_dataset(path, o)
    total = len(source)
    frames, report = track_source(source, agent_id, o.frontend,
                                  None if progress is None else (lambda k, _frame: progress(k, total)))
    if not frames:
        raise ValueError(f"{source.name}: no image could be tracked (skipped: {dict(source.skipped)})")
    sensors = AgentSensors(agent_id=int(agent_id), calibration=source.calibration, initial=None, imu=source.imu,
                           frames=frames, frame_mode="own", t0_ns=int(source.t0_ns))
    return sensors, report


def add_dataset_args(parser) -> None:
    """The dataset-source flags: --dataset PATH (repeatable: one agent each), --camera, --calibration,
    --image-topic, --imu-topic."""
    g = parser.add_argument_group("dataset source (EuRoC / TUM-VI ASL folders, ROS 2 / Foxglove MCAP files)")
    g.add_argument("--dataset", action="append", default=[], metavar="PATH",
                   help="a dataset folder in the ASL layout (holding mav0/) or an MCAP file (FILE.mcap); "
                        "repeat for several agents")
    g.add_argument("--camera", default="cam0", help="the camera folder of mav0/ to track (default cam0)")
    g.add_argument("--calibration", metavar="YAML",
                   help="a Kalibr camchain-imucam YAML overriding the folders' camera and extrinsics (TUM-VI); "
                        "for an MCAP file also an ASL mav0 folder (camera, extrinsics, IMU noise)")
    g.add_argument("--image-topic", metavar="TOPIC",
                   help="an MCAP file's image channel (default: the single one)")
    g.add_argument("--imu-topic", metavar="TOPIC",
                   help="an MCAP file's sensor_msgs/Imu channel (default: the single one)")


def dataset_options_from_args(args) -> DatasetOptions:
    return DatasetOptions(camera=args.camera, calibration=args.calibration,
                          image_topic=getattr(args, "image_topic", None), imu_topic=getattr(args, "imu_topic", None))
