"""Encode and decode zenvio's wire messages (protocol/proto/messages.proto).

One function pair for every message: ``encode(msg) -> bytes`` dispatches on the dataclass
type; ``decode(kind, payload) -> dataclass`` checks, in order, the size limit, the
trailing CRC-32 (so truncation and corruption are caught even where protobuf would parse
a prefix), the protobuf parse, the schema version, then every array's dtype / length /
finiteness. Anything wrong raises :class:`ProtocolError` — the only error a receiver
has to catch.

Covariances travel as standard deviations plus the lower Cholesky factor of the
correlation matrix (P = D L L^T D), so every decoded covariance is positive
semi-definite by construction, whatever the bytes said. A decoded StateSummary keeps
that (checked, finite) factor and builds P = D L L^T D on the first read of
``.covariance`` (then caches it), so a receiver that only needs the means, or drops the
message, does not pay the O(n^3) product; re-encoding an unread one reuses the factor.

A well-formed StateSummary (the message that arrives every 0.5 s, on cold caches) is
decoded by one compiled call, protocol/_summary_fast.pyx; whatever it does not take
goes through upb and the field-by-field decoder, which it agrees with (tests).
"""
from __future__ import annotations

import functools
import math
import struct
import sys

import numpy as np
from google.protobuf.message import DecodeError

# zlib's CRC-32 (same polynomial, same bits), computed with ISA-L's carry-less multiply
# kernels: 18 kB in ~2 µs instead of zlib's ~9 (a StateSummary's CRC was a quarter of its
# cold decode).
from isal.isal_zlib import crc32
from scipy.linalg.lapack import dpotrf

from zenvio.protocol import messages_pb2 as pb
from zenvio.protocol.messages import (
    AgentInfo,
    AgentTransform,
    CameraObservations,
    FeatureHistoryRequest,
    FeatureHistoryResponse,
    HistoryRequest,
    HistoryWindow,
    ImuSamples,
    Keyframe,
    MergeResult,
    SensorCalibration,
    SensorInit,
    SessionAnchor,
    StateSummary,
)
from zenvio.sensors import (
    CAMERA_MODELS,
    DESCRIPTOR_BYTES,
    Calibration,
    CameraFrame,
    CameraModel,
    ImuData,
    ImuNoise,
    InitialState,
)

try:  # compiled by deploy/setup.sh (setup.py); the pure-Python decoders give the same results
    from zenvio.protocol._summary_fast import decode_state_summary as _fast_state_summary
except ImportError:  # pragma: no cover - a checkout that was never built
    _fast_state_summary = None

# 2: compact arrays — HistoryWindow observations (u2 clone index, i4 track id offsets,
#    f4 xy: 14 instead of 32 bytes each) and IMU (f4), Keyframe keypoints (f4 xy, i4 track
#    id offsets: 44 instead of 56 bytes each with the descriptor).
# 3: CameraModel.model ("radtan" | "equidistant"); a version-2 camera is radtan.
# 4: the sender's session epoch (AgentInfo, StateSummary, Keyframe, HistoryWindow); a
#    version-2 or 3 message has none: epoch 0, "unknown".
# 5: MergeResult.anchors (SessionAnchor: an agent's own frame in the session frame at its
#    newest merged keyframe); a version-4 MergeResult has none.
SCHEMA_VERSION = 5
# What decode takes: this version and the ones before it (a hub's stored history holds
# version-2 to 4 payloads; they differ only in the camera model, the epoch and the anchors).
DECODABLE_VERSIONS = (2, 3, 4, 5)
_OLDER_VERSIONS = frozenset(v for v in DECODABLE_VERSIONS if v != SCHEMA_VERSION)
PROTO_PACKAGE = "zenvio.v1"

# Tag of `fixed32 crc32 = 1000` (field 1000, wire type 5) as a varint: 0xC5 0x3E.
_CRC_TAG = b"\xc5\x3e"
_CRC_LEN = len(_CRC_TAG) + 4


class ProtocolError(ValueError):
    """A payload that is not a valid zenvio message (size, CRC, parse, version, arrays).

    ``reason`` is a short stable category ("size", "crc", "parse", "version", "field",
    "type") for counting; the message says what and where.
    """

    def __init__(self, message: str, reason: str = "field"):
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------- covariance on the wire


class _CovFactor:
    """A decoded, already validated covariance P = D L L^T D kept as its factor.

    std (n,) "<f8" and tri (n(n+1)/2,) "<f4" or "<f8" (bits 32 or 64): the wire's own
    immutable bytes, the standard deviations and the lower triangle of L row by row; kept
    as bytes so that a decode makes no array of them and a relay re-sends them as they are.
    """

    __slots__ = ("n", "std", "tri", "bits")

    def __init__(self, n: int, std: bytes, tri: bytes, bits: int):
        self.n, self.std, self.tri, self.bits = n, std, tri, bits

    def matrix(self) -> np.ndarray:
        """(n, n) float64 P = D L L^T D, PSD by construction (a Gram matrix)."""
        n = self.n
        L = np.zeros((n, n))
        L.ravel()[_tri_index(n)] = np.frombuffer(self.tri, _F4 if self.bits == 32 else _F8)
        std = np.frombuffer(self.std, _F8)
        if self.bits == 32:
            # Renormalise rows so that diag(L L^T) = 1 exactly despite float32 rounding; stays PSD.
            norms = np.sqrt(np.einsum("ij,ij->i", L, L))
            norms[norms == 0] = 1.0
            std = std / norms
        A = L * std[:, None]
        return A @ A.T


