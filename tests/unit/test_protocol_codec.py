"""Codec: property-based round trips for every message; malformed payloads are refused."""
from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zenvio.protocol import codec, messages
from zenvio.protocol.codec import ProtocolError
from zenvio.sensors import CAMERA_MODELS, Calibration, CameraFrame, CameraModel, ImuData, ImuNoise, InitialState

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _rng(seed):
    return np.random.default_rng(seed)


def _quat(rng, n=None):
    q = rng.normal(size=(4,) if n is None else (n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _psd(rng, n, rank=None):
    A = rng.normal(size=(n, rank or n)) * rng.uniform(1e-3, 10.0)
    return A @ A.T


names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=12)
times = st.floats(min_value=0.0, max_value=1e5, allow_nan=False)


def _calibration(rng, model=None):
    """A random calibration; its camera model drawn last (radtan or equidistant) unless given."""
    c = Calibration(
        camera=CameraModel(640, 480, *rng.uniform(200, 600, 2), *rng.uniform(200, 400, 2),
                           distortion=tuple(rng.normal(scale=0.01, size=4))),
        R_CtoI=np.linalg.qr(rng.normal(size=(3, 3)))[0], p_CinI=rng.normal(size=3),
        imu_noise=ImuNoise(*rng.uniform(1e-5, 1e-2, 4)), pixel_sigma=float(rng.uniform(0.5, 2)),
    )
    model = model or CAMERA_MODELS[int(rng.integers(len(CAMERA_MODELS)))]
    return dataclasses.replace(c, camera=dataclasses.replace(c.camera, model=model))


@st.composite
def any_message(draw):
    """One random message of a random type, built from a seeded generator."""
    kind = draw(st.sampled_from(codec.MESSAGE_TYPES))
    rng = _rng(draw(st.integers(0, 2**31)))
    aid = draw(names)
    t = draw(times)
    K, S, M = draw(st.integers(0, 6)), draw(st.integers(0, 4)), draw(st.integers(0, 30))
    if kind == "AgentInfo":
        return messages.AgentInfo(aid, draw(st.sampled_from(["agent", "hub"])), "0.1.0",
                               draw(st.lists(names, max_size=4)),
                               _calibration(rng) if draw(st.booleans()) else None, "indp", "own")
    if kind == "StateSummary":
        dim = 15 + 6 * K + 3 * S
        return messages.StateSummary(aid, draw(st.integers(0, 2**40)), t,
                                  np.concatenate([_quat(rng), rng.normal(size=12)]),
                                  np.sort(rng.uniform(0, 100, K)), _quat(rng, K), rng.normal(size=(K, 3)),
                                  rng.integers(0, 10**9, S), rng.normal(size=(S, 3)),
                                  _psd(rng, dim, draw(st.sampled_from([None, max(1, dim // 2)]))))
    if kind == "Keyframe":
        return messages.Keyframe(aid, draw(st.integers(0, 2**40)), t, _quat(rng), rng.normal(size=3), _psd(rng, 6),
                              rng.integers(0, 10**9, M), rng.normal(size=(M, 2)),
                              rng.integers(0, 256, (M, 32), dtype=np.uint8))
    if kind == "HistoryWindow":
        N, L = M, draw(st.integers(0, 50))
        return messages.HistoryWindow(aid, draw(st.integers(0, 1000)), t, t + 1.0, np.sort(rng.uniform(t, t + 1, K)),
                                   _quat(rng, K), rng.normal(size=(K, 3)), _psd(rng, 6 * K),
                                   rng.integers(0, 10**6, S), rng.normal(size=(S, 3)),
                                   rng.integers(0, max(K, 1), N) if K else np.zeros(0, np.int64),
                                   rng.integers(0, 10**6, N if K else 0), rng.normal(size=(N if K else 0, 2)),
                                   np.sort(rng.uniform(t, t + 1, L)), rng.normal(size=(L, 3)), rng.normal(size=(L, 3)))
    if kind == "MergeResult":
        trs = [messages.AgentTransform(f"a{i}", _quat(rng), rng.normal(size=3), _psd(rng, 6, 4)) for i in range(K)]
        return messages.MergeResult("hub", 3, t, "a0", trs, 7, 120, 33, 0.25, {"rmsd_m": float(rng.uniform())})
    if kind == "FeatureHistoryRequest":
        return messages.FeatureHistoryRequest(aid, 5, rng.integers(0, 10**9, M), t, t + 2.0)
    if kind == "FeatureHistoryResponse":
        return messages.FeatureHistoryResponse(aid, 5, np.sort(rng.uniform(t, t + 1, M)), rng.integers(0, 99, M),
                                            rng.normal(size=(M, 2)), draw(st.sampled_from(["", "no such track"])))
    if kind == "SensorInit":
        init = InitialState(t, _quat(rng), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3),
                            rng.normal(size=3), _psd(rng, 15))
        return messages.SensorInit(aid, _calibration(rng), init, draw(st.sampled_from(["shared", "own"])))
    if kind == "SensorCalibration":
        return messages.SensorCalibration(aid, _calibration(rng), draw(st.sampled_from(["shared", "own"])))
    if kind == "ImuSamples":
        L = draw(st.integers(0, 80))
        return messages.ImuSamples(aid, draw(st.integers(0, 2**40)),
                                ImuData(np.sort(rng.uniform(t, t + 1, L)), rng.normal(size=(L, 3)), rng.normal(size=(L, 3))))
    if kind == "CameraObservations":
        return messages.CameraObservations(aid, draw(st.integers(0, 2**40)), CameraFrame(
            t, rng.integers(0, 10**9, M), rng.uniform(0, 640, (M, 2)), rng.integers(0, 256, (M, 32), dtype=np.uint8)))
    return messages.HistoryRequest(aid, 9, t, t + 3.0, draw(st.sampled_from(["", aid])))


FLOAT32_ON_WIRE = {"HistoryWindow": ("obs_uv", "imu_gyro", "imu_accel"), "Keyframe": ("keypoints",)}


def assert_same(a, b, path="msg"):
    """Structural equality: times to 1 ns, covariances and FLOAT32_ON_WIRE fields to float32
    precision, rest exact."""
    if hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), path
        for name in a.__dataclass_fields__:
            if name in FLOAT32_ON_WIRE.get(type(a).__name__, ()):
                # float32 on the wire (image xy ~1e-4 px at f = 500; IMU far below its noise)
                got, want = getattr(b, name), np.asarray(getattr(a, name))
                np.testing.assert_allclose(got, want.reshape(got.shape), rtol=2.0**-23, atol=0,
                                           err_msg=f"{path}.{name}")
                continue
            assert_same(getattr(a, name), getattr(b, name), f"{path}.{name}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.size == b.size, path
        if a.size == 0:
            return
        a, b = a.reshape(b.shape), b
        if "cov" in path and "initial" not in path:
            scale = np.sqrt(np.outer(np.diag(a), np.diag(a))) + 1e-300
            assert np.max(np.abs(a - b) / scale) < 1e-5, path
        elif path.endswith("_t") or path.endswith(".obs_t") or path.endswith("imu_t") or path.endswith("imu.t"):
            np.testing.assert_allclose(b, a, atol=1e-9 * max(1.0, np.abs(a).max()) + 1e-9, rtol=0, err_msg=path)
        else:
            np.testing.assert_array_equal(b, a, err_msg=path)
    elif isinstance(a, float) and path.endswith(".t") and "Sensor" not in path:
        assert abs(a - b) <= 1e-9 * max(1.0, abs(a)) + 1e-9, path
    elif isinstance(a, float):
        assert abs(a - b) <= 1e-9 * max(1.0, abs(a)) + 1e-9, path
    else:
        assert a == b, path


@SETTINGS
@given(any_message())
def test_round_trip_every_message(msg):
    data = codec.encode(msg)
    back = codec.decode(type(msg).__name__, data)
    assert_same(msg, back)


def test_sensor_stream_values_survive_exactly_when_times_are_whole_ns():
    """Sensor data re-published from a recording (times k ns / 1e9) round-trips bit for bit,
    so an agent fed over Zenoh computes exactly what it computes from the file."""
    rng = _rng(3)
    t = np.sort(rng.integers(0, 10**11, 50)) / 1e9
    imu = ImuData(t, rng.normal(size=(50, 3)), rng.normal(size=(50, 3)))
    back = codec.decode("ImuSamples", codec.encode(messages.ImuSamples("a", 1, imu))).imu
    assert np.array_equal(back.t, imu.t) and np.array_equal(back.gyro, imu.gyro)
    init = InitialState(t[0], _quat(rng), *rng.normal(size=(4, 3)), _psd(rng, 15))
    got = codec.decode("SensorInit", codec.encode(messages.SensorInit("a", _calibration(rng), init))).initial
    assert got.t == init.t and np.array_equal(got.covariance, init.covariance)


@SETTINGS
@given(any_message(), st.data())
def test_truncated_payloads_are_refused(msg, data):
    payload = codec.encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(ProtocolError):
        codec.decode(type(msg).__name__, payload[:cut])


@SETTINGS
@given(any_message(), st.data())
def test_corrupted_payloads_are_refused(msg, data):
    payload = bytearray(codec.encode(msg))
    i = data.draw(st.integers(0, len(payload) - 1))
    payload[i] ^= data.draw(st.integers(1, 255))
    with pytest.raises(ProtocolError):
        codec.decode(type(msg).__name__, bytes(payload))


@SETTINGS
@given(st.binary(max_size=2000), st.sampled_from(codec.MESSAGE_TYPES))
def test_garbage_is_refused(blob, kind):
    with pytest.raises(ProtocolError):
        codec.decode(kind, blob)


def test_wrong_version_and_oversize_are_refused_with_reason():
    msg = messages.HistoryRequest("a", 1, 0.0, 1.0)
    m = codec._enc_HistoryRequest(msg)
    m.schema_version = codec.SCHEMA_VERSION + 1
    payload = _with_crc(m.SerializeToString())
    with pytest.raises(ProtocolError, match=f"schema_version {codec.SCHEMA_VERSION + 1}") as err:
        codec.decode("HistoryRequest", payload)
    assert err.value.reason == "version"
    big = codec.encode(messages.Keyframe("a", 1, 0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6),
                                      np.arange(5000), np.zeros((5000, 2)), np.zeros((5000, 32), np.uint8)))
    with pytest.raises(ProtocolError) as err:
        codec.decode("Keyframe", big, max_bytes=len(big) - 1)
    assert err.value.reason == "size"
    # A well-formed message of another type is refused too (mismatched arrays).
    with pytest.raises(ProtocolError):
        codec.decode("StateSummary", big, max_bytes=10**7)


def test_decoded_covariance_is_psd_even_for_singular_and_zero_variance_input():
    rng = _rng(0)
    A = rng.normal(size=(21, 5))
    P = A @ A.T  # rank 5
    P[3, :] = P[:, 3] = 0.0  # one exactly known state
    msg = messages.StateSummary("a", 0, 1.0, np.r_[0, 0, 0, 1.0, np.zeros(12)], np.array([0.9]),
                             np.array([[0, 0, 0, 1.0]]), np.zeros((1, 3)), np.zeros(0, np.int64),
                             np.zeros((0, 3)), P)
    back = codec.decode("StateSummary", codec.encode(msg))
    assert np.linalg.eigvalsh(back.covariance).min() >= -1e-12 * np.abs(P).max()
    np.testing.assert_allclose(back.covariance, P, atol=1e-5 * np.abs(P).max())
    with pytest.raises(ProtocolError, match="semi-definite"):
        bad = msg.__class__(**{**msg.__dict__, "covariance": np.diag(np.r_[np.ones(20), 1.0]) - 0.5})
        codec.encode(bad)


def test_non_finite_arrays_are_refused():
    kf = messages.Keyframe("a", 1, 0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6),
                        np.arange(2), np.array([[0.1, np.nan], [0, 0]]), np.zeros((2, 32), np.uint8))
    with pytest.raises(ProtocolError, match="non-finite"):
        codec.decode("Keyframe", codec.encode(kf))


def _state(rng, K=3, S=2):
    dim = 15 + 6 * K + 3 * S
    return messages.StateSummary("a", 7, 3.5, np.r_[_quat(rng), rng.normal(size=12)], np.sort(rng.uniform(0, 3, K)),
                              _quat(rng, K), rng.normal(size=(K, 3)), rng.integers(0, 10**6, S),
                              rng.normal(size=(S, 3)), _psd(rng, dim))


def _with_crc(body: bytes) -> bytes:
    """A protobuf body framed as the codec frames it, with zlib's CRC-32 (the wire's)."""
    return body + codec._CRC_TAG + struct.pack("<I", zlib.crc32(body))


def _reframe(m) -> bytes:
    """Serialize a (tampered) protobuf message with a valid schema version and CRC."""
    m.schema_version = codec.SCHEMA_VERSION
    return _with_crc(m.SerializeToString())


@pytest.mark.parametrize("K,S", [(0, 0), (3, 2), (11, 3)])
def test_lazy_state_covariance_behaves_like_a_plain_field(K, S):
    """P is built from the wire factor on first read, but to a user it is an ordinary
    attribute: same values as the field-by-field decoder, cached, assignable, and
    an unread message re-encodes to the very same bytes."""
    rng = _rng(K + 10 * S)
    msg = _state(rng, K, S)
    for bits in (32, 64):
        data = codec.encode(msg, cov_bits=bits)
        back = codec.decode("StateSummary", data)
        assert set(vars(back)) == set(messages.StateSummary.__dataclass_fields__)
        assert codec.encode(back, cov_bits=bits) == data  # relay without reading P
        m = codec.pb.StateSummary()
        m.ParseFromString(data[:-codec._CRC_LEN])
        ref = codec._dec_StateSummary(m)
        assert_same(ref, back)
        P = back.covariance
        assert P is back.covariance and P.flags.writeable and P.shape == (msg.dim, msg.dim)
        np.testing.assert_array_equal(P, ref.covariance)
        assert back.imu_state.flags.writeable and back.clone_q_ItoG.flags.writeable
        back.covariance = np.eye(msg.dim)
        assert np.array_equal(codec.decode("StateSummary", codec.encode(back)).covariance, np.eye(msg.dim))


@pytest.mark.parametrize("field,tamper,match", [
    ("covariance.std", lambda m: setattr(m.covariance, "std", m.covariance.std[:-8] + np.array([np.nan]).tobytes()),
     "non-finite"),
    ("covariance.std", lambda m: setattr(m.covariance, "std", m.covariance.std[:-8] + np.array([-1.0]).tobytes()),
     "negative standard deviation"),
    ("covariance.corr_chol", lambda m: setattr(m.covariance, "corr_chol",
                                               np.array([np.inf], "<f4").tobytes() + m.covariance.corr_chol[4:]),
     "non-finite"),
    ("covariance.corr_chol", lambda m: setattr(m.covariance, "corr_chol", m.covariance.corr_chol[:-4]), "rows"),
    ("covariance.dim", lambda m: setattr(m.covariance, "dim", m.covariance.dim + 3), "dimension"),
    ("covariance.corr_bits", lambda m: setattr(m.covariance, "corr_bits", 16), "corr_bits"),
    ("imu_state", lambda m: setattr(m, "imu_state", np.r_[np.nan, np.zeros(15)].tobytes()), "non-finite"),
    ("clone_q_ItoG", lambda m: setattr(m, "clone_q_ItoG", m.clone_q_ItoG[:-8]), "clone_q_ItoG"),
    ("clone_t_ns", lambda m: setattr(m, "clone_t_ns", m.clone_t_ns + b"\0"), "clone_t_ns"),
    ("slam_p_FinG", lambda m: setattr(m, "slam_p_FinG", m.slam_p_FinG[:-8] + np.array([np.inf]).tobytes()),
     "non-finite"),
])
def test_state_summary_with_valid_crc_but_bad_fields_is_refused_naming_the_field(field, tamper, match):
    """The fast decoder must refuse exactly what the field-by-field one refuses."""
    m = codec._enc_StateSummary(_state(_rng(1)), 32)
    tamper(m)
    with pytest.raises(ProtocolError, match=match) as err:
        codec.decode("StateSummary", _reframe(m))
    assert field.split(".")[0] in str(err.value) or "covariance" in str(err.value)


def test_state_summary_with_huge_but_finite_values_is_accepted_like_the_field_decoder():
    """Finite is finite, however large: the fast decoder's checks refuse nothing the
    field-by-field decoder accepts."""
    msg = _state(_rng(2))
    msg.slam_p_FinG[:] = 1e308  # finite; a sum of them would overflow
    back = codec.decode("StateSummary", codec.encode(msg))
    np.testing.assert_array_equal(back.slam_p_FinG, msg.slam_p_FinG)


def test_encoding_reads_only_the_lower_triangle_of_a_nearly_symmetric_covariance():
    """A covariance whose triangles differ by rounding (as a filter's do) still round-trips
    to float32 precision, and the caller's array is left untouched."""
    rng = _rng(5)
    msg = _state(rng)
    P = msg.covariance + 1e-15 * rng.normal(size=msg.covariance.shape) * np.abs(msg.covariance).max()
    msg.covariance = P
    before = P.copy()
    back = codec.decode("StateSummary", codec.encode(msg))
    assert np.array_equal(P, before)
    scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))
    assert np.max(np.abs(back.covariance - 0.5 * (P + P.T)) / scale) < 1e-5


def _window_with_obs(track_ids, K=4):
    rng = _rng(3)
    N = len(track_ids)
    return messages.HistoryWindow("a", 1, 0.0, 1.0, np.linspace(0.1, 1.0, K), _quat(rng, K), rng.normal(size=(K, 3)),
                               _psd(rng, 6 * K), np.zeros(0, np.int64), np.zeros((0, 3)),
                               rng.integers(0, K, N), np.asarray(track_ids, np.int64), rng.normal(size=(N, 2)),
                               np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))


def test_window_observations_cost_14_bytes_each_and_keep_large_track_ids():
    ids = 2**40 + np.arange(2000) // 3  # a device that has been tracking for a long time
    small, big = (codec.encode(_window_with_obs(ids[:n])) for n in (1000, 2000))
    assert (len(big) - len(small)) / 1000 == pytest.approx(14, abs=0.1)
    back = codec.decode("HistoryWindow", big)
    assert np.array_equal(back.obs_track_ids, ids) and back.obs_track_ids.dtype == np.int64
    with pytest.raises(ProtocolError, match="span"):
        codec.encode(_window_with_obs(np.array([0, 2**31])))
    with pytest.raises(ProtocolError, match="obs_clone"):
        w = _window_with_obs(ids[:10])
        w.obs_clone[0] = 4
        codec.encode(w)


def test_keyframe_keypoints_cost_44_bytes_each_with_their_descriptor():
    rng = _rng(4)

    def kf(n):
        return messages.Keyframe("a", 1, 0.0, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6),
                              2**40 + np.arange(n), rng.normal(size=(n, 2)), rng.integers(0, 256, (n, 32), np.uint8))
    small, big = (codec.encode(kf(n)) for n in (200, 400))
    assert (len(big) - len(small)) / 200 == pytest.approx(44, abs=0.1)
    back = codec.decode("Keyframe", big)
    assert np.array_equal(back.track_ids, 2**40 + np.arange(400))


