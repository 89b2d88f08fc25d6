"""The interface every sensor source implements: calibration, IMU stream, images in time order.

Dataset folders (zenvio.sources.asl) and MCAP files (zenvio.sources.mcap_bag) implement it;
live streams will.
Times: ``t`` float seconds since the source's ``t0_ns``, on the source's own clock (the
camera's stamps as the source wrote them: the IMU's clock reads ``t +
calibration.time_offset_s``, zenvio.sensors.Calibration). No ground truth here: a dataset's
ground truth is read by zenvio.eval only (ARCHITECTURE.md "Floors").
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from zenvio.sensors import Calibration, ImuData

# Reasons an image source skips a frame (the keys of ImageSource.skipped).
SKIP_MISSING_FILE = "missing_file"   # listed, but no image file
SKIP_CORRUPT = "corrupt"             # the file does not decode as an image
SKIP_SIZE = "size"                   # not the calibration's resolution
SKIP_OUTSIDE_IMU = "outside_imu"     # before the first or after the last IMU sample
SKIP_ENCODING = "encoding"           # a pixel encoding the reader does not read (MCAP: bayer, yuv, float)
SKIP_OUT_OF_ORDER = "out_of_order"   # a stamp not after the previous image's (MCAP)
SKIP_REASONS = (SKIP_MISSING_FILE, SKIP_CORRUPT, SKIP_SIZE, SKIP_OUTSIDE_IMU, SKIP_ENCODING, SKIP_OUT_OF_ORDER)


@dataclass
class Image:
    """One camera image: t s since the source's t0, t_ns the source's own stamp (epoch ns for
    datasets), image (H, W) uint8 grey."""

    t: float
    t_ns: int
    image: np.ndarray


@runtime_checkable
class ImageSource(Protocol):
    """A source of one camera's images and its device's IMU.

    name: for messages ("EuRoC folder /path/..."). calibration: the device's camera model,
    extrinsics, IMU noise and rates. t0_ns: the source clock at t = 0 (the first camera or
    IMU stamp, whichever is earlier). imu: t (N,) s since t0, gyro (N, 3) rad/s, accel
    (N, 3) m/s^2. skipped: frames ``images()`` skipped, by reason (SKIP_REASONS).
    """

    name: str
    calibration: Calibration
    t0_ns: int
    imu: ImuData
    skipped: dict[str, int]

    def images(self) -> Iterator[Image]:
        """The usable images in time order; what cannot be used is skipped and counted."""
        ...
