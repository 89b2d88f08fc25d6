"""MCAP files (ROS 2 bags, Foxglove recordings) as an ImageSource.

Read with the well-kept libraries only: ``mcap`` (the container), ``mcap_ros2``' decoder
(ROS 2 CDR with ros2msg schemas) and ``mcap_protobuf``' decoder (protobuf) — no CDR is
parsed here. Channels read, by schema name::

    images   sensor_msgs/msg/Image, sensor_msgs/msg/CompressedImage      (ROS 2, CDR)
             foxglove.RawImage, foxglove.CompressedImage                  (protobuf)
    IMU      sensor_msgs/msg/Imu                                          (ROS 2, CDR; in
             a Foxglove file too: Foxglove has no IMU schema)
    camera   sensor_msgs/msg/CameraInfo (intrinsics, if no --calibration)
    extr.    tf2_msgs/msg/TFMessage (/tf_static: camera-IMU extrinsics, if no --calibration)

zenvio's own ``zenvio.sensors.ImuBatch`` channels are not read here (a zenvio recording
is ``--input``). Topics: ``image_topic`` / ``imu_topic``, else the single channel of that
kind; none is a ValueError, several is one listing them. Times: ROS ``header.stamp``
(sec, nanosec), Foxglove ``timestamp``, as int ns on the file's clock; ``t`` is seconds
since ``t0_ns`` (the first image or IMU stamp, whichever is earlier), as the ASL reader.

Encodings: mono8 / 8UC1; rgb8, bgr8, rgba8, bgra8 converted to grey; mono16 / 16UC1
scaled to 8 bits by keeping the top 8 (as the ASL reader and ROS' mono16 -> mono8 do);
CompressedImage jpeg / png (any format cv2.imdecode reads). Anything else (bayer, yuv,
float) is skipped and counted (``encoding``), as are images that do not decode
(``corrupt``), of another size than the calibration's (``size``), outside the IMU
(``outside_imu``) or whose stamp is not after the previous image's (``out_of_order``).
IMU samples whose stamp is not after the previous sample's are dropped and counted
(``imu_skipped``). A file that is not MCAP raises mcap's own error (lifecycle.dispatch
reports it) or, when too short to tell, a ValueError; a missing topic, no images or IMU, or a
bad calibration is a one-line ValueError naming the file and topic.
"""
from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from scipy.spatial.transform import Rotation

from zenvio.protocol.recording import from_ns
from zenvio.sensors import Calibration, CameraModel, ImuData, ImuNoise
from zenvio.sources.asl import _median_rate, _to_grey, read_asl_camera, read_asl_imu, resolve_mav0
from zenvio.sources.base import (
    SKIP_CORRUPT,
    SKIP_ENCODING,
    SKIP_OUT_OF_ORDER,
    SKIP_OUTSIDE_IMU,
    SKIP_SIZE,
    Image,
)
from zenvio.sources.calibration import invert, load_yaml, number, read_kalibr_camera

log = logging.getLogger(__name__)

ROS_IMAGE = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
ROS_COMPRESSED = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage")
FOXGLOVE_RAW = ("foxglove.RawImage",)
FOXGLOVE_COMPRESSED = ("foxglove.CompressedImage",)
IMAGE_SCHEMAS = ROS_IMAGE + ROS_COMPRESSED + FOXGLOVE_RAW + FOXGLOVE_COMPRESSED
IMU_SCHEMAS = ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
CAMERA_INFO_SCHEMAS = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo")
TF_SCHEMAS = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")

# Raw encodings read: name -> (channels, dtype, cv2 conversion to grey or None)
_ENCODINGS = {
    "mono8": (1, np.uint8, None), "8uc1": (1, np.uint8, None),
    "mono16": (1, np.uint16, None), "16uc1": (1, np.uint16, None),
    "rgb8": (3, np.uint8, cv2.COLOR_RGB2GRAY), "bgr8": (3, np.uint8, cv2.COLOR_BGR2GRAY),
    "8uc3": (3, np.uint8, cv2.COLOR_BGR2GRAY),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2GRAY), "bgra8": (4, np.uint8, cv2.COLOR_BGRA2GRAY),
}
# CameraInfo distortion_model -> CameraModel.model (plumb_bob's k3 must be 0)
_ROS_DISTORTION = {"plumb_bob": "radtan", "radtan": "radtan", "equidistant": "equidistant"}


