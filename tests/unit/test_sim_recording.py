"""MCAP recording round trip: write a simulation, read sensors and truth back, equal."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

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