# Size limits (bytes) per type, checked before parsing. Generous for real use (a
# 400 Hz, 2 s window with 2000 observations is ~100 kB) but bounded so that a bad or
# hostile payload cannot make a node allocate without limit.
DEFAULT_MAX_BYTES: dict[str, int] = {
    "AgentInfo": 64 * 1024,
    "StateSummary": 2 * 1024 * 1024,
    "Keyframe": 1024 * 1024,
    "HistoryWindow": 8 * 1024 * 1024,
    "MergeResult": 1024 * 1024,
    "FeatureHistoryRequest": 256 * 1024,
    "FeatureHistoryResponse": 8 * 1024 * 1024,
    "HistoryRequest": 4 * 1024,
    "SensorInit": 64 * 1024,
    "SensorCalibration": 64 * 1024,
    "ImuSamples": 4 * 1024 * 1024,
    "CameraObservations": 4 * 1024 * 1024,
}

# --------------------------------------------------------------------------- helpers


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def _s(t_ns: int) -> float:
    return t_ns * 1e-9


def _ns_array(t: np.ndarray) -> bytes:
    return np.round(np.asarray(t, dtype=np.float64) * 1e9).astype("<i8").tobytes()


@functools.lru_cache(maxsize=64)
def _i8_struct(k: int) -> struct.Struct:
    return struct.Struct(f"<{k}q")


def _ns_bytes_short(t) -> bytes:
    """As :func:`_ns_array` for a few times (a window's clones): the same products and
    round-half-even in Python floats and struct, without four numpy calls; anything
    unusual (not finite, too large) goes to :func:`_ns_array` and gets what it gives."""
    v = t.tolist() if type(t) is np.ndarray and t.ndim == 1 and t.dtype is _NATIVE_DT["f8"] else None
    if v is None or len(v) > 64:
        return _ns_array(t)
    try:
        return _i8_struct(len(v)).pack(*[round(x * 1e9) for x in v])
    except (ValueError, OverflowError, struct.error):  # NaN, inf, beyond int64
        return _ns_array(t)


# Wire (little-endian) and native dtype per wire code, looked up once, not per field.
_LITTLE_ENDIAN = sys.byteorder == "little"  # wire order = native: fast paths view the bytes as they are
# On a little-endian host the wire dtypes are numpy's native singletons (newbyteorder("<")
# would make equal but distinct objects, and _pack's identity test would never match).
_WIRE_DT = {c: np.dtype(c) if _LITTLE_ENDIAN else np.dtype(c).newbyteorder("<")
            for c in ("f8", "f4", "i8", "i4", "u2", "u1")}
_NATIVE_DT = {c: np.dtype(c) for c in _WIRE_DT}
_F8, _F4 = _WIRE_DT["f8"], _WIRE_DT["f4"]
# StateSummary's compiled fast path (protocol/_summary_fast.pyx) copies the wire's bytes
# into native arrays: only where those are the same.
FAST_STATE_DECODER = _fast_state_summary is not None and _LITTLE_ENDIAN


def _pack(arr, dtype: str, shape_tail: tuple[int, ...], name: str) -> bytes:
    if type(arr) is np.ndarray and arr.dtype is _WIRE_DT[dtype] and arr.flags.c_contiguous \
            and not arr.size % math.prod(shape_tail):
        return arr.tobytes()  # already the wire layout: one call (small arrays are call-bound)
    a = np.asarray(arr)
    if a.size == 0:
        return b""
    a = a.reshape((-1,) + shape_tail) if shape_tail else a.reshape(-1)
    return np.ascontiguousarray(a, dtype=_WIRE_DT[dtype]).tobytes()


def _view(data: bytes, dtype: str, shape_tail: tuple[int, ...], name: str, count: int | None = None) -> np.ndarray:
    """Little-endian bytes -> read-only array (n, *shape_tail) viewing ``data`` (which
    must be immutable ``bytes``); checks length, expected row count and finiteness (floats)."""
    dt = _WIRE_DT[dtype]
    row = math.prod(shape_tail)
    if len(data) % (dt.itemsize * row):
        raise ProtocolError(f"{name}: {len(data)} bytes is not a whole number of {dtype}{shape_tail} rows")
    a = np.frombuffer(data, dtype=dt)
    n = a.size // row
    if count is not None and n != count:
        raise ProtocolError(f"{name}: {n} rows, expected {count}")
    if shape_tail:
        a = a.reshape((n,) + shape_tail)
    if dt.kind == "f" and not np.isfinite(a).all():
        raise ProtocolError(f"{name}: non-finite values")
    return a


def _unpack(data: bytes, dtype: str, shape_tail: tuple[int, ...], name: str, count: int | None = None) -> np.ndarray:
    """As :func:`_view`, but a writable native-dtype copy (what message fields hold)."""
    return _view(data, dtype, shape_tail, name, count).astype(_NATIVE_DT[dtype], copy=True)


