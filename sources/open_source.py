"""One entry to every recorded sensor source: a path ending in ``.mcap`` is an MCAP file
(ROS 2 / Foxglove images and sensor_msgs/Imu: zenvio.sources.mcap_bag), anything else an ASL
dataset folder (EuRoC / TUM-VI: zenvio.sources.asl). Used by ``--dataset`` (agent.dataset_sensors),
``zenvio track`` and ``zenvio publish-sensors``."""
from __future__ import annotations

from pathlib import Path

from zenvio.sources.asl import open_asl
from zenvio.sources.mcap_bag import open_mcap


def open_source(path: str | Path, camera: str = "cam0", calibration: str | Path | None = None,
                image_topic: str | None = None, imu_topic: str | None = None):
    """The ImageSource (zenvio.sources.base) of ``path``; the topics apply to MCAP files only."""
    if str(path).lower().endswith(".mcap"):
        return open_mcap(path, camera, calibration, image_topic, imu_topic)
    if image_topic or imu_topic:
        raise ValueError(f"{path}: --image-topic / --imu-topic select channels of an MCAP file, "
                         "not of a dataset folder")
    return open_asl(path, camera, calibration)