# --------------------------------------------------------------------------- StateSummary fast paths

_SPECIAL = [np.nan, -np.nan, np.inf, -np.inf, -0.0, 5e-324, 2.0**1010, -(2.0**1010), 1e308, -1.0, 0.5]
_F8_FIELDS = ["imu_state", "clone_q_ItoG", "clone_p_IinG", "slam_p_FinG", "covariance.std"]


def _set_f8(m, field, i, value):
    """Put one float64 ``value`` at element ``i`` (mod length) of a bytes field of ``m``."""
    owner, name = (m.covariance, "std") if field == "covariance.std" else (m, field)
    a = np.frombuffer(getattr(owner, name), "<f8").copy()
    a[i % len(a)] = value
    setattr(owner, name, a.tobytes())


def _outcome(fn):
    try:
        return "ok", fn()
    except ProtocolError as exc:
        return exc.reason, None


def _reference_outcome(data, monkeypatch):
    """What codec.decode gives without its compiled fast path: upb + the field decoder."""
    with monkeypatch.context() as mp:
        mp.setattr(codec, "FAST_STATE_DECODER", False)
        return _outcome(lambda: codec.decode("StateSummary", data))


def _assert_same_outcome(got, want):
    assert got[0] == want[0]
    if got[0] == "ok":
        g, w = (vars(x)["covariance"] for x in (got[1], want[1]))  # the unbuilt factors
        assert (g.n, g.std, g.tri, g.bits) == (w.n, w.std, w.tri, w.bits)
        for name in messages.StateSummary.__dataclass_fields__:
            if name != "covariance":
                x, y = getattr(got[1], name), getattr(want[1], name)
                assert type(x) is type(y) and np.array_equal(x, y), name
                if isinstance(x, np.ndarray):
                    assert (x.dtype, x.shape, x.flags.writeable) == (y.dtype, y.shape, True), name


