"""Raw images on the wire (protocol/sensor_images.py, keys.IMAGE_CHANNELS)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from zenvio.protocol import codec, keys, messages, sensor_images
from zenvio.protocol.codec import ProtocolError
from zenvio.sensors import Calibration, CameraModel, ImuNoise


def _image(seed=0, shape=(48, 64)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_png_jpeg_and_mono8_images_decode_to_the_grey_image_and_its_time():
    img, t_ns = _image(), 1403715273262142976
    png = cv2.imencode(".png", img)[1].tobytes()
    t, back = sensor_images.decode_image("image", sensor_images.encode_compressed(t_ns, png, "png"))
    assert t == t_ns and np.array_equal(back, img)
    t, back = sensor_images.decode_image("image_raw", sensor_images.encode_raw(t_ns, img))
    assert t == t_ns and np.array_equal(back, img)
    colour = cv2.imencode(".jpg", np.dstack([img] * 3))[1].tobytes()
    t, back = sensor_images.decode_image("image", sensor_images.encode_compressed(5, colour, "jpeg"))
    assert t == 5 and back.shape == img.shape and back.dtype == np.uint8


@pytest.mark.parametrize("channel, payload, reason", [
    ("image", b"\xff\xff\xff", "parse"),
    ("image", sensor_images.encode_compressed(1, b"not a png", "png"), "format"),
    ("image_raw", sensor_images.encode_raw(1, _image())[:-100], "parse"),
    ("image_raw", RawImage(width=64, height=48, encoding="mono8", data=b"\0" * 10).SerializeToString(), "format"),
    ("image_raw", RawImage(width=4, height=2, encoding="rgb8", data=b"\0" * 24).SerializeToString(), "format"),
    ("image", b"\0" * (sensor_images.MAX_IMAGE_BYTES + 1), "size"),
])
def test_bad_images_are_refused_with_a_reason(channel, payload, reason):
    with pytest.raises(ProtocolError) as exc:
        sensor_images.decode_image(channel, payload)
    assert exc.value.reason == reason


def test_image_and_calibration_keys():
    assert keys.sensor_key("f", "a", "image") == "zv/f/agent/a/sensors/image"
    p = keys.parse_key("zv/f/agent/a/sensors/image_raw")
    assert (p.kind, p.member, p.topic, p.message_type) == ("sensors", "a", "image_raw", None)
    assert keys.message_type_for_key("zv/f/agent/a/sensors/calibration") == "SensorCalibration"
    cal = Calibration(CameraModel(64, 48, 50.0, 50.0, 32.0, 24.0), np.eye(3), np.zeros(3),
                      ImuNoise(1e-3, 1e-4, 1e-2, 1e-3))
    back = codec.decode("SensorCalibration", codec.encode(messages.SensorCalibration("a", cal)))
    assert back.agent_id == "a" and back.frame_mode == "own" and back.calibration.camera == cal.camera
    assert sensor_images.wall_from_attachment(sensor_images.wall_attachment(123)) == 123
    assert sensor_images.wall_from_attachment(None) is None