def _reader(fh):
    return make_reader(fh, decoder_factories=[Ros2DecoderFactory(), ProtobufDecoderFactory()])


def _stamp_ns(msg) -> int:
    """A message's own time: ROS header.stamp (sec, nanosec) or Foxglove timestamp (seconds, nanos)."""
    if hasattr(msg, "header"):
        s = msg.header.stamp
        return int(s.sec) * 1_000_000_000 + int(s.nanosec)
    ts = msg.timestamp
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _pick(path: Path, kind: str, flag: str, candidates: dict[str, str], wanted: str | None) -> str | None:
    """The topic of ``kind`` to read: ``wanted`` (must be one of the candidates), else the single one."""
    if wanted is not None:
        if wanted not in candidates:
            have = ", ".join(f"{t} ({s})" for t, s in sorted(candidates.items())) or "none"
            raise ValueError(f"{path}: {flag} {wanted}: no {kind} channel of that topic (the file's {kind} "
                             f"channels: {have})")
        return wanted
    if len(candidates) > 1:
        raise ValueError(f"{path}: {len(candidates)} {kind} channels ({', '.join(sorted(candidates))}): "
                         f"choose one with {flag}")
    return next(iter(candidates), None)


def _grey_from_raw(msg, encoding: str) -> np.ndarray | None:
    """(H, W) uint8 from a ROS Image / foxglove.RawImage, None for an encoding not read."""
    spec = _ENCODINGS.get(encoding.lower())
    if spec is None:
        return None
    ch, dtype, conv = spec
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * ch * item or buf.size < h * step:
        return None
    rows = buf[: h * step].reshape(h, step)[:, : w * ch * item]
    big = bool(getattr(msg, "is_bigendian", False))
    img = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big else "<"))
    img = img.reshape(h, w, ch) if ch > 1 else img.reshape(h, w)
    if conv is not None:
        img = cv2.cvtColor(img, conv)
    return _to_grey(img.astype(dtype))