@pytest.mark.skipif(not np.little_endian, reason="the compiled path runs on little-endian hosts only")
def test_compiled_state_decoder_is_built():
    """deploy/setup.sh builds protocol/_summary_fast; without it summaries decode ~4x slower cold."""
    assert codec.FAST_STATE_DECODER


@SETTINGS
@given(st.sampled_from(_F8_FIELDS + ["corr_chol"]), st.sampled_from(_SPECIAL), st.integers(0, 10**6),
       st.sampled_from([32, 64]))
def test_fast_state_decoder_agrees_with_the_field_decoder_on_special_values(field, value, i, bits):
    """The compiled checks refuse exactly what the field-by-field decoder refuses and
    decode the rest to the same message: NaN of either sign, inf, -0.0, subnormal and
    huge values in every float field, f4 and f8 factors."""
    m = codec._enc_StateSummary(_state(_rng(i % 7), K=3, S=2), bits)
    if field == "corr_chol":
        dt = "<f4" if bits == 32 else "<f8"
        a = np.frombuffer(m.covariance.corr_chol, dt).copy()
        with np.errstate(over="ignore"):  # a huge value is inf in f4: one more case
            a[i % len(a)] = value
        m.covariance.corr_chol = a.tobytes()
    else:
        _set_f8(m, field, i, value)
    data = _reframe(m)
    with pytest.MonkeyPatch.context() as mp:
        _assert_same_outcome(_outcome(lambda: codec.decode("StateSummary", data)), _reference_outcome(data, mp))


