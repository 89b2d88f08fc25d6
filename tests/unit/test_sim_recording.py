"""MCAP recording round trip: write a simulation, read sensors and truth back, equal."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from mcap_protobuf.writer import Writer

import zenvio.protocol.recording as rec
from zenvio.protocol.recording import list_topics, read_sensors, write_sensors_file
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import read_associations, read_scenario, read_truth, write_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    cfg = load_scenario("ar_table", duration_s=3.0, agents={"count": 2}, frames="own")
    res = simulate(cfg, seed=7)
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    write_recording(path, res)
    return res, path


def test_sensors_round_trip_exactly(recorded):
    res, path = recorded
    back = read_sensors(path)
    assert [s.agent_id for s in back] == [s.agent_id for s in res.sensors]
    for a, b in zip(res.sensors, back):
        assert a.frame_mode == b.frame_mode == "own"
        np.testing.assert_array_equal(a.imu.t, b.imu.t)
        np.testing.assert_array_equal(a.imu.gyro, b.imu.gyro)
        np.testing.assert_array_equal(a.imu.accel, b.imu.accel)
        assert len(a.frames) == len(b.frames)
        for fa, fb in zip(a.frames, b.frames):
            assert fa.t == fb.t
            np.testing.assert_array_equal(fa.track_ids, fb.track_ids)
            np.testing.assert_array_equal(fa.uv, fb.uv)
            np.testing.assert_array_equal(fa.descriptors, fb.descriptors)
            assert fb.descriptors.dtype == np.uint8 and fb.track_ids.dtype == np.int64
        ca, cb = a.calibration, b.calibration
        assert ca.camera == cb.camera
        np.testing.assert_array_equal(ca.R_CtoI, cb.R_CtoI)
        np.testing.assert_array_equal(ca.p_CinI, cb.p_CinI)
        assert (ca.imu_noise, ca.pixel_sigma, ca.imu_rate_hz, ca.camera_rate_hz, ca.gravity_mps2) == \
               (cb.imu_noise, cb.pixel_sigma, cb.imu_rate_hz, cb.camera_rate_hz, cb.gravity_mps2)
        ia, ib = a.initial, b.initial
        assert ia.t == ib.t
        for f in ("q_ItoG", "p_IinG", "v_IinG", "bg", "ba"):
            np.testing.assert_array_equal(getattr(ia, f), getattr(ib, f))
        np.testing.assert_allclose(ib.covariance, ia.covariance, rtol=1e-12, atol=1e-24)


def test_truth_and_landmarks_round_trip(recorded):
    res, path = recorded
    truths, lms = read_truth(path)
    np.testing.assert_array_equal(lms.ids, res.landmarks.ids)
    np.testing.assert_array_equal(lms.p_FinW, res.landmarks.p_FinW)
    for a, b in zip(res.truth, truths):
        assert a.agent_id == b.agent_id
        for f in ("t", "q_ItoG", "p_IinG", "v_IinG", "bg", "ba", "T_ownToWorld"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assoc = read_associations(path)
    for k, s in enumerate(res.sensors):
        for (t, ids, out), f, ids0, out0 in zip(assoc[s.agent_id], s.frames, res.obs_landmark_ids[k],
                                                 res.obs_outlier[k]):
            assert t == f.t
            np.testing.assert_array_equal(ids, ids0)
            np.testing.assert_array_equal(out, out0)
    meta = read_scenario(path)
    assert meta["seed"] == 7 and meta["config"]["frames"] == "own"


def test_channels_documented_and_sensor_reader_skips_truth(recorded, monkeypatch):
    res, path = recorded
    topics = list_topics(path)
    assert "/agent/0/imu" in topics and "/agent/1/truth/pose" in topics
    assert "/world/truth/landmarks" in topics
    doc = (Path(__file__).resolve().parents[2] / "sim" / "RECORDING.md").read_text()
    for t in topics:
        assert t.replace("/0/", "/<id>/").replace("/1/", "/<id>/") in doc
    # read_sensors must never ask for ground-truth channels.
    asked = []
    orig = rec.iter_decoded
    monkeypatch.setattr(rec, "iter_decoded", lambda p, topics=None: (asked.extend(topics or ["ALL"]), orig(p, topics))[1])
    rec.read_sensors(path)
    assert asked and not any("truth" in t or t == "ALL" for t in asked)


def test_bad_recording_raises_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="bad.mcap"):
        read_sensors(bad)
    with pytest.raises(FileNotFoundError):
        read_sensors(tmp_path / "missing.mcap")


def test_sensors_only_file_has_no_truth(recorded, tmp_path):
    res, _ = recorded
    path = tmp_path / "sensors.mcap"
    write_sensors_file(path, res.sensors)
    assert not any("truth" in t for t in list_topics(path))
    back = read_sensors(path)
    np.testing.assert_array_equal(back[1].imu.gyro, res.sensors[1].imu.gyro)
    with pytest.raises(ValueError, match="no /world/truth/landmarks"):
        read_truth(path)


# ----------------------------------------------------------------------------- schema 2


def _assert_same_sensors(a, b, dt_ns=0):
    """b read back from a's recording: exactly equal (times shifted by dt_ns if given)."""
    assert (a.agent_id, a.frame_mode) == (b.agent_id, b.frame_mode)
    assert a.calibration.camera == b.calibration.camera
    np.testing.assert_array_equal(b.imu.t, a.imu.t)
    np.testing.assert_array_equal(b.imu.gyro, a.imu.gyro)
    assert [f.t for f in b.frames] == [f.t for f in a.frames]
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.uv, fb.uv)
    assert (a.initial is None) == (b.initial is None)
    if a.initial is not None:
        assert a.initial.t == b.initial.t
        np.testing.assert_array_equal(a.initial.q_ItoG, b.initial.q_ItoG)