def _pack_ids(ids, name: str) -> tuple[int, bytes]:
    """Track ids (N,) -> (smallest, i4 offsets from it): ids of one message span seconds of
    tracks, so 4 bytes each instead of 8 whatever their size."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    base = int(ids.min()) if len(ids) else 0
    if len(ids) and int(ids.max()) - base >= 2**31:
        raise ProtocolError(f"{name}: the track ids span 2^31 or more")
    return base, _pack(ids - base, "i4", (), name)


def _unpack_ids(data: bytes, base: int, name: str, count: int | None = None) -> np.ndarray:
    return _unpack(data, "i4", (), name, count=count).astype(np.int64) + int(base)


def _fixed(data: bytes, n: int, name: str) -> np.ndarray:
    return _unpack(data, "f8", (), name, count=n)


@functools.lru_cache(maxsize=64)
def _tri_index(n: int) -> np.ndarray:
    """Flat indices (n(n+1)/2,) of the lower triangle of an (n, n) C-order matrix in wire
    order (row by row); a take() / put with them beats a boolean mask."""
    rows, cols = np.tril_indices(n)
    idx = rows * n + cols
    idx.setflags(write=False)
    return idx


def _chol_psd(corr: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a correlation matrix; a tiny diagonal jitter is added
    if it is singular (PSD but not PD). Raises ProtocolError if it is indefinite."""
    n = corr.shape[0]
    for jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6):
        try:
            return np.linalg.cholesky(corr + jitter * np.eye(n))
        except np.linalg.LinAlgError:
            continue
    raise ProtocolError("covariance is not positive semi-definite", reason="field")


def _put_chol(out: pb.Covariance, P: np.ndarray, bits: int) -> bool:
    """Fast path of :func:`_enc_cov` for a finite (n, n) P: the Cholesky of P itself
    (P = C C^T, C = D L), then L = D^-1 C; False (``out`` untouched) if P is not positive
    definite. Like numpy.linalg.cholesky it reads only P's lower triangle (P is a
    covariance: symmetric up to rounding), so no symmetrised copy. LAPACK is called
    directly on the Fortran view P.T (dpotrf copies it, P is not touched):
    P.T = U^T U with U upper, so C = U^T is (U in Fortran order).T."""
    c, info = dpotrf(P.T, lower=0, clean=0)
    if info != 0:
        return False
    std = np.sqrt(P.diagonal())  # > 0: P_jj = sum_k C_jk^2 and C_jj > 0
    c /= std  # column j of c (Fortran U) is row j of C: now L = D^-1 C, in place
    out.std = std.astype(_F8, copy=False).tobytes()
    # the lower triangle of L, row by row
    out.corr_chol = c.T.ravel().take(_tri_index(P.shape[0])).astype(_F4 if bits == 32 else _F8).tobytes()
    return True


def _enc_cov(out: pb.Covariance, P, name: str, bits: int = 64) -> None:
    if isinstance(P, _CovFactor) and P.bits == bits:
        # A decoded, never-read covariance being re-sent: its factor is already checked.
        out.dim, out.corr_bits = P.n, bits
        out.std, out.corr_chol = P.std, P.tri
        return
    if isinstance(P, _CovFactor):
        P = P.matrix()
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise ProtocolError(f"{name}: expected a square matrix, got shape {P.shape}")
    n = P.shape[0]
    out.dim = n
    out.corr_bits = bits
    if n == 0:
        return
    flat = P.reshape(-1)
    # flat.flat is finite only if every entry is (inf and NaN propagate): one BLAS call, the
    # cheapest check numpy has (a summary goes out alone every 0.5 s: cold caches). A huge
    # finite P that overflows it takes the element-wise check.
    tried = math.isfinite(flat.dot(flat))
    if tried and _put_chol(out, P, bits):
        return
    if not tried and not np.isfinite(P).all():
        raise ProtocolError(f"{name}: non-finite covariance")
    var = P.diagonal()
    if not tried and (var > 0).all() and _put_chol(out, P, bits):
        return
    if (var < 0).any():
        raise ProtocolError(f"{name}: negative variance")
    std = np.sqrt(var)
    S = 0.5 * (P + P.T)
    # Slow path (singular P or exactly known states): factor the correlation matrix.
    zero = std <= 0.0
    inv = np.where(zero, 0.0, 1.0 / np.where(zero, 1.0, std))
    corr = S * inv[:, None] * inv[None, :]
    # A zero-variance state is uncorrelated with everything (exactly known).
    corr[zero, :] = 0.0
    corr[:, zero] = 0.0
    corr[np.diag_indices(n)] = 1.0
    L = _chol_psd(corr)
    out.std = std.astype("<f8").tobytes()
    out.corr_chol = L.ravel().take(_tri_index(n)).astype("<f4" if bits == 32 else "<f8").tobytes()