@SETTINGS
@given(st.integers(0, 10**6), st.integers(0, 4), st.integers(0, 3),
       st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=3),
       st.sampled_from(["set", "insert", "delete"]))
def test_fast_state_decoder_agrees_with_upb_on_altered_bodies(seed, K, S, edits, how):
    """Bytes changed, inserted or deleted anywhere in a summary's protobuf body (CRC made
    valid again): the compiled scanner gives what upb and the field decoder give, the
    same message or the same refusal (tags, lengths, varints, nested covariance)."""
    body = bytearray(codec._enc_StateSummary(_state(_rng(seed), K, S), 32).SerializeToString())
    body[0:0] = b"\x08" + bytes([codec.SCHEMA_VERSION])  # schema_version first, as encode sets it
    for pos, byte in edits:
        pos %= len(body) + (how == "insert")
        if how == "set":
            body[pos % len(body)] = byte
        elif how == "insert":
            body[pos:pos] = bytes([byte])
        elif len(body) > 1:
            del body[pos % len(body)]
    data = _with_crc(bytes(body))
    with pytest.MonkeyPatch.context() as mp:
        _assert_same_outcome(_outcome(lambda: codec.decode("StateSummary", data)), _reference_outcome(data, mp))


def test_fast_state_decoder_takes_well_formed_summaries_and_leaves_the_unusual_to_upb(monkeypatch):
    """A plain summary never reaches the field-by-field decoder. Valid protobuf that the
    compiled path does not read (an unknown field, a repeated scalar where the last one
    wins, a uint32 varint beyond 32 bits that upb truncates) goes to it and decodes the
    same way."""
    calls = []
    ref = codec._dec_StateSummary
    monkeypatch.setitem(codec._TYPES, "StateSummary", codec._TYPES["StateSummary"][:3]
                        + (lambda m: calls.append(1) or ref(m),))
    msg = _state(_rng(3), K=11, S=3)
    data = codec.encode(msg)
    back = codec.decode("StateSummary", data)
    assert calls == [] and back.clone_t.flags.writeable and back.slam_ids.dtype == np.int64
    np.testing.assert_array_equal(back.slam_ids, msg.slam_ids)
    body = data[:-codec._CRC_LEN]
    seq = codec.pb.StateSummary(seq=msg.seq + 7).SerializeToString()
    big = b"\x5a\x06\x20\xa0\x80\x80\x80\x10"  # covariance again (upb merges it): corr_bits 32 + 2^32
    for extra in (b"\x68\x01", seq, big):  # field 13: unknown (12 is the epoch)
        calls.clear()
        got = codec.decode("StateSummary", _with_crc(body + extra))
        assert calls == [1]
        _assert_same_outcome(("ok", got), _reference_outcome(_with_crc(body + extra), monkeypatch))
    assert codec.decode("StateSummary", _with_crc(body + seq)).seq == msg.seq + 7