def _write_v1(path, sensors):
    """A recording as zenvio wrote schema 1: every message at version 1, cameras
    "pinhole-radtan", an init message per agent, no zenvio.clock metadata."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        for s in sensors:
            aid = s.agent_id
            cal = rec.encode_calibration(aid, s.calibration, s.frame_mode)
            cal.camera.model = "pinhole-radtan"
            t0 = int(rec.to_ns(s.imu.t[0]))
            msgs = [("calibration", cal, t0), ("init", rec.encode_initial(aid, s.initial, s.frame_mode), t0)]
            msgs += [("imu", m, int(np.frombuffer(m.t_ns, "<i8")[-1])) for m in rec.imu_batches(aid, s.imu)]
            msgs += [("camera", rec.encode_frame(aid, f), None) for f in s.frames]
            for name, m, lt in msgs:
                m.schema_version = 1
                lt = m.t_ns if lt is None else lt
                w.write_message(rec.topic(aid, name), m, log_time=lt, publish_time=lt)
        w.finish()


def test_a_schema_1_recording_still_reads_exactly_as_before(recorded, tmp_path):
    res, _ = recorded
    path = tmp_path / "v1.mcap"
    _write_v1(path, res.sensors)
    assert rec.read_clock(path) == 0
    back = read_sensors(path)
    for a, b in zip(res.sensors, back):
        _assert_same_sensors(a, b)
        assert b.calibration.camera.model == "radtan" and b.t0_ns == 0
    # What this build writes is schema 2, and a version it does not know is refused.
    new = tmp_path / "v2.mcap"
    write_sensors_file(new, res.sensors)
    assert {m.schema_version for _t, _lt, m in rec.iter_decoded(new)} == {2} == {rec.SCHEMA_VERSION}
    assert {m.camera.model for _t, _lt, m in rec.iter_decoded(new, ["/agent/0/calibration"])} == {"radtan"}
    future = tmp_path / "v3.mcap"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rec, "SCHEMA_VERSION", 3)
        write_sensors_file(future, res.sensors)
    with pytest.raises(ValueError, match="v3.mcap: /agent/0/.*schema_version 3, this zenvio reads 1, 2"):
        read_sensors(future)


def test_equidistant_camera_round_trips(recorded, tmp_path):
    res, _ = recorded
    fish = [dataclasses.replace(s, calibration=dataclasses.replace(s.calibration, camera=dataclasses.replace(
        s.calibration.camera, model="equidistant", distortion=(0.0034, 0.0007, -0.0021, 0.0002))))
        for s in res.sensors]
    path = tmp_path / "fisheye.mcap"
    write_sensors_file(path, fish)
    for a, b in zip(fish, read_sensors(path)):
        assert b.calibration.camera.model == "equidistant"
        _assert_same_sensors(a, b)


def test_an_agent_without_initial_state_has_no_init_channel(recorded, tmp_path):
    res, _ = recorded
    sensors = [dataclasses.replace(res.sensors[0], initial=None), res.sensors[1]]
    path = tmp_path / "no_init.mcap"
    write_sensors_file(path, sensors)
    topics = list_topics(path)
    assert "/agent/0/init" not in topics and "/agent/1/init" in topics
    back = read_sensors(path)
    assert back[0].initial is None and back[1].initial is not None
    for a, b in zip(sensors, back):
        _assert_same_sensors(a, b)
    # A missing calibration is still an error that names the channel.
    only_imu = tmp_path / "only_imu.mcap"
    with open(only_imu, "wb") as fh:
        w = Writer(fh)
        for m in rec.imu_batches(3, res.sensors[0].imu):
            w.write_message(rec.topic(3, "imu"), m, log_time=0, publish_time=0)
        w.finish()
    with pytest.raises(ValueError, match=r"only_imu.mcap: agent 3 has no /agent/3/calibration message"):
        read_sensors(only_imu)


def test_times_are_written_on_the_source_clock_and_read_back_on_the_process_clock(recorded, tmp_path):
    res, _ = recorded
    t0 = 1_403_636_579_758_555_392  # EuRoC MH_01's first IMU time: beyond float64's exact integers
    sensors = [dataclasses.replace(s, t0_ns=t0) for s in res.sensors]
    path = tmp_path / "clocked.mcap"
    write_sensors_file(path, sensors)
    assert rec.read_clock(path) == t0
    s0 = sensors[0]
    raw = {tp: [] for tp in ("imu", "camera", "init")}
    for tp, lt, m in rec.iter_decoded(path, [rec.topic(0, k) for k in raw]):
        kind = tp.rsplit("/", 1)[1]
        ns = np.frombuffer(m.t_ns, "<i8").tolist() if kind == "imu" else [m.t_ns]
        raw[kind] += ns
        assert lt == ns[-1]  # log times on the source clock too
    assert sorted(raw["imu"]) == [t0 + round(t * 1e9) for t in s0.imu.t.tolist()]
    assert sorted(raw["camera"]) == [t0 + round(f.t * 1e9) for f in s0.frames]
    assert raw["init"] == [t0 + round(s0.initial.t * 1e9)]
    back = read_sensors(path)
    for a, b in zip(sensors, back):
        assert b.t0_ns == t0
        _assert_same_sensors(a, b)  # the process's times, exactly
    # The simulator's recordings (t0 = 0) carry the record too, and read back as before.
    _, plain = recorded
    assert rec.read_clock(plain) == 0 and all(s.t0_ns == 0 for s in read_sensors(plain))
    with pytest.raises(ValueError, match="t0_ns differ"):
        write_sensors_file(tmp_path / "two_clocks.mcap", [sensors[0], res.sensors[1]])
