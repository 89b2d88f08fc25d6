"""A sensor source replayed live over Zenoh as a raw-image device (``zenvio publish-sensors``).

What a camera + IMU device publishes for ``zenvio agent --sensors-from-zenoh`` (README
"Live images"), on zv/<fleet>/agent/<id>/sensors/...:

* ``calibration``: zenvio.v1.SensorCalibration, first and again every
  ``calibration_every_s`` (wall) so that an agent started later gets it;
* ``imu``: zenvio.v1.ImuSamples, before each image the samples up to and at its time;
* ``image``: foxglove.CompressedImage (PNG, lossless) or, with ``raw``, ``image_raw``:
  foxglove.RawImage mono8; each put's attachment is the wall clock at the put
  (protocol/sensor_images.py).

Times on the wire are int64 ns since the source's t0 (its first camera or IMU stamp),
IMU and images on one clock. Paced at real time x ``speed`` (sensor time), or as fast as
possible (speed None). ``loops`` > 1 repeats the images (and the IMU between them) that
many times, every time shifted by the slice's length plus one frame period: a short slice
(the 6 frames of tests/data/euroc_micro_v1_01) becomes a longer stream; the tracker sees a
jump at each wrap.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
import zenoh

from zenvio.protocol import codec, keys, messages, sensor_images
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config
from zenvio.sensors import ImuData

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PublishOptions:
    """fleet / agent_id: key chunks; speed: x real time (None: as fast as possible); loops:
    passes over the images; raw: RawImage mono8 instead of PNG CompressedImage;
    calibration_every_s: wall seconds between calibration re-sends; wait_timeout_s: how
    long to wait for a subscriber to the images before starting (then starts anyway);
    linger_s: stay up after the last put so that it is delivered."""

    fleet: str = "default"
    agent_id: str = "0"
    speed: float | None = 1.0
    loops: int = 1
    raw: bool = False
    calibration_every_s: float = 1.0
    wait_timeout_s: float = 20.0
    linger_s: float = 0.5

    def __post_init__(self):
        keys.validate_name(self.fleet, "fleet")
        keys.validate_name(self.agent_id, "agent id")
        if self.speed is not None and not self.speed > 0:
            raise ValueError(f"speed {self.speed!r}: must be > 0")
        if int(self.loops) < 1:
            raise ValueError(f"loops {self.loops!r}: must be >= 1")


def _stream(source, loops: int):
    """(sensor time s, ImuData after the previous image up to and at it, (t_ns, grey image),
    index in the pass) per image over every pass (module docstring)."""
    imu = source.imu
    t_imu, gyro, accel = imu.t, imu.gyro, imu.accel
    first = list(source.images()) if loops > 1 else None
    period = 0.0
    if first:
        ft = np.array([im.t for im in first])
        dt = float(np.median(np.diff(ft))) if len(ft) > 1 else 1.0 / max(source.calibration.camera_rate_hz, 1.0)
        lo, period = float(ft[0]), float(ft[-1] - ft[0]) + dt
        head = imu.t <= lo + period                   # the first pass: everything up to its end
        base = (imu.t > lo) & head                    # every later pass: (first frame, + period]
        t_imu = np.concatenate([imu.t[head]] + [imu.t[base] + k * period for k in range(1, loops)])
        gyro = np.concatenate([imu.gyro[head]] + [imu.gyro[base]] * (loops - 1))
        accel = np.concatenate([imu.accel[head]] + [imu.accel[base]] * (loops - 1))
    cursor = 0
    for k in range(loops):
        for i, im in enumerate(first if first is not None else source.images()):
            t = im.t + k * period
            end = max(cursor, int(np.searchsorted(t_imu, t, side="right")))
            batch = ImuData(t_imu[cursor:end], gyro[cursor:end], accel[cursor:end])
            cursor = end
            yield t, batch, (round(t * 1e9), im.image), i


def publish_source(source, options: PublishOptions, zenoh_options: ZenohOptions,
                   stop: threading.Event | None = None, progress=None) -> dict:
    """Publish ``source`` (a zenvio.sources ImageSource) as module docstring; returns
    {"images_published", "imu_samples", "imu_batches", "calibrations", "sensor_s", "wall_s",
    "waited_for_subscriber"}."""
    o = options
    stop = stop or threading.Event()
    aid = o.agent_id
    calib_msg = codec.encode(messages.SensorCalibration(aid, source.calibration, "own"))
    channel = "image_raw" if o.raw else "image"
    out = {"images_published": 0, "imu_samples": 0, "imu_batches": 0, "calibrations": 0, "sensor_s": 0.0,
           "wall_s": 0.0, "waited_for_subscriber": False, "image_channel": channel}
    block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
    with zenoh.open(build_config(zenoh_options)) as session:
        # IMU and calibration reliable and blocking (a lost IMU batch changes the estimate);
        # images dropped under congestion, as a camera would rather than stall.
        pub_cal = session.declare_publisher(keys.sensor_key(o.fleet, aid, "calibration"),
                                            encoding=encoding_for("SensorCalibration"), congestion_control=block)
        pub_imu = session.declare_publisher(keys.sensor_key(o.fleet, aid, "imu"),
                                            encoding=encoding_for("ImuSamples"), congestion_control=block)
        pub_img = session.declare_publisher(
            keys.sensor_key(o.fleet, aid, channel), congestion_control=drop,
            encoding=zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(keys.IMAGE_CHANNELS[channel]))
        deadline = time.monotonic() + o.wait_timeout_s
        while not pub_img.matching_status.matching and time.monotonic() < deadline and not stop.is_set():
            time.sleep(0.02)
        out["waited_for_subscriber"] = bool(pub_img.matching_status.matching)
        if not out["waited_for_subscriber"]:
            log.warning("publish-sensors: no subscriber to %s after %.0f s; publishing anyway",
                        keys.sensor_key(o.fleet, aid, channel), o.wait_timeout_s)
        pub_cal.put(calib_msg)
        out["calibrations"] += 1
        last_cal = time.monotonic()
        wall0 = time.monotonic()
        t_first = None
        seq = 0
        png_of: dict[int, bytes] = {}  # with loops > 1 each image is PNG-encoded once
        for t, imu, (t_ns, image), i in _stream(source, int(o.loops)):
            if t_first is None:
                t_first = t
            if o.speed is not None:
                due = wall0 + (t - t_first) / o.speed
                while not stop.is_set() and time.monotonic() < due:
                    stop.wait(min(due - time.monotonic(), 0.1))
            if stop.is_set():
                break
            if time.monotonic() - last_cal >= o.calibration_every_s:
                pub_cal.put(calib_msg)
                out["calibrations"] += 1
                last_cal = time.monotonic()
            if len(imu.t):
                pub_imu.put(codec.encode(messages.ImuSamples(aid, seq, imu)))
                seq += 1
                out["imu_batches"] += 1
                out["imu_samples"] += len(imu.t)
            if o.raw:
                payload = sensor_images.encode_raw(t_ns, image)
            else:
                png = png_of.get(i)
                if png is None:
                    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    if not ok:
                        raise ValueError("publish-sensors: PNG encoding failed")
                    png = buf.tobytes()
                    if o.loops > 1:
                        png_of[i] = png
                payload = sensor_images.encode_compressed(t_ns, png, "png")
            pub_img.put(payload, attachment=sensor_images.wall_attachment(time.time_ns()))
            out["images_published"] += 1
            out["sensor_s"] = float(t - t_first)
            if progress is not None:
                progress(out["images_published"], 0)
        out["wall_s"] = time.monotonic() - wall0
        stop.wait(o.linger_s)
        for pub in (pub_cal, pub_imu, pub_img):
            pub.undeclare()
    return out