@pytest.mark.skipif(np.little_endian is False, reason="the identity holds on little-endian hosts")
def test_wire_dtypes_are_numpys_own_so_pack_copies_wire_layout_arrays_in_one_call():
    for code in ("f8", "f4", "i8", "i4", "u2", "u1"):
        assert codec._WIRE_DT[code] is np.zeros(1, code).dtype


@SETTINGS
@given(st.lists(st.floats(min_value=-1e9, max_value=1e9, allow_nan=False), max_size=70), st.integers(0, 2))
def test_clone_times_in_python_floats_give_the_numpy_bytes(ts, halves):
    """Same products, same round-half-even as numpy, also on exact half nanoseconds."""
    t = np.asarray(ts, dtype=np.float64)
    t[:halves] = np.floor(t[:halves] * 1e9) / 1e9 + 0.5e-9
    assert codec._ns_bytes_short(t) == codec._ns_array(t)


def test_clone_times_that_are_not_finite_or_too_large_go_the_numpy_way():
    with np.errstate(all="ignore"):
        for t in (np.array([np.nan, 1.0]), np.array([np.inf]), np.array([1e10]), np.arange(3), np.zeros((2, 2))):
            assert codec._ns_bytes_short(t) == codec._ns_array(t)


def test_covariance_encode_checks_all_of_p_and_takes_huge_finite_ones():
    """The one-dot finiteness check sees the upper triangle too (that dpotrf never reads);
    a P whose dot overflows is finite and still goes through."""
    msg = _state(_rng(8))
    P = msg.covariance.copy()
    P[0, 5] = np.nan
    msg.covariance = P
    with pytest.raises(ProtocolError, match="non-finite"):
        codec.encode(msg)
    msg.covariance = _state(_rng(8)).covariance * 1e160
    with np.errstate(over="ignore"):  # P.P overflows: that is the case under test
        back = codec.decode("StateSummary", codec.encode(msg))
    std = np.sqrt(np.diag(msg.covariance))
    assert np.max(np.abs(back.covariance / std[:, None] / std[None, :] - msg.covariance / std[:, None] / std[None, :])) < 1e-5