class McapSource:
    """One image channel and one IMU channel of an MCAP file (an ImageSource, zenvio.sources.base).

    name, calibration, t0_ns, imu (t s since t0_ns), skipped: as ImageSource.
    path: the file. image_topic, imu_topic: the channels read. imu_t_ns (N,) int64: the IMU
    stamps kept. imu_skipped: IMU samples dropped, by reason. ``skipped`` restarts at each
    ``images()`` pass.
    """

    def __init__(self, path: Path, image_topic: str, image_schema: str, imu_topic: str, n_images: int,
                 calibration: Calibration, first_image_ns: int, imu_t_ns: np.ndarray, gyro: np.ndarray,
                 accel: np.ndarray, imu_skipped: dict[str, int]):
        self.path = path
        self.image_topic, self.imu_topic = image_topic, imu_topic
        self._schema = image_schema
        self._n = n_images
        self.name = f"MCAP {path} ({image_topic}, {imu_topic})"
        self.calibration = calibration
        self.imu_t_ns = imu_t_ns
        self.imu_skipped = imu_skipped
        self.t0_ns = int(min(first_image_ns, imu_t_ns[0]))
        self.imu = ImuData(from_ns(imu_t_ns, self.t0_ns), gyro, accel)
        self.skipped: dict[str, int] = {}
        self._logged: set[str] = set()

    def __len__(self) -> int:
        return self._n

    def _skip(self, reason: str, what: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("%s: skipping %s (%s; further ones counted, not logged)", self.name, what, reason)

    def _grey(self, msg) -> tuple[np.ndarray | None, str | None]:
        """(grey image, None) or (None, skip reason)."""
        if self._schema in ROS_COMPRESSED + FOXGLOVE_COMPRESSED:
            try:
                img = cv2.imdecode(np.frombuffer(bytes(msg.data), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            except cv2.error:
                img = None
            grey = _to_grey(img)
            return (grey, None) if grey is not None else (None, SKIP_CORRUPT)
        if msg.encoding.lower() not in _ENCODINGS:
            return None, SKIP_ENCODING
        grey = _grey_from_raw(msg, msg.encoding)
        return (grey, None) if grey is not None else (None, SKIP_CORRUPT)

    def images(self) -> Iterator[Image]:
        """The usable images in time order (the file's log-time order), decoded one at a time."""
        self.skipped.clear()
        cam = self.calibration.camera
        offset_ns = round(self.calibration.time_offset_s * 1e9)
        lo, hi = int(self.imu_t_ns[0]), int(self.imu_t_ns[-1])
        last = None
        with self.path.open("rb") as fh:
            for _schema, _channel, _message, msg in _reader(fh).iter_decoded_messages(topics=[self.image_topic]):
                t_ns = _stamp_ns(msg)
                if last is not None and t_ns <= last:
                    self._skip(SKIP_OUT_OF_ORDER, f"t = {t_ns} ns, not after the previous image's {last} ns")
                    continue
                if not lo <= t_ns + offset_ns <= hi:
                    self._skip(SKIP_OUTSIDE_IMU, f"t = {t_ns} ns outside the IMU's {lo}..{hi} ns")
                    continue
                grey, reason = self._grey(msg)
                if grey is None:
                    what = f"encoding {msg.encoding!r}" if reason == SKIP_ENCODING else "data that does not decode"
                    self._skip(reason, f"t = {t_ns} ns: {what}")
                    continue
                if grey.shape != (cam.height, cam.width):
                    self._skip(SKIP_SIZE, f"t = {t_ns} ns: {grey.shape[1]}x{grey.shape[0]}, the calibration's "
                                          f"{cam.width}x{cam.height}")
                    continue
                last = t_ns
                yield Image(float(from_ns(t_ns, self.t0_ns)), t_ns, grey)


def _camera_info_model(path: Path, topic: str, msg) -> CameraModel:
    dm = str(msg.distortion_model)
    if dm not in _ROS_DISTORTION:
        raise ValueError(f"{path}: {topic}: distortion_model {dm!r} is not supported "
                         f"({', '.join(_ROS_DISTORTION)}); pass --calibration")
    d = [float(x) for x in msg.d]
    if _ROS_DISTORTION[dm] == "radtan":
        if len(d) == 5 and d[4] != 0.0:
            raise ValueError(f"{path}: {topic}: plumb_bob k3 = {d[4]} is not supported (4 coefficients only); "
                             f"pass --calibration")
        d = (d + [0.0] * 4)[:4]
    elif len(d) != 4:
        raise ValueError(f"{path}: {topic}: equidistant needs 4 coefficients, got {len(d)}")
    k = [float(x) for x in msg.k]
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0 or int(msg.width) <= 0 or int(msg.height) <= 0:
        raise ValueError(f"{path}: {topic}: no usable intrinsics (k {k}, {msg.width}x{msg.height}); "
                         f"pass --calibration")
    return CameraModel(int(msg.width), int(msg.height), k[0], k[4], k[2], k[5], tuple(d), _ROS_DISTORTION[dm])


def _tf_edges(reader, topics: list[str]) -> dict[tuple[str, str], np.ndarray]:
    """{(parent, child): T_childToParent (4, 4)} of every transform on the tf_static topics."""
    edges = {}
    for _s, _c, _m, msg in reader.iter_decoded_messages(topics=topics):
        for ts in msg.transforms:
            tr, q = ts.transform.translation, ts.transform.rotation
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            T[:3, 3] = [tr.x, tr.y, tr.z]
            edges[(ts.header.frame_id.strip("/"), ts.child_frame_id.strip("/"))] = T
    return edges


def _tf_camera_to_imu(edges: dict, cam: str, imu: str) -> np.ndarray | None:
    """T_CtoI from a direct tf edge (either way) or two edges from one parent, None if neither."""
    if (imu, cam) in edges:
        return edges[(imu, cam)]
    if (cam, imu) in edges:
        return invert(edges[(cam, imu)])
    for (parent, child), T_CtoB in edges.items():
        if child == cam and (parent, imu) in edges:
            return invert(edges[(parent, imu)]) @ T_CtoB
    return None


def _calibration_from_file(calibration: Path, camera: str) -> tuple[CameraModel, np.ndarray, ImuNoise, float,
                                                                       float | None, float | None]:
    """(model, T_CtoI, noise, time offset, camera rate, IMU rate) from --calibration: an ASL
    dataset folder (its sensor.yaml files) or a Kalibr camchain-imucam YAML (IMU noise:
    zenvio's defaults, ImuNoise(), logged)."""
    if calibration.is_dir():
        mav0 = resolve_mav0(calibration)
        cam = read_asl_camera(mav0 / camera / "sensor.yaml")
        imu = read_asl_imu(mav0 / "imu0" / "sensor.yaml")
        return cam.model, invert(imu.T_ItoB) @ cam.T_CtoB, imu.noise, 0.0, cam.rate_hz, imu.rate_hz
    kal = read_kalibr_camera(calibration, camera)
    log.warning("%s: a camchain holds no IMU noise: using zenvio's defaults %s (pass an ASL mav0 folder "
                "as --calibration for the sensor's own)", calibration, ImuNoise())
    doc = load_yaml(calibration)
    rate = None
    if isinstance(doc.get(camera), dict) and "rate_hz" in doc[camera]:
        rate = number(doc[camera], "rate_hz", calibration, where=camera + ".")
    return kal.model, invert(kal.T_ItoC), ImuNoise(), kal.timeshift_s, rate, None


def open_mcap(path: str | Path, camera: str = "cam0", calibration: str | Path | None = None,
              image_topic: str | None = None, imu_topic: str | None = None) -> McapSource:
    """Open one image channel and the IMU channel of an MCAP file as an ImageSource.

    calibration: an ASL dataset folder (mav0/<camera>/sensor.yaml and mav0/imu0/sensor.yaml:
    camera, extrinsics, IMU noise) or a Kalibr camchain-imucam YAML (camera ``camera``,
    T_cam_imu, timeshift; IMU noise: ImuNoise() defaults). Without it, the camera model comes
    from the file's single CameraInfo channel, the extrinsics from /tf_static (the
    CameraInfo's frame_id and the IMU's, a direct edge or siblings of one parent) and the
    IMU noise is ImuNoise()'s defaults (logged); no extrinsics is a ValueError asking for
    --calibration. Rates: the calibration's rate_hz, else the stamps' median rate.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with path.open("rb") as fh:
        try:
            reader = _reader(fh)
            summary = reader.get_summary()
        except (McapError, struct.error) as exc:  # a short or foreign file
            raise ValueError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
        if summary is not None and summary.channels:
            channels = {c.topic: summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else ""
                        for c in summary.channels.values()}
        else:  # no summary section (an unfinished recording): find the channels by reading the file
            channels = {c.topic: s.name if s is not None else "" for s, c, _m in reader.iter_messages()}
        images = {t: s for t, s in channels.items() if s in IMAGE_SCHEMAS}
        imus = {t: s for t, s in channels.items() if s in IMU_SCHEMAS}
        img_topic = _pick(path, "image", "--image-topic", images, image_topic)
        imu_top = _pick(path, "IMU", "--imu-topic", imus, imu_topic)
        if img_topic is None:
            raise ValueError(f"{path}: no image channel ({', '.join(IMAGE_SCHEMAS)}); the file's channels: "
                             f"{', '.join(f'{t} ({s})' for t, s in sorted(channels.items())) or 'none'}")
        if imu_top is None:
            raise ValueError(f"{path}: no IMU channel ({', '.join(IMU_SCHEMAS)}) next to {img_topic}: "
                             f"zenvio needs the IMU")

        # IMU, in log-time order; a stamp not after the previous one is dropped and counted.
        t_ns, vals, imu_skipped, imu_frame = [], [], {}, None
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[imu_top]):
            ts = _stamp_ns(msg)
            if t_ns and ts <= t_ns[-1]:
                imu_skipped[SKIP_OUT_OF_ORDER] = imu_skipped.get(SKIP_OUT_OF_ORDER, 0) + 1
                continue
            w, a = msg.angular_velocity, msg.linear_acceleration
            v = [w.x, w.y, w.z, a.x, a.y, a.z]
            if not all(np.isfinite(v)):
                imu_skipped["non_finite"] = imu_skipped.get("non_finite", 0) + 1
                continue
            imu_frame = imu_frame or msg.header.frame_id.strip("/")
            t_ns.append(ts)
            vals.append(v)
        if imu_skipped:
            log.warning("%s: %s: dropped IMU samples %s", path, imu_top, imu_skipped)
        if len(t_ns) < 2:
            raise ValueError(f"{path}: {imu_top}: {len(t_ns)} usable IMU samples, need at least 2")
        imu_t_ns = np.asarray(t_ns, dtype=np.int64)
        a = np.asarray(vals, dtype=float)

        # Images: the first stamp (t0), the count and the rate, without decoding the pixels twice.
        first, log_times = None, []
        for _s, _c, m in reader.iter_messages(topics=[img_topic]):
            log_times.append(m.log_time)
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[img_topic]):
            first = _stamp_ns(msg)
            cam_frame = msg.header.frame_id.strip("/") if hasattr(msg, "header") else str(msg.frame_id)
            break
        if first is None:
            raise ValueError(f"{path}: {img_topic}: no image messages")

        if calibration is not None:
            model, T_CtoI, noise, offset, cam_rate, imu_rate = _calibration_from_file(Path(calibration), camera)
        else:
            infos = [t for t, s in channels.items() if s in CAMERA_INFO_SCHEMAS]
            if not infos:
                raise ValueError(f"{path}: no calibration: the file has no CameraInfo channel; pass --calibration "
                                 f"(a Kalibr camchain-imucam YAML or an ASL mav0 folder)")
            info_topic = _pick(path, "CameraInfo", "--calibration", {t: channels[t] for t in infos}, None)
            info = next(msg for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[info_topic]))
            model = _camera_info_model(path, info_topic, info)
            cam_frame = info.header.frame_id.strip("/") or cam_frame
            tfs = [t for t, s in channels.items() if s in TF_SCHEMAS and "static" in t]
            T_CtoI = _tf_camera_to_imu(_tf_edges(reader, tfs), cam_frame, imu_frame or "") if tfs else None
            if T_CtoI is None:
                raise ValueError(f"{path}: {info_topic} gives the camera model but no camera-IMU extrinsics "
                                 f"(no /tf_static transform links {cam_frame!r} and {imu_frame!r}): pass "
                                 f"--calibration (a Kalibr camchain-imucam YAML or an ASL mav0 folder)")
            noise, offset, cam_rate, imu_rate = ImuNoise(), 0.0, None, None
            log.warning("%s: calibration from %s and /tf_static; IMU noise: zenvio's defaults %s",
                        path, info_topic, noise)
    calib = Calibration(
        camera=model, R_CtoI=T_CtoI[:3, :3].copy(), p_CinI=T_CtoI[:3, 3].copy(), imu_noise=noise, pixel_sigma=1.0,
        imu_rate_hz=imu_rate or _median_rate(imu_t_ns),
        camera_rate_hz=cam_rate or _median_rate(np.asarray(log_times, dtype=np.int64)) or Calibration.camera_rate_hz,
        time_offset_s=offset, gravity_mps2=9.81)
    return McapSource(path, img_topic, images[img_topic], imu_top, len(log_times), calib, first, imu_t_ns,
                      np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3:]), imu_skipped)
