"""Sensor recordings in MCAP (protobuf schemas from ``protocol/proto/sensors.proto``).

``write_sensors(writer, sensors)`` writes agents' sensor channels to an open
``mcap_protobuf.writer.Writer``; ``read_sensors(path)`` reads them back into
``AgentSensors`` — only the sensor channels, never ground truth. Channel table:
``sim/RECORDING.md``. Times: float seconds in process, int64 ns on the wire, on the
source's clock: a file's times are ``t0_ns + round(t * 1e9)`` with the agents' t0_ns
(``AgentSensors.t0_ns``, the source clock at the process's t = 0) in the metadata record
``zenvio.clock``; a recording without it has t0_ns = 0.
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Iterable

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from zenvio.protocol import sensors_pb2 as pb
from zenvio.sensors import (
    CAMERA_MODELS,
    AgentSensors,
    Calibration,
    CameraFrame,
    CameraModel,
    ImuData,
    ImuNoise,
    InitialState,
)

log = logging.getLogger(__name__)

# 2: the camera model ("radtan" | "equidistant"; 1 wrote "pinhole-radtan"), no init
#    channel for an agent without an initial state, the "zenvio.clock" metadata record.
SCHEMA_VERSION = 2
DECODABLE_VERSIONS = (1, 2)  # every recording zenvio has written
CLOCK_METADATA = "zenvio.clock"  # {"t0_ns": "<int>"}
_V1_CAMERA_MODELS = {"": "radtan", "pinhole-radtan": "radtan"}
IMU_BATCH_S = 0.1  # IMU samples per message: ~0.1 s


def topic(agent_id: int, name: str) -> str:
    """Channel name of an agent: /agent/<id>/<name>."""
    return f"/agent/{int(agent_id)}/{name}"


SENSOR_CHANNELS = ("calibration", "init", "imu", "camera")
_AGENT_TOPIC = re.compile(r"^/agent/(\d+)/(calibration|init|imu|camera)$")


def to_ns(t, t0_ns: int = 0) -> np.ndarray:
    """Float seconds -> int64 ns (rounded), plus the integer t0_ns (exact)."""
    ns = np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64)
    return ns + np.int64(t0_ns) if t0_ns else ns


def from_ns(t_ns, t0_ns: int = 0) -> np.ndarray:
    """Int64 ns (minus the integer t0_ns, exact) -> float seconds."""
    ns = np.asarray(t_ns, dtype=np.int64)
    return (ns - np.int64(t0_ns) if t0_ns else ns) / 1e9


def _b(a, dtype) -> bytes:
    return np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def _arr(b: bytes, dtype, cols: int | None = None) -> np.ndarray:
    a = np.frombuffer(b, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
    return a.reshape(-1, cols) if cols else a


def _log_time(t_ns: int) -> int:
    return max(int(t_ns), 0)  # MCAP log times are unsigned


# ----------------------------------------------------------------------------- encode


def encode_calibration(agent_id: int, c: Calibration, frame_mode: str) -> pb.Calibration:
    cam = c.camera
    return pb.Calibration(
        schema_version=SCHEMA_VERSION, agent_id=agent_id,
        camera=pb.CameraModel(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx,
                              cy=cam.cy, distortion=list(cam.distortion), model=cam.model),
        R_CtoI=np.asarray(c.R_CtoI, float).ravel().tolist(), p_CinI=np.asarray(c.p_CinI, float).tolist(),
        imu_noise=pb.ImuNoise(gyro_white=c.imu_noise.gyro_white, gyro_walk=c.imu_noise.gyro_walk,
                              accel_white=c.imu_noise.accel_white, accel_walk=c.imu_noise.accel_walk),
        pixel_sigma=c.pixel_sigma, imu_rate_hz=c.imu_rate_hz, camera_rate_hz=c.camera_rate_hz,
        time_offset_s=c.time_offset_s, gravity_mps2=c.gravity_mps2, frame_mode=frame_mode)


def encode_initial(agent_id: int, s: InitialState, frame_mode: str, t0_ns: int = 0) -> pb.InitialState:
    P = np.asarray(s.covariance, float)
    L = np.linalg.cholesky(0.5 * (P + P.T))
    return pb.InitialState(
        schema_version=SCHEMA_VERSION, agent_id=agent_id, t_ns=int(to_ns(s.t, t0_ns)),
        q_ItoG=list(map(float, s.q_ItoG)), p_IinG=list(map(float, s.p_IinG)),
        v_IinG=list(map(float, s.v_IinG)), bg=list(map(float, s.bg)), ba=list(map(float, s.ba)),
        covariance_chol=_b(L, np.float64), frame_mode=frame_mode)


def encode_frame(agent_id: int, f: CameraFrame, t0_ns: int = 0) -> pb.CameraFrame:
    return pb.CameraFrame(
        schema_version=SCHEMA_VERSION, agent_id=agent_id, t_ns=int(to_ns(f.t, t0_ns)),
        count=len(f.track_ids), track_ids=_b(f.track_ids, np.int64), uv=_b(f.uv, np.float64),
        descriptors=_b(f.descriptors, np.uint8))


def imu_batches(agent_id: int, imu: ImuData, t0_ns: int = 0) -> Iterable[pb.ImuBatch]:
    """ImuBatch messages of ~IMU_BATCH_S each (times t0_ns + round(t * 1e9))."""
    n = len(imu.t)
    if n == 0:
        return
    rate = 1.0 / float(np.median(np.diff(imu.t))) if n > 1 else 1.0
    step = max(1, int(round(rate * IMU_BATCH_S)))
    t_ns = to_ns(imu.t, t0_ns)
    for a in range(0, n, step):
        b = min(n, a + step)
        yield pb.ImuBatch(schema_version=SCHEMA_VERSION, agent_id=agent_id, count=b - a,
                          t_ns=_b(t_ns[a:b], np.int64), gyro=_b(imu.gyro[a:b], np.float64),
                          accel=_b(imu.accel[a:b], np.float64))


def recording_t0_ns(sensors: list[AgentSensors]) -> int:
    """The one t0_ns of the agents of a recording (they share the process's clock)."""
    t0s = sorted({int(s.t0_ns) for s in sensors})
    if len(t0s) > 1:
        raise ValueError(f"agents' t0_ns differ ({', '.join(map(str, t0s))}): a recording has one clock")
    return t0s[0] if t0s else 0


def write_sensors(writer, sensors: list[AgentSensors]) -> int:
    """Write every agent's sensor channels to an mcap_protobuf Writer; returns messages written.

    Times are written on the source's clock, ``t0_ns + round(t * 1e9)`` (exact integer
    addition), and t0_ns (one for all agents) goes in the metadata record ``zenvio.clock``.
    An agent without an initial state (``initial`` None) gets no init message.
    Log times: calibration/init at the first IMU time, IMU batches at their last
    sample, frames at their time (so a time-ordered replay has each frame's IMU first).
    """
    t0_ns = recording_t0_ns(sensors)
    writer.add_metadata(CLOCK_METADATA, {"t0_ns": str(t0_ns)})
    count = 0
    for s in sensors:
        aid = int(s.agent_id)
        if len(s.imu.t):
            t_first = s.imu.t[0]
        elif s.initial is not None:
            t_first = s.initial.t
        else:
            t_first = s.frames[0].t if s.frames else 0.0
        t0 = int(to_ns(t_first, t0_ns))
        writer.write_message(topic(aid, "calibration"), encode_calibration(aid, s.calibration, s.frame_mode),
                             log_time=_log_time(t0), publish_time=_log_time(t0))
        count += 1
        if s.initial is not None:
            writer.write_message(topic(aid, "init"), encode_initial(aid, s.initial, s.frame_mode, t0_ns),
                                 log_time=_log_time(t0), publish_time=_log_time(t0))
            count += 1
        for seq, msg in enumerate(imu_batches(aid, s.imu, t0_ns)):
            t_last = int(np.frombuffer(msg.t_ns, "<i8")[-1])
            writer.write_message(topic(aid, "imu"), msg, log_time=_log_time(t_last),
                                 publish_time=_log_time(t_last), sequence=seq)
            count += 1
        for seq, f in enumerate(s.frames):
            msg = encode_frame(aid, f, t0_ns)
            writer.write_message(topic(aid, "camera"), msg, log_time=_log_time(msg.t_ns),
                                 publish_time=_log_time(msg.t_ns), sequence=seq)
            count += 1
    return count


def write_sensors_file(path: str | Path, sensors: list[AgentSensors]) -> int:
    """A sensors-only recording (no ground truth) at ``path``; returns messages written."""

    path = Path(path)
    if not path.parent.exists():
        raise FileNotFoundError(f"output directory does not exist: {path.parent}")
    with path.open("wb") as fh:
        writer = Writer(fh)
        n = write_sensors(writer, sensors)
        writer.finish()
    return n


# ----------------------------------------------------------------------------- decode


def _check_version(msg, where: str) -> None:
    if msg.schema_version not in DECODABLE_VERSIONS:
        raise ValueError(f"{where}: schema_version {msg.schema_version}, this zenvio reads "
                         f"{', '.join(map(str, DECODABLE_VERSIONS))}")


def _camera_model_name(m: pb.Calibration) -> str:
    name = m.camera.model
    if m.schema_version == 1:  # "pinhole-radtan", the one model then
        if name not in _V1_CAMERA_MODELS:
            raise ValueError(f"camera model {name!r} in a schema_version 1 calibration")
        return _V1_CAMERA_MODELS[name]
    name = name or "radtan"
    if name not in CAMERA_MODELS:
        raise ValueError(f"camera model {name!r}: expected one of {', '.join(CAMERA_MODELS)}")
    return name


def decode_calibration(m: pb.Calibration) -> Calibration:
    c = m.camera
    n = m.imu_noise
    return Calibration(
        camera=CameraModel(int(c.width), int(c.height), c.fx, c.fy, c.cx, c.cy, tuple(c.distortion),
                           _camera_model_name(m)),
        R_CtoI=np.array(m.R_CtoI, float).reshape(3, 3), p_CinI=np.array(m.p_CinI, float),
        imu_noise=ImuNoise(n.gyro_white, n.gyro_walk, n.accel_white, n.accel_walk),
        pixel_sigma=m.pixel_sigma, imu_rate_hz=m.imu_rate_hz, camera_rate_hz=m.camera_rate_hz,
        time_offset_s=m.time_offset_s, gravity_mps2=m.gravity_mps2)


def decode_initial(m: pb.InitialState, t0_ns: int = 0) -> InitialState:
    L = _arr(m.covariance_chol, np.float64).reshape(15, 15)
    return InitialState(float(from_ns(m.t_ns, t0_ns)), np.array(m.q_ItoG, float), np.array(m.p_IinG, float),
                        np.array(m.v_IinG, float), np.array(m.bg, float), np.array(m.ba, float), L @ L.T)


def decode_frame(m: pb.CameraFrame, t0_ns: int = 0) -> CameraFrame:
    return CameraFrame(float(from_ns(m.t_ns, t0_ns)), _arr(m.track_ids, np.int64), _arr(m.uv, np.float64, 2),
                       _arr(m.descriptors, np.uint8, 32))


_MAGIC = b"\x89MCAP0\r\n"


def is_complete(path: str | Path) -> bool:
    """Whether an MCAP file ends with its footer and magic (a recording killed before
    ``finish`` does not: ``iter_messages`` then salvages it)."""
    path = Path(path)
    with path.open("rb") as fh:
        head = fh.read(len(_MAGIC))
        if head != _MAGIC or path.stat().st_size < 2 * len(_MAGIC) + 29:
            return False
        fh.seek(-len(_MAGIC), 2)
        return fh.read() == _MAGIC


def _salvage(path: Path, topics) -> list[tuple]:
    """The messages of a truncated MCAP up to its last complete record (chunk), read
    sequentially; logs how many were salvaged."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out, why = [], "its end"
    with path.open("rb") as fh:
        try:
            for record in StreamReader(fh, record_size_limit=path.stat().st_size).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    ch = channels[record.channel_id]
                    if topics is None or ch.topic in topics:
                        out.append((schemas.get(ch.schema_id), ch, record))
        except Exception as exc:  # the truncation (or corruption) ends the salvage
            why = f"{type(exc).__name__} {exc}".strip()
    if not out and not channels:
        raise ValueError(f"{path}: not a readable MCAP recording (nothing before the truncation: {why})")
    log.warning("%s: truncated recording (no footer; stopped at %s): salvaged %d messages up to its last "
                "complete chunk", path, why[:120], len(out))
    out.sort(key=lambda x: x[2].log_time)
    return out


def iter_messages(path: str | Path, topics: list[str] | None = None):
    """(schema or None, channel, message) of a recording in log-time order. A file truncated
    before its footer (a killed recorder) is read up to its last complete chunk, with a logged
    warning saying how many messages were salvaged; an unreadable one raises ValueError
    naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    if not is_complete(path):
        yield from _salvage(path, set(topics) if topics is not None else None)
        return
    with path.open("rb") as fh:
        try:
            yield from make_reader(fh).iter_messages(topics=topics, log_time_order=True)
        except Exception as exc:  # corrupt files: name the file
            if isinstance(exc, (ValueError, FileNotFoundError)):
                raise
            raise ValueError(f"{path}: not a readable MCAP recording ({exc})") from None


def iter_decoded(path: str | Path, topics: list[str] | None = None):
    """(topic, log_time_ns, message) for the recording's protobuf messages (a truncated
    file: up to its last complete chunk, as ``iter_messages``)."""

    factory, decoders = DecoderFactory(), {}
    for schema, channel, message in iter_messages(path, topics):
        key = (channel.message_encoding, schema.id if schema else 0)
        if key not in decoders:
            decoders[key] = factory.decoder_for(channel.message_encoding, schema)
            if decoders[key] is None:
                raise ValueError(f"{path}: {channel.topic}: no decoder for {channel.message_encoding!r}")
        yield channel.topic, message.log_time, decoders[key](message.data)


def list_topics(path: str | Path) -> list[str]:
    """Sorted channel topics of a recording (from its summary)."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    try:
        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception as exc:
        raise ValueError(f"{path}: not a readable MCAP recording ({exc})") from None
    return sorted({ch.topic for ch in summary.channels.values()} if summary else set())


def read_clock(path: str | Path) -> int:
    """t0_ns of a recording (its "zenvio.clock" metadata record; 0 without one, as every
    recording of schema_version 1)."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    try:
        with path.open("rb") as fh:
            records = [m.metadata for m in make_reader(fh).iter_metadata() if m.name == CLOCK_METADATA]
    except Exception as exc:
        raise ValueError(f"{path}: not a readable MCAP recording ({exc})") from None
    if not records:
        return 0
    if len(records) > 1:
        raise ValueError(f"{path}: {len(records)} {CLOCK_METADATA} metadata records, expected one")
    try:
        return int(records[0]["t0_ns"])
    except (KeyError, ValueError):
        raise ValueError(f"{path}: {CLOCK_METADATA} metadata {json.dumps(records[0])}: expected "
                         '{"t0_ns": "<int>"}') from None


def read_sensors(path: str | Path) -> list[AgentSensors]:
    """Read every agent's sensor channels (calibration, init, imu, camera), sorted by id.

    Times come back on the process's clock (the file's minus ``read_clock``'s t0_ns, which
    each AgentSensors carries); an agent without an init message gets ``initial`` None.
    Ground-truth channels are never read. Raises ValueError naming the file when the
    calibration is missing or a message has an unknown schema version.
    """
    path = Path(path)
    topics = list_topics(path)
    t0_ns = read_clock(path)
    wanted = [t for t in topics if _AGENT_TOPIC.match(t)]
    parts: dict[int, dict] = {}
    for tp, _lt, msg in iter_decoded(path, wanted):
        aid, kind = _AGENT_TOPIC.match(tp).groups()
        _check_version(msg, f"{path}: {tp}")
        d = parts.setdefault(int(aid), {"imu": [], "camera": []})
        if kind in ("imu", "camera"):
            d[kind].append(msg)
        else:
            d[kind] = msg
    out = []
    for aid in sorted(parts):
        d = parts[aid]
        if "calibration" not in d:
            raise ValueError(f"{path}: agent {aid} has no {topic(aid, 'calibration')} message")
        imu_msgs = sorted(d["imu"], key=lambda m: int(np.frombuffer(m.t_ns[:8], "<i8")[0]) if m.count else 0)
        if imu_msgs:
            t = np.concatenate([_arr(m.t_ns, np.int64) for m in imu_msgs])
            gyro = np.concatenate([_arr(m.gyro, np.float64, 3) for m in imu_msgs])
            accel = np.concatenate([_arr(m.accel, np.float64, 3) for m in imu_msgs])
        else:
            t, gyro, accel = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        frames = [decode_frame(m, t0_ns) for m in sorted(d["camera"], key=lambda m: m.t_ns)]
        try:
            calibration = decode_calibration(d["calibration"])
        except ValueError as exc:
            raise ValueError(f"{path}: {topic(aid, 'calibration')}: {exc}") from None
        initial = decode_initial(d["init"], t0_ns) if "init" in d else None
        out.append(AgentSensors(aid, calibration, initial, ImuData(from_ns(t, t0_ns), gyro, accel), frames,
                                d["calibration"].frame_mode or "shared", t0_ns))
    if not out:
        raise ValueError(f"{path}: no agent sensor channels (/agent/<id>/imu, ...) in this recording")
    return out