# --------------------------------------------------------------------------- versions and camera models


def _older(m, version: int) -> bytes:
    """A protobuf message as a build of schema ``version`` wrote it (CRC framed)."""
    m.schema_version = version
    return _with_crc(m.SerializeToString())


def _sensor_messages(model):
    rng = _rng(11)
    calib = _calibration(rng, model)
    init = InitialState(1.5, _quat(rng), *rng.normal(size=(4, 3)), _psd(rng, 15))
    return (messages.AgentInfo("a", "agent", "0.1.0", ["fusion"], calib, "indp", "own"),
            messages.SensorInit("a", calib, init, "own"))


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_camera_model_travels_with_agent_info_and_sensor_init(model):
    for msg in _sensor_messages(model):
        back = codec.decode(type(msg).__name__, codec.encode(msg))
        assert back.calibration.camera == msg.calibration.camera and back.calibration.camera.model == model
        assert_same(msg, back)


def test_version_2_payloads_still_decode_and_their_cameras_are_radtan():
    """A hub's stored history and older nodes send schema 2: no camera model (radtan)."""
    assert codec.SCHEMA_VERSION == 5 and codec.DECODABLE_VERSIONS == (2, 3, 4, 5)
    for msg in _sensor_messages("radtan"):
        kind = type(msg).__name__
        m = codec._TYPES[kind][2](msg)
        m.sensors.camera.ClearField("model")  # version 2 had no such field
        back = codec.decode(kind, _older(m, 2))
        assert back.calibration.camera.model == "radtan"
        assert_same(msg, back)
    for kind, msg in (("Keyframe", messages.Keyframe("a", 1, 0.5, np.array([0, 0, 0, 1.0]), np.zeros(3), np.eye(6),
                                                    np.arange(3), np.ones((3, 2)), np.zeros((3, 32), np.uint8))),
                      ("HistoryWindow", _window_with_obs(np.arange(5))),
                      ("HistoryRequest", messages.HistoryRequest("a", 1, 0.0, 1.0))):
        assert_same(msg, codec.decode(kind, _older(codec._TYPES[kind][2](msg), 2)))


