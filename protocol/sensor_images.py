"""Raw camera images on the wire: zv/<fleet>/agent/<id>/sensors/{image,image_raw}
(protocol/keys.py IMAGE_CHANNELS, README "Live images").

Plain Foxglove protobuf messages (package ``foxglove``, foxglove-schemas-protobuf), so a
device written in any language with a protobuf library publishes them without zenvio's
CRC framing:

* ``sensors/image``: ``foxglove.CompressedImage`` — ``timestamp`` (the image's time on the
  device's clock, the clock its IMU samples use), ``format`` "png" or "jpeg", ``data`` the
  file bytes; grey or colour (colour is converted to grey);
* ``sensors/image_raw``: ``foxglove.RawImage`` — ``timestamp``, ``width``, ``height``,
  ``encoding`` "mono8", ``step`` (bytes per row, >= width), ``data``.

A put may carry an 8-byte attachment: the publisher's wall clock at the put, int64
little-endian nanoseconds since the Unix epoch (``wall_attachment``), from which a
receiver on a synchronized clock measures the latency from publish.
"""
from __future__ import annotations

import struct

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError

from zenvio.protocol.codec import ProtocolError

MAX_IMAGE_BYTES = 32 * 1024 * 1024  # a 4k x 4k grey raw image with headroom; larger ones are refused
FORMATS = ("png", "jpeg")


def _stamp_ns(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _set_stamp(ts, t_ns: int) -> None:
    ts.seconds, ts.nanos = divmod(int(t_ns), 1_000_000_000)


def encode_compressed(t_ns: int, data: bytes, fmt: str, frame_id: str = "cam0") -> bytes:
    """PNG / JPEG file bytes as a serialized foxglove.CompressedImage (sensors/image)."""
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: expected one of {FORMATS}")
    m = CompressedImage(frame_id=frame_id, data=bytes(data), format=fmt)
    _set_stamp(m.timestamp, t_ns)
    return m.SerializeToString()


def encode_raw(t_ns: int, image: np.ndarray, frame_id: str = "cam0") -> bytes:
    """An (H, W) uint8 image as a serialized foxglove.RawImage, mono8 (sensors/image_raw)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim != 2:
        raise ValueError(f"encode_raw: a grey (H, W) image, got shape {img.shape}")
    m = RawImage(frame_id=frame_id, width=img.shape[1], height=img.shape[0], encoding="mono8",
                 step=img.shape[1], data=img.tobytes())
    _set_stamp(m.timestamp, t_ns)
    return m.SerializeToString()


def decode_image(channel: str, payload) -> tuple[int, np.ndarray]:
    """(t_ns, (H, W) uint8 grey image) of a sensors/image or sensors/image_raw payload.
    Raises ProtocolError (reason size / parse / format) for anything else."""
    data = bytes(payload)
    if len(data) > MAX_IMAGE_BYTES:
        raise ProtocolError(f"{channel}: {len(data)} bytes exceeds the limit of {MAX_IMAGE_BYTES}", reason="size")
    m = CompressedImage() if channel == "image" else RawImage()
    try:
        m.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise ProtocolError(f"{channel}: protobuf parse failed: {exc}", reason="parse") from None
    if channel == "image":
        if m.format not in FORMATS:
            raise ProtocolError(f"image: format {m.format!r}, expected one of {FORMATS}", reason="format")
        img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_UNCHANGED) if m.data else None
        if img is None:
            raise ProtocolError(f"image: the {m.format} data does not decode", reason="format")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.dtype != np.uint8:
            img = (img >> 8).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
        return _stamp_ns(m.timestamp), img
    if m.encoding != "mono8":
        raise ProtocolError(f"image_raw: encoding {m.encoding!r}, only 'mono8' is read", reason="format")
    w, h, step = int(m.width), int(m.height), int(m.step or m.width)
    if w <= 0 or h <= 0 or step < w or len(m.data) < step * (h - 1) + w:
        raise ProtocolError(f"image_raw: {len(m.data)} bytes for {w}x{h} step {step}", reason="format")
    rows = np.frombuffer(m.data, np.uint8, count=step * (h - 1) + w)
    img = np.lib.stride_tricks.as_strided(rows, (h, w), (step, 1)).copy()
    return _stamp_ns(m.timestamp), img


def wall_attachment(wall_ns: int) -> bytes:
    """The 8-byte publish-time attachment: int64 little-endian ns since the Unix epoch."""
    return struct.pack("<q", int(wall_ns))


def wall_from_attachment(attachment) -> int | None:
    """The publisher's wall clock of a put (ns), or None without a readable attachment."""
    if attachment is None:
        return None
    raw = bytes(attachment)
    return struct.unpack("<q", raw)[0] if len(raw) == 8 else None