def _dec_cov_factor(msg: pb.Covariance, name: str, dim: int | None = None) -> _CovFactor:
    """Validate a wire covariance (dimension, corr_bits, lengths, finiteness, std >= 0)
    and keep it as its factor; every check that can fail happens here, none later."""
    n = int(msg.dim)
    if dim is not None and n != dim:
        raise ProtocolError(f"{name}: dimension {n}, expected {dim}")
    if n > 4096:
        raise ProtocolError(f"{name}: dimension {n} too large", reason="size")
    if n == 0:
        return _CovFactor(0, b"", b"", 64)
    bits = msg.corr_bits
    if bits not in (32, 64):
        raise ProtocolError(f"{name}: corr_bits {bits} (expected 32 or 64)")
    std_b, tri_b = msg.std, msg.corr_chol
    std = _view(std_b, "f8", (), f"{name}.std", count=n)
    if (std < 0).any():
        raise ProtocolError(f"{name}.std: negative standard deviation")
    _view(tri_b, "f4" if bits == 32 else "f8", (), f"{name}.corr_chol", count=n * (n + 1) // 2)
    return _CovFactor(n, std_b, tri_b, bits)


def _dec_cov(msg: pb.Covariance, name: str, dim: int | None = None) -> np.ndarray:
    """Validated (n, n) covariance, built at once (the small 6x6 ones)."""
    return _dec_cov_factor(msg, name, dim).matrix()


def _enc_calib(out: pb.SensorModel, c: Calibration) -> None:
    cam = c.camera
    out.camera.width, out.camera.height = int(cam.width), int(cam.height)
    out.camera.fx, out.camera.fy, out.camera.cx, out.camera.cy = cam.fx, cam.fy, cam.cx, cam.cy
    out.camera.distortion[:] = [float(d) for d in cam.distortion]
    out.camera.model = cam.model
    out.R_CtoI = _pack(c.R_CtoI, "f8", (3, 3), "R_CtoI")
    out.p_CinI = _pack(c.p_CinI, "f8", (3,), "p_CinI")
    n = c.imu_noise
    out.imu_noise.gyro_white, out.imu_noise.gyro_walk = n.gyro_white, n.gyro_walk
    out.imu_noise.accel_white, out.imu_noise.accel_walk = n.accel_white, n.accel_walk
    out.pixel_sigma = c.pixel_sigma
    out.imu_rate_hz = c.imu_rate_hz
    out.camera_rate_hz = c.camera_rate_hz
    out.time_offset_s = c.time_offset_s
    out.gravity_mps2 = c.gravity_mps2


def _dec_calib(m: pb.SensorModel) -> Calibration:
    if len(m.camera.distortion) != 4:
        raise ProtocolError(f"sensors.camera.distortion: {len(m.camera.distortion)} values, expected 4")
    vals = [m.camera.fx, m.camera.fy, m.camera.cx, m.camera.cy, m.pixel_sigma, m.imu_rate_hz,
            m.camera_rate_hz, m.time_offset_s, m.gravity_mps2, *m.camera.distortion]
    if not np.all(np.isfinite(vals)):
        raise ProtocolError("sensors: non-finite value")
    model = m.camera.model or "radtan"  # absent (version 2) or empty: radtan
    if model not in CAMERA_MODELS:
        raise ProtocolError(f"sensors.camera.model: {model!r}, expected one of {', '.join(CAMERA_MODELS)}")
    cam = CameraModel(int(m.camera.width), int(m.camera.height), m.camera.fx, m.camera.fy,
                      m.camera.cx, m.camera.cy, tuple(float(d) for d in m.camera.distortion), model)
    noise = ImuNoise(m.imu_noise.gyro_white, m.imu_noise.gyro_walk, m.imu_noise.accel_white, m.imu_noise.accel_walk)
    return Calibration(
        camera=cam,
        R_CtoI=_unpack(m.R_CtoI, "f8", (3, 3), "sensors.R_CtoI", count=1)[0],
        p_CinI=_unpack(m.p_CinI, "f8", (3,), "sensors.p_CinI", count=1)[0],
        imu_noise=noise,
        pixel_sigma=m.pixel_sigma,
        imu_rate_hz=m.imu_rate_hz,
        camera_rate_hz=m.camera_rate_hz,
        time_offset_s=m.time_offset_s,
        gravity_mps2=m.gravity_mps2,
    )


def _rows(a, name: str) -> int:
    return 0 if np.asarray(a).size == 0 else len(np.asarray(a))


# --------------------------------------------------------------------------- per type


def _enc_AgentInfo(x: AgentInfo) -> pb.AgentInfo:
    m = pb.AgentInfo(agent_id=x.agent_id, role=x.role, software_version=x.software_version,
                     variant=x.variant, frame_mode=x.frame_mode, epoch=int(x.epoch))
    m.capabilities[:] = list(x.capabilities)
    if x.calibration is not None:
        _enc_calib(m.sensors, x.calibration)
    return m


def _dec_AgentInfo(m: pb.AgentInfo) -> AgentInfo:
    return AgentInfo(m.agent_id, m.role, m.software_version, list(m.capabilities),
                     _dec_calib(m.sensors) if m.HasField("sensors") else None, m.variant, m.frame_mode,
                     int(m.epoch))


def _enc_StateSummary(x: StateSummary, cov_bits: int = 32) -> pb.StateSummary:
    K, S = _rows(x.clone_t, "clone_t"), _rows(x.slam_ids, "slam_ids")
    m = pb.StateSummary(agent_id=x.agent_id, seq=int(x.seq), t_ns=_ns(x.t), epoch=int(x.epoch))
    m.imu_state = _pack(x.imu_state, "f8", (), "imu_state")
    m.clone_t_ns = _ns_bytes_short(x.clone_t)
    m.clone_q_ItoG = _pack(x.clone_q_ItoG, "f8", (4,), "clone_q_ItoG")
    m.clone_p_IinG = _pack(x.clone_p_IinG, "f8", (3,), "clone_p_IinG")
    m.slam_ids = _pack(x.slam_ids, "i8", (), "slam_ids")
    m.slam_p_FinG = _pack(x.slam_p_FinG, "f8", (3,), "slam_p_FinG")
    dim = 15 + 6 * K + 3 * S
    cov = x.__dict__["covariance"]  # the factor itself if decoded and never read
    shape = (cov.n, cov.n) if isinstance(cov, _CovFactor) else np.shape(cov)
    if shape != (dim, dim):
        raise ProtocolError(f"StateSummary.covariance: shape {shape}, expected ({dim}, {dim})")
    _enc_cov(m.covariance, cov, "StateSummary.covariance", bits=cov_bits)
    return m


def _dec_StateSummary(m: pb.StateSummary) -> StateSummary:
    """Field by field: the reference for protocol/_summary_fast.pyx, and what decodes
    (or names the field of) any summary that its fast path leaves alone."""
    clone_t = _unpack(m.clone_t_ns, "i8", (), "clone_t_ns") * 1e-9
    K = len(clone_t)
    slam_ids = _unpack(m.slam_ids, "i8", (), "slam_ids")
    S = len(slam_ids)
    return StateSummary(
        agent_id=m.agent_id, seq=int(m.seq), t=_s(m.t_ns),
        imu_state=_fixed(m.imu_state, 16, "imu_state"),
        clone_t=clone_t,
        clone_q_ItoG=_unpack(m.clone_q_ItoG, "f8", (4,), "clone_q_ItoG", count=K),
        clone_p_IinG=_unpack(m.clone_p_IinG, "f8", (3,), "clone_p_IinG", count=K),
        slam_ids=slam_ids,
        slam_p_FinG=_unpack(m.slam_p_FinG, "f8", (3,), "slam_p_FinG", count=S),
        covariance=_dec_cov_factor(m.covariance, "covariance", dim=15 + 6 * K + 3 * S),
        epoch=int(m.epoch),
    )


def _enc_Keyframe(x: Keyframe) -> pb.Keyframe:
    m = pb.Keyframe(agent_id=x.agent_id, frame_id=int(x.frame_id), t_ns=_ns(x.t), epoch=int(x.epoch))
    m.q_ItoG = _pack(x.q_ItoG, "f8", (), "q_ItoG")
    m.p_IinG = _pack(x.p_IinG, "f8", (), "p_IinG")
    _enc_cov(m.pose_covariance, x.pose_covariance, "Keyframe.pose_covariance")
    m.track_base, m.track_ids = _pack_ids(x.track_ids, "Keyframe.track_ids")
    m.keypoints = _pack(x.keypoints, "f4", (2,), "keypoints")
    m.descriptors = _pack(x.descriptors, "u1", (DESCRIPTOR_BYTES,), "descriptors")
    return m


def _dec_Keyframe(m: pb.Keyframe) -> Keyframe:
    ids = _unpack_ids(m.track_ids, m.track_base, "track_ids")
    M = len(ids)
    return Keyframe(
        agent_id=m.agent_id, frame_id=int(m.frame_id), t=_s(m.t_ns),
        q_ItoG=_fixed(m.q_ItoG, 4, "q_ItoG"), p_IinG=_fixed(m.p_IinG, 3, "p_IinG"),
        pose_covariance=_dec_cov(m.pose_covariance, "pose_covariance", dim=6),
        track_ids=ids,
        keypoints=_unpack(m.keypoints, "f4", (2,), "keypoints", count=M).astype(np.float64),
        descriptors=_unpack(m.descriptors, "u1", (DESCRIPTOR_BYTES,), "descriptors", count=M),
        epoch=int(m.epoch),
    )


def _enc_HistoryWindow(x: HistoryWindow) -> pb.HistoryWindow:
    K = _rows(x.clone_t, "clone_t")
    m = pb.HistoryWindow(agent_id=x.agent_id, window_id=int(x.window_id),
                         t_start_ns=_ns(x.t_start), t_end_ns=_ns(x.t_end), epoch=int(x.epoch))
    m.clone_t_ns = _ns_array(x.clone_t)
    m.clone_q_ItoG = _pack(x.clone_q_ItoG, "f8", (4,), "clone_q_ItoG")
    m.clone_p_IinG = _pack(x.clone_p_IinG, "f8", (3,), "clone_p_IinG")
    if np.shape(x.clone_covariance) != (6 * K, 6 * K):
        raise ProtocolError(f"HistoryWindow.clone_covariance: shape {np.shape(x.clone_covariance)}, expected ({6 * K}, {6 * K})")
    _enc_cov(m.clone_covariance, x.clone_covariance, "HistoryWindow.clone_covariance", bits=32)
    m.slam_ids = _pack(x.slam_ids, "i8", (), "slam_ids")
    m.slam_p_FinG = _pack(x.slam_p_FinG, "f8", (3,), "slam_p_FinG")
    # Observations dominate a window: u2 clone index (K <= 65535), track ids as i4 offsets
    # from the window's smallest (one window spans seconds of tracks), xy in f4 (normalized
    # coordinates: 1e-7 relative, ~1e-4 px) — 14 bytes per observation instead of 32.
    obs_clone = np.asarray(x.obs_clone, dtype=np.int64).reshape(-1)
    if len(obs_clone) and (obs_clone.min() < 0 or obs_clone.max() >= min(K, 65536)):
        raise ProtocolError(f"HistoryWindow.obs_clone: index out of range [0, {min(K, 65536)})")
    m.obs_clone = _pack(obs_clone, "u2", (), "obs_clone")
    m.obs_track_base, m.obs_track_ids = _pack_ids(x.obs_track_ids, "HistoryWindow.obs_track_ids")
    m.obs_uv = _pack(x.obs_uv, "f4", (2,), "obs_uv")
    m.obs_descriptors = _pack(x.obs_descriptors, "u1", (DESCRIPTOR_BYTES,), "obs_descriptors")
    m.imu_t_ns = _ns_array(x.imu_t)
    # f4 IMU: 1e-7 relative, far below any IMU's noise; halves the window's IMU bytes
    m.imu_gyro = _pack(x.imu_gyro, "f4", (3,), "imu_gyro")
    m.imu_accel = _pack(x.imu_accel, "f4", (3,), "imu_accel")
    return m


def _dec_HistoryWindow(m: pb.HistoryWindow) -> HistoryWindow:
    clone_t = _unpack(m.clone_t_ns, "i8", (), "clone_t_ns") * 1e-9
    K = len(clone_t)
    slam_ids = _unpack(m.slam_ids, "i8", (), "slam_ids")
    obs_clone = _unpack(m.obs_clone, "u2", (), "obs_clone").astype(np.int64)
    N = len(obs_clone)
    if N and obs_clone.max() >= K:
        raise ProtocolError(f"obs_clone: index out of range [0, {K})")
    imu_t = _unpack(m.imu_t_ns, "i8", (), "imu_t_ns") * 1e-9
    L = len(imu_t)
    desc = _unpack(m.obs_descriptors, "u1", (DESCRIPTOR_BYTES,), "obs_descriptors")
    if len(desc) not in (0, N):
        raise ProtocolError(f"obs_descriptors: {len(desc)} rows, expected 0 or {N}")
    return HistoryWindow(
        agent_id=m.agent_id, window_id=int(m.window_id), t_start=_s(m.t_start_ns), t_end=_s(m.t_end_ns),
        clone_t=clone_t,
        clone_q_ItoG=_unpack(m.clone_q_ItoG, "f8", (4,), "clone_q_ItoG", count=K),
        clone_p_IinG=_unpack(m.clone_p_IinG, "f8", (3,), "clone_p_IinG", count=K),
        clone_covariance=_dec_cov(m.clone_covariance, "clone_covariance", dim=6 * K),
        slam_ids=slam_ids,
        slam_p_FinG=_unpack(m.slam_p_FinG, "f8", (3,), "slam_p_FinG", count=len(slam_ids)),
        obs_clone=obs_clone,
        obs_track_ids=_unpack_ids(m.obs_track_ids, m.obs_track_base, "obs_track_ids", count=N),
        obs_uv=_unpack(m.obs_uv, "f4", (2,), "obs_uv", count=N).astype(np.float64),
        imu_t=imu_t,
        imu_gyro=_unpack(m.imu_gyro, "f4", (3,), "imu_gyro", count=L).astype(np.float64),
        imu_accel=_unpack(m.imu_accel, "f4", (3,), "imu_accel", count=L).astype(np.float64),
        obs_descriptors=desc if len(desc) else np.zeros((0, DESCRIPTOR_BYTES), np.uint8),
        epoch=int(m.epoch),
    )


def _enc_MergeResult(x: MergeResult) -> pb.MergeResult:
    m = pb.MergeResult(hub_id=x.hub_id, seq=int(x.seq), t_ns=_ns(x.t), root_agent=x.root_agent,
                       iterations=int(x.iterations), constraint_dim=int(x.constraint_dim),
                       common_features=int(x.common_features), solve_time_s=float(x.solve_time_s))
    for tr in x.transforms:
        t = m.transforms.add(agent_id=tr.agent_id)
        t.q_AtoRoot = _pack(tr.q_AtoRoot, "f8", (), "q_AtoRoot")
        t.p_AinRoot = _pack(tr.p_AinRoot, "f8", (), "p_AinRoot")
        _enc_cov(t.covariance, tr.covariance, f"MergeResult.transforms[{tr.agent_id}].covariance")
    for k, v in x.stats.items():
        m.stats[str(k)] = float(v)
    for an in x.anchors:
        a = m.anchors.add(agent_id=an.agent_id, t_ns=_ns(an.t), epoch=int(an.epoch))
        a.q_AtoSession = _pack(an.q_AtoSession, "f8", (), "q_AtoSession")
        a.p_AinSession = _pack(an.p_AinSession, "f8", (), "p_AinSession")
        _enc_cov(a.covariance, an.covariance, f"MergeResult.anchors[{an.agent_id}].covariance")
    return m


def _dec_MergeResult(m: pb.MergeResult) -> MergeResult:
    trs = [
        AgentTransform(t.agent_id, _fixed(t.q_AtoRoot, 4, f"transforms[{i}].q_AtoRoot"),
                       _fixed(t.p_AinRoot, 3, f"transforms[{i}].p_AinRoot"),
                       _dec_cov(t.covariance, f"transforms[{i}].covariance", dim=6))
        for i, t in enumerate(m.transforms)
    ]
    anchors = [
        SessionAnchor(a.agent_id, _s(a.t_ns), _fixed(a.q_AtoSession, 4, f"anchors[{i}].q_AtoSession"),
                      _fixed(a.p_AinSession, 3, f"anchors[{i}].p_AinSession"),
                      _dec_cov(a.covariance, f"anchors[{i}].covariance", dim=6), int(a.epoch))
        for i, a in enumerate(m.anchors)
    ]
    return MergeResult(m.hub_id, int(m.seq), _s(m.t_ns), m.root_agent, trs, int(m.iterations),
                       int(m.constraint_dim), int(m.common_features), float(m.solve_time_s), dict(m.stats), anchors)


def _enc_FeatureHistoryRequest(x: FeatureHistoryRequest) -> pb.FeatureHistoryRequest:
    return pb.FeatureHistoryRequest(requester_id=x.requester_id, request_id=int(x.request_id),
                                    track_ids=_pack(x.track_ids, "i8", (), "track_ids"),
                                    t_start_ns=_ns(x.t_start), t_end_ns=_ns(x.t_end))


def _dec_FeatureHistoryRequest(m: pb.FeatureHistoryRequest) -> FeatureHistoryRequest:
    return FeatureHistoryRequest(m.requester_id, int(m.request_id), _unpack(m.track_ids, "i8", (), "track_ids"),
                                 _s(m.t_start_ns), _s(m.t_end_ns))


def _enc_FeatureHistoryResponse(x: FeatureHistoryResponse) -> pb.FeatureHistoryResponse:
    return pb.FeatureHistoryResponse(agent_id=x.agent_id, request_id=int(x.request_id),
                                     obs_t_ns=_ns_array(x.obs_t),
                                     obs_track_ids=_pack(x.obs_track_ids, "i8", (), "obs_track_ids"),
                                     obs_uv=_pack(x.obs_uv, "f8", (2,), "obs_uv"), error=x.error)


def _dec_FeatureHistoryResponse(m: pb.FeatureHistoryResponse) -> FeatureHistoryResponse:
    t = _unpack(m.obs_t_ns, "i8", (), "obs_t_ns") * 1e-9
    N = len(t)
    return FeatureHistoryResponse(m.agent_id, int(m.request_id), t,
                                  _unpack(m.obs_track_ids, "i8", (), "obs_track_ids", count=N),
                                  _unpack(m.obs_uv, "f8", (2,), "obs_uv", count=N), m.error)


def _enc_HistoryRequest(x: HistoryRequest) -> pb.HistoryRequest:
    return pb.HistoryRequest(requester_id=x.requester_id, request_id=int(x.request_id),
                             t_start_ns=_ns(x.t_start), t_end_ns=_ns(x.t_end), agent_id=x.agent_id)


def _dec_HistoryRequest(m: pb.HistoryRequest) -> HistoryRequest:
    return HistoryRequest(m.requester_id, int(m.request_id), _s(m.t_start_ns), _s(m.t_end_ns), m.agent_id)


def _enc_SensorInit(x: SensorInit) -> pb.SensorInit:
    i = x.initial
    m = pb.SensorInit(agent_id=x.agent_id, t_ns=_ns(i.t), frame_mode=x.frame_mode)
    _enc_calib(m.sensors, x.calibration)
    m.q_ItoG, m.p_IinG, m.v_IinG = (_pack(v, "f8", (), n) for v, n in ((i.q_ItoG, "q"), (i.p_IinG, "p"), (i.v_IinG, "v")))
    m.bg, m.ba = _pack(i.bg, "f8", (), "bg"), _pack(i.ba, "f8", (), "ba")
    if np.shape(i.covariance) != (15, 15):
        raise ProtocolError(f"SensorInit.covariance: shape {np.shape(i.covariance)}, expected (15, 15)")
    m.covariance = _pack(i.covariance, "f8", (15,), "covariance")
    return m


def _dec_SensorInit(m: pb.SensorInit) -> SensorInit:
    if not m.HasField("sensors"):
        raise ProtocolError("sensors: missing")
    init = InitialState(_s(m.t_ns), _fixed(m.q_ItoG, 4, "q_ItoG"), _fixed(m.p_IinG, 3, "p_IinG"),
                        _fixed(m.v_IinG, 3, "v_IinG"), _fixed(m.bg, 3, "bg"), _fixed(m.ba, 3, "ba"),
                        _unpack(m.covariance, "f8", (15,), "covariance", count=15))
    return SensorInit(m.agent_id, _dec_calib(m.sensors), init, m.frame_mode)


def _enc_SensorCalibration(x: SensorCalibration) -> pb.SensorCalibration:
    m = pb.SensorCalibration(agent_id=x.agent_id, frame_mode=x.frame_mode)
    _enc_calib(m.sensors, x.calibration)
    return m


def _dec_SensorCalibration(m: pb.SensorCalibration) -> SensorCalibration:
    if not m.HasField("sensors"):
        raise ProtocolError("sensors: missing")
    return SensorCalibration(m.agent_id, _dec_calib(m.sensors), m.frame_mode or "own")


def _enc_ImuSamples(x: ImuSamples) -> pb.ImuSamples:
    return pb.ImuSamples(agent_id=x.agent_id, seq=int(x.seq), t_ns=_ns_array(x.imu.t),
                         gyro=_pack(x.imu.gyro, "f8", (3,), "gyro"), accel=_pack(x.imu.accel, "f8", (3,), "accel"))


def _dec_ImuSamples(m: pb.ImuSamples) -> ImuSamples:
    t = _unpack(m.t_ns, "i8", (), "t_ns")
    return ImuSamples(m.agent_id, int(m.seq), ImuData(t / 1e9, _unpack(m.gyro, "f8", (3,), "gyro", count=len(t)),
                                                      _unpack(m.accel, "f8", (3,), "accel", count=len(t))))


def _enc_CameraObservations(x: CameraObservations) -> pb.CameraObservations:
    f = x.frame
    return pb.CameraObservations(agent_id=x.agent_id, frame_id=int(x.frame_id), t_ns=_ns(f.t),
                                 track_ids=_pack(f.track_ids, "i8", (), "track_ids"), uv=_pack(f.uv, "f8", (2,), "uv"),
                                 descriptors=_pack(f.descriptors, "u1", (DESCRIPTOR_BYTES,), "descriptors"))


def _dec_CameraObservations(m: pb.CameraObservations) -> CameraObservations:
    ids = _unpack(m.track_ids, "i8", (), "track_ids")
    return CameraObservations(m.agent_id, int(m.frame_id), CameraFrame(
        m.t_ns / 1e9, ids, _unpack(m.uv, "f8", (2,), "uv", count=len(ids)),
        _unpack(m.descriptors, "u1", (DESCRIPTOR_BYTES,), "descriptors", count=len(ids))))


_TYPES = {
    cls.__name__: (cls, getattr(pb, cls.__name__), globals()[f"_enc_{cls.__name__}"], globals()[f"_dec_{cls.__name__}"])
    for cls in (AgentInfo, StateSummary, Keyframe, HistoryWindow, MergeResult,
                FeatureHistoryRequest, FeatureHistoryResponse, HistoryRequest,
                SensorInit, ImuSamples, CameraObservations, SensorCalibration)
}
MESSAGE_TYPES: tuple[str, ...] = tuple(_TYPES)


def schema_name(kind: str) -> str:
    """Fully qualified protobuf name, e.g. 'zenvio.v1.StateSummary' (MCAP schema name)."""
    return f"{PROTO_PACKAGE}.{kind}"


def kind_of(msg) -> str:
    name = type(msg).__name__
    if name not in _TYPES:
        raise ProtocolError(f"not a zenvio message: {type(msg)!r}", reason="type")
    return name


# --------------------------------------------------------------------------- public API


def encode(msg, *, cov_bits: int = 32) -> bytes:
    """Serialize a message dataclass to its wire bytes (protobuf + trailing CRC-32).

    cov_bits: float width of StateSummary's correlation factor (32 halves the size;
    the decoded covariance stays PSD either way).
    """
    kind = kind_of(msg)
    _, _, enc, _ = _TYPES[kind]
    m = enc(msg, cov_bits) if kind == "StateSummary" else enc(msg)
    m.schema_version = SCHEMA_VERSION
    body = m.SerializeToString()
    return b"".join((body, _CRC_TAG, struct.pack("<I", crc32(body))))  # one copy of the body


def decode(kind: str, payload, *, max_bytes: int | None = None):
    """Parse wire bytes of message ``kind`` (a name in MESSAGE_TYPES) into its dataclass.

    Raises ProtocolError (with ``.reason``) for oversized, truncated, corrupted,
    unparsable, wrong-version or inconsistent payloads.
    """
    if kind not in _TYPES:
        raise ProtocolError(f"unknown message type {kind!r}", reason="type")
    data = bytes(payload)
    limit = DEFAULT_MAX_BYTES[kind] if max_bytes is None else max_bytes
    if len(data) > limit:
        raise ProtocolError(f"{kind}: {len(data)} bytes exceeds the limit of {limit}", reason="size")
    if len(data) < _CRC_LEN or data[-_CRC_LEN:-4] != _CRC_TAG:
        raise ProtocolError(f"{kind}: missing trailing crc32 (truncated or not a zenvio message)", reason="crc")
    body = memoryview(data)[:-_CRC_LEN]  # no copy of the payload
    if crc32(body) != struct.unpack("<I", data[-4:])[0]:
        raise ProtocolError(f"{kind}: crc32 mismatch (corrupted or truncated)", reason="crc")
    if kind == "StateSummary" and FAST_STATE_DECODER:
        # The compiled path takes one version, checked there: a summary whose first field
        # (as encoders write it) says an older decodable version is offered as that one.
        version = data[1] if data[0] == 0x08 and data[1] in _OLDER_VERSIONS else SCHEMA_VERSION
        msg = _fast_state_summary(data, len(data) - _CRC_LEN, version, StateSummary, _CovFactor)
        if msg is not None:
            return msg
    _, pbcls, _, dec = _TYPES[kind]
    m = pbcls()
    try:
        m.ParseFromString(body)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise ProtocolError(f"{kind}: protobuf parse failed: {exc}", reason="parse") from None
    if m.schema_version not in DECODABLE_VERSIONS:
        raise ProtocolError(
            f"{kind}: schema_version {m.schema_version} not supported (this build speaks {SCHEMA_VERSION}"
            f" and decodes {', '.join(map(str, DECODABLE_VERSIONS))})",
            reason="version")
    try:
        return dec(m)
    except ProtocolError as exc:
        raise ProtocolError(f"{kind}.{exc}", reason=exc.reason) from None
    except (ValueError, TypeError, IndexError) as exc:
        raise ProtocolError(f"{kind}: malformed field: {exc}") from None