def test_version_2_state_summaries_take_the_compiled_path_too(monkeypatch):
    """The summary layout did not change in 3: a version-2 one decodes in the compiled path
    (never reaching the field decoder) to what the field decoder gives."""
    calls = []
    ref = codec._dec_StateSummary
    monkeypatch.setitem(codec._TYPES, "StateSummary", codec._TYPES["StateSummary"][:3]
                        + (lambda m: calls.append(1) or ref(m),))
    msg = _state(_rng(4))
    data = _older(codec._enc_StateSummary(msg, 32), 2)
    got = codec.decode("StateSummary", data)
    assert calls == [] or not codec.FAST_STATE_DECODER
    _assert_same_outcome(("ok", got), _reference_outcome(data, monkeypatch))


@pytest.mark.parametrize("version", [0, 1, 6, 200])
def test_other_versions_are_refused_naming_what_this_build_decodes(version):
    msg = messages.HistoryRequest("a", 1, 0.0, 1.0)
    with pytest.raises(ProtocolError, match=f"schema_version {version} not supported .*decodes 2, 3, 4, 5") as err:
        codec.decode("HistoryRequest", _older(codec._enc_HistoryRequest(msg), version))
    assert err.value.reason == "version"
    m = codec._enc_StateSummary(_state(_rng(1)), 32)
    with pytest.raises(ProtocolError, match=f"schema_version {version} not supported") as err:
        codec.decode("StateSummary", _older(m, version))
    assert err.value.reason == "version"


def test_unknown_camera_model_is_refused_naming_the_field():
    m = codec._enc_SensorInit(_sensor_messages("radtan")[1])
    m.sensors.camera.model = "omni"
    with pytest.raises(ProtocolError, match="sensors.camera.model: 'omni'"):
        codec.decode("SensorInit", _reframe(m))


def test_merge_result_carries_session_anchors_and_version_4_has_none():
    """Schema 5: MergeResult.anchors round-trip; a version-4 MergeResult decodes with none."""
    rng = _rng(9)
    tr = messages.AgentTransform("1", _quat(rng), rng.normal(size=3), _psd(rng, 6))
    an = messages.SessionAnchor("1", 12.25, _quat(rng), rng.normal(size=3), _psd(rng, 6), epoch=77)
    msg = messages.MergeResult("hub", 3, 100.5, "0", [tr], iterations=2, stats={"grid_m": 0.0}, anchors=[an])
    back = codec.decode("MergeResult", codec.encode(msg))
    (b,) = back.anchors
    assert b.agent_id == "1" and b.epoch == 77 and abs(b.t - 12.25) < 1e-9
    np.testing.assert_allclose(b.q_AtoSession, an.q_AtoSession)
    np.testing.assert_allclose(b.p_AinSession, an.p_AinSession)
    np.testing.assert_allclose(b.covariance, an.covariance, rtol=1e-6, atol=1e-12)
    old = codec._enc_MergeResult(msg)
    old.ClearField("anchors")  # version 4 had no such field
    back4 = codec.decode("MergeResult", _older(old, 4))
    assert back4.anchors == [] and back4.transforms[0].agent_id == "1"
