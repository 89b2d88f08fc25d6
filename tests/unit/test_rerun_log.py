"""rerun recordings of runs (zenvio.eval.rerun_log), read back with rerun's own readers.

The .rrd files are read with ``rerun.chunk.RrdReader`` and the sensor MCAP with
``rerun.chunk.McapReader``: what a viewer would load, not our own writer's view of it.
"""
from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import McapReader
from scipy.spatial.transform import Rotation

from zenvio.eval import metrics
from zenvio.eval.rerun_log import (
    RunVisualizer,
    add_rerun_args,
    count_rows,
    growing_path,
    mcap_to_rrd,
    read_column,
    read_static,
    visualizer_from_args,
    write_run_rrd,
)
from zenvio.sensors import PoseEstimates
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording
from zenvio.sim.types import AgentTruth

F32 = dict(rtol=0, atol=2e-6)  # rerun stores positions and quaternions as float32


def _truth(aid: int, n: int, rate_hz: float, rng, T=None) -> AgentTruth:
    t = np.arange(n) / rate_hz
    p = np.c_[np.cos(0.5 * t), np.sin(0.5 * t), 0.1 * t] + rng.normal(0, 1e-3, (n, 3))
    q = Rotation.from_euler("zyx", np.c_[0.5 * t, 0.1 * np.sin(t), 0.05 * t]).as_quat()
    z = np.zeros((n, 3))
    return AgentTruth(aid, t, q, p, z, z, z, np.eye(4) if T is None else T)


def _estimate(truth: AgentTruth, stride: int, rng, cov_diag=None) -> PoseEstimates:
    sel = np.arange(0, len(truth.t), stride)
    n = len(sel)
    dq = Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3)))
    cov = (np.tile(np.diag(cov_diag), (n, 1, 1)) if cov_diag is not None
           else np.full((n, 6, 6), np.nan))
    return PoseEstimates(truth.t[sel], (dq * Rotation.from_quat(truth.q_ItoG[sel])).as_quat(),
                         truth.p_IinG[sel] + rng.normal(0, 0.02, (n, 3)), cov)


@pytest.fixture(scope="module")
def run_rrd(tmp_path_factory):
    """Two agents with non-consecutive ids: 7 in the shared frame with a covariance,
    3 in its own frame (placed in the world by T_ownToWorld), landmarks, keyframes and
    one merge."""
    rng = np.random.default_rng(11)
    T3 = np.eye(4)
    T3[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    T3[:3, 3] = [2.0, -1.0, 0.0]
    truths = [_truth(7, 801, 100.0, rng), _truth(3, 601, 100.0, rng, T3)]
    cov_diag = [1e-4, 1e-4, 1e-4, 4e-4, 1e-4, 9e-4]
    ests = [_estimate(truths[0], 10, rng, cov_diag), _estimate(truths[1], 7, rng)]
    landmarks = rng.uniform(-3, 3, (250, 3))
    kfs = {7: [(f, ests[0].t[10 * f], ests[0].p_IinG[10 * f], ests[0].q_ItoG[10 * f]) for f in range(6)]}
    T_merge = np.eye(4)
    T_merge[:3, 3] = [0.5, 0.0, 0.0]
    merges = [(4.0, "merge: agents 3, 7", {3: T_merge})]
    path = write_run_rrd(tmp_path_factory.mktemp("rrd") / "run.rrd", ests, truths, landmarks,
                         keyframes=kfs, merges=merges)
    return dict(path=path, ests=ests, truths=truths, landmarks=landmarks, kfs=kfs,
                T3=T3, T_merge=T_merge, cov_diag=np.asarray(cov_diag))


def test_run_rrd_holds_the_layout_and_one_row_per_pose(run_rrd):
    rows = count_rows(run_rrd["path"])
    static = count_rows(run_rrd["path"], static=True)
    for est, truth in zip(run_rrd["ests"], run_rrd["truths"]):
        a = truth.agent_id
        assert rows[f"world/agent/{a}/estimate/body"] == len(est.t)
        assert rows[f"world/agent/{a}/truth/body"] == len(truth.t)
        assert rows[f"world/agent/{a}/estimate"] > 1 and rows[f"world/agent/{a}/truth"] > 1
        assert rows[f"metrics/agent/{a}/pos_err_m"] == len(est.t)
    assert rows["world/agent/7/estimate/cov"] == len(run_rrd["ests"][0].t)
    assert "world/agent/3/estimate/cov" not in rows  # no covariance, no ellipsoids
    assert rows["world/agent/7/keyframes"] == len(run_rrd["kfs"][7])
    assert rows["events/merge"] == 1
    assert "world/landmarks" in static and "world/landmarks" not in rows
    assert len(read_static(run_rrd["path"], "world/landmarks", "Points3D:positions")) == 250


def test_run_rrd_values_round_trip(run_rrd):
    path = run_rrd["path"]
    for est, truth in zip(run_rrd["ests"], run_rrd["truths"]):
        a = truth.agent_id
        t, p = read_column(path, f"world/agent/{a}/estimate/body", "Transform3D:translation")
        _, q = read_column(path, f"world/agent/{a}/estimate/body", "Transform3D:quaternion")
        np.testing.assert_allclose(t, est.t, atol=1e-9)
        np.testing.assert_allclose(p, est.p_IinG, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(q, est.q_ItoG, **F32)
        # The growing path ends with the whole trajectory: every estimate (10 Hz or
        # less), the 100 Hz truth thinned to the 20 Hz vertex rate, both ends kept.
        _, strips = read_column(path, f"world/agent/{a}/estimate", "LineStrips3D:strips")
        np.testing.assert_allclose(strips[-1], est.p_IinG, rtol=1e-6, atol=1e-5)
        _, strips = read_column(path, f"world/agent/{a}/truth", "LineStrips3D:strips")
        assert len(strips[-1]) == round(20 * (truth.t[-1] - truth.t[0])) + 1
        np.testing.assert_allclose(strips[-1][[0, -1]], truth.p_IinG[[0, -1]], rtol=1e-6, atol=1e-5)
        e = metrics.pose_errors(est, truth, "none", metrics.DEFAULT_MAX_DT)
        _, err = read_column(path, f"metrics/agent/{a}/pos_err_m", "Scalars:scalars")
        np.testing.assert_allclose(err, e["pos_err_m"], rtol=1e-9)


def test_run_rrd_covariance_ellipsoid_is_the_k_sigma_position_bound(run_rrd):
    _, half = read_column(run_rrd["path"], "world/agent/7/estimate/cov", "Ellipsoids3D:half_sizes")
    _, centers = read_column(run_rrd["path"], "world/agent/7/estimate/cov", "Ellipsoids3D:centers")
    # dp block of [dtheta, dp] is diag(4e-4, 1e-4, 9e-4): 3 sigma = 0.06, 0.03, 0.09 m.
    expect = np.sort(3.0 * np.sqrt(run_rrd["cov_diag"][3:]))
    np.testing.assert_allclose(np.sort(half, axis=1), np.tile(expect, (len(half), 1)), rtol=1e-6)
    np.testing.assert_allclose(centers, run_rrd["ests"][0].p_IinG, rtol=1e-6, atol=1e-5)


def test_rotated_covariance_ellipsoid_reproduces_the_position_covariance(tmp_path):
    rng = np.random.default_rng(5)
    n = 4
    R = Rotation.random(n, random_state=rng).as_matrix()
    P = R @ np.diag([1e-4, 4e-4, 2.5e-3]) @ np.swapaxes(R, 1, 2)
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = np.eye(3) * 1e-2  # orientation block: must not leak into the ellipsoid
    cov[:, 3:, 3:] = P
    path = tmp_path / "cov.rrd"
    with RunVisualizer(path=path) as viz:
        viz.log_estimate(1, np.arange(n) * 0.1, rng.normal(size=(n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)),
                         cov, cov_sigma=2.0)
    _, half = read_column(path, "world/agent/1/estimate/cov", "Ellipsoids3D:half_sizes")
    _, quat = read_column(path, "world/agent/1/estimate/cov", "Ellipsoids3D:quaternions")
    Q = Rotation.from_quat(quat).as_matrix()
    P_back = Q @ (np.eye(3) * (half / 2.0)[:, None, :] ** 2) @ np.swapaxes(Q, 1, 2)
    np.testing.assert_allclose(P_back, P, rtol=0, atol=1e-8)


def test_run_rrd_places_agent_frames_from_truth_then_merge(run_rrd):
    t, tr = read_column(run_rrd["path"], "world/agent/3", "Transform3D:translation")
    _, R = read_column(run_rrd["path"], "world/agent/3", "Transform3D:mat3x3")
    assert list(t) == [0.0, 4.0]  # truth's T_ownToWorld at the start, the merge at 4 s
    np.testing.assert_allclose(tr, [run_rrd["T3"][:3, 3], run_rrd["T_merge"][:3, 3]], **F32)
    # rerun's Mat3x3 is column-major.
    np.testing.assert_allclose(R[0].reshape(3, 3).T, run_rrd["T3"][:3, :3], **F32)
    assert "world/agent/7" not in count_rows(run_rrd["path"])  # shared frame: no transform


def test_growing_path_snapshots_and_decimation():
    t = np.arange(306) * 0.01  # ends at 3.05 s, between two snapshot times
    p = np.c_[t, t ** 2, np.zeros_like(t)]
    times, strips = growing_path(t, p, period_s=0.5, max_vertices=1000)
    np.testing.assert_allclose(times, [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.05], atol=1e-9)
    assert [len(s) for s in strips] == [int(round(x / 0.01)) + 1 for x in times]
    np.testing.assert_array_equal(strips[-1], p)
    _, thin = growing_path(t, p, period_s=0.5, max_vertices=1000, vertex_rate_hz=10.0)
    assert len(thin[-1]) == 32  # 0.0, 0.1, ..., 3.0 s and the end at 3.05 s
    np.testing.assert_array_equal(thin[-1][-2:], p[[300, 305]])
    assert all(len(a) == round(x * 10) + 1 for a, x in zip(thin[:-1], times[:-1]))
    _, capped = growing_path(t, p, period_s=1.0, max_vertices=20)
    assert all(len(s) <= 20 for s in capped)
    np.testing.assert_array_equal(capped[-1][[0, -1]], p[[0, -1]])  # ends kept


def test_live_poses_and_keyframes(tmp_path):
    path = tmp_path / "live.rrd"
    rng = np.random.default_rng(2)
    ps = rng.normal(size=(25, 3))
    with RunVisualizer(mode="save", path=path, trail_period_s=1.0, trail_rate_hz=None) as viz:
        for i, p in enumerate(ps):
            viz.log_pose(5, 0.1 * i, p, [0, 0, 0, 1])
            if i % 5 == 0:
                viz.log_keyframe(5, 100 + i, 0.1 * i, p)
    rows = count_rows(path)
    assert rows["world/agent/5/pose/body"] == len(ps)
    assert rows["world/agent/5/pose"] == 3  # trail at 0.1, 1.1, 2.1 s (period 1 s)
    _, kf = read_column(path, "world/agent/5/keyframes", "Points3D:positions", all_instances=True)
    assert [len(k) for k in kf] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(kf[-1], ps[::5], rtol=1e-6, atol=1e-6)
    _, trail = read_column(path, "world/agent/5/pose", "LineStrips3D:strips")
    np.testing.assert_allclose(trail[-1], ps[:22], rtol=1e-6, atol=1e-6)
    # At a 4 Hz vertex rate the 10 Hz live poses thin to every third one, ending at the newest.
    path2 = tmp_path / "thin.rrd"
    with RunVisualizer(path=path2, trail_period_s=1.0, trail_rate_hz=4.0) as viz:
        for i, p in enumerate(ps):
            viz.log_pose(5, 0.1 * i, p, [0, 0, 0, 1])
    _, trail = read_column(path2, "world/agent/5/pose", "LineStrips3D:strips")
    np.testing.assert_allclose(trail[-1], ps[[0, 3, 6, 9, 12, 15, 18, 21]], rtol=1e-6, atol=1e-6)


def test_spawn_without_a_display_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(ValueError, match="display.*serve"):
        RunVisualizer(mode="spawn", path=tmp_path / "x.rrd")


def test_live_poses_from_several_threads(tmp_path):
    """Nodes log from their own threads: every pose lands on its agent's entity."""

    path = tmp_path / "threads.rrd"
    with RunVisualizer(path=path, trail_period_s=0.2) as viz:
        def node(aid):
            for i in range(60):
                viz.log_pose(aid, 0.05 * i, [aid, 0.01 * i, 0], [0, 0, 0, 1])
        threads = [threading.Thread(target=node, args=(a,)) for a in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    rows = count_rows(path)
    for a in range(4):
        assert rows[f"world/agent/{a}/pose/body"] == 60
        _, p = read_column(path, f"world/agent/{a}/pose/body", "Transform3D:translation")
        np.testing.assert_allclose(p[:, 0], a)  # no pose crossed into another agent
        np.testing.assert_allclose(p[:, 1], 0.01 * np.arange(60), atol=1e-6)  # times kept


def test_bad_input_names_the_field(tmp_path):
    with pytest.raises(ValueError, match="save.*path"):
        RunVisualizer(mode="save")
    with pytest.raises(ValueError, match="mode"):
        RunVisualizer(mode="window", path=tmp_path / "x.rrd")
    with pytest.raises(ValueError, match="no rerun viewer listening"):
        RunVisualizer(mode="connect", url=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    with pytest.raises(ValueError, match="rerun url"):
        RunVisualizer(mode="connect", url="http://127.0.0.1:9876/")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        RunVisualizer(path=tmp_path / "nowhere" / "x.rrd")
    with RunVisualizer(path=tmp_path / "x.rrd") as viz:
        with pytest.raises(ValueError, match=r"estimate p: expected shape \(4, 3\)"):
            viz.log_estimate(0, np.arange(4.0), np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (4, 1)))
        with pytest.raises(ValueError, match="estimate cov"):
            viz.log_estimate(0, np.arange(2.0), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)),
                             cov=np.zeros((2, 3, 3)))
        viz.set_agent_frame(2, np.diag([-1.0, -1.0, 1.0, 1.0]))
        with pytest.raises(ValueError, match="agent 2 has its own frame.*frame='own'"):
            viz.log_estimate(2, [0.0], np.zeros((1, 3)), [[0, 0, 0, 1.0]], frame="world")
        viz.log_estimate(2, [0.0], np.zeros((1, 3)), [[0, 0, 0, 1.0]], frame="own")
        with pytest.raises(ValueError, match="non-decreasing"):
            viz.log_truth(0, [1.0, 0.0], np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(ValueError, match="2 estimates but 1 truths"):
        write_run_rrd(tmp_path / "y.rrd", [None, None], [None])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rerun_cli(args: list[str], home: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("rerun")
    return subprocess.Popen([str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={"RERUN_ANALYTICS": "0", "PATH": "/usr/bin:/bin", "HOME": str(home)})


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _rows_soon(path: Path, entity: str, want: int, timeout_s: float = 10.0) -> dict:
    """count_rows of a file another process is still writing, once entity has want rows."""
    deadline = time.monotonic() + timeout_s
    rows: dict = {}
    while time.monotonic() < deadline:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a still-open .rrd has no footer yet
            try:
                rows = count_rows(path)
            except Exception:  # not created yet, or a half-written first message
                rows = {}
        if rows.get(entity) == want:
            break
        time.sleep(0.05)
    return rows


def test_connect_streams_to_a_running_rerun_server(tmp_path):
    """--rerun connect: a real `rerun --serve-grpc --save` process receives the stream
    (and the --rerun flags build that visualizer, teeing the report's .rrd)."""

    port = _free_port()
    received, tee = tmp_path / "received.rrd", tmp_path / "tee.rrd"
    proc = _rerun_cli(["--serve-grpc", "--port", str(port), "--save", str(received)], tmp_path)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # wait until the server listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        parser = argparse.ArgumentParser()
        add_rerun_args(parser)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        args = parser.parse_args(["--rerun", "connect", "--rerun-url", url])
        with visualizer_from_args(args, tee) as viz:
            for i in range(12):
                viz.log_pose(1, 0.1 * i, [0.1 * i, 0, 0], [0, 0, 0, 1])
            viz.log_merge_event(1.0, "merge")
        got = _rows_soon(received, "world/agent/1/pose/body", 12)
    finally:
        _stop(proc)
    assert got["world/agent/1/pose/body"] == 12 and got["events/merge"] == 1
    assert count_rows(tee)["world/agent/1/pose/body"] == 12
    assert visualizer_from_args(parser.parse_args([]), tee) is None


def test_serve_buffers_for_a_viewer_that_connects_late(tmp_path):
    """--rerun serve: data logged before any viewer connects reaches a `rerun URL` client."""
    received = tmp_path / "received.rrd"
    viz = RunVisualizer(mode="serve", port=_free_port())
    proc = None
    try:
        for i in range(9):
            viz.log_pose(4, 0.1 * i, [0, 0.1 * i, 0], [0, 0, 0, 1])
        viz.flush()
        proc = _rerun_cli([viz.url, "--port", str(_free_port()), "--save", str(received)], tmp_path)
        got = _rows_soon(received, "world/agent/4/pose/body", 9)
    finally:
        viz.close()
        if proc is not None:
            _stop(proc)
    assert viz.url.endswith("/proxy")
    assert got.get("world/agent/4/pose/body") == 9


def test_sensor_mcap_is_readable_by_rerun(tmp_path):
    """The `zenvio sim` MCAP through rerun's MCAP reader: every agent's channels arrive,
    with the protobuf messages decoded to the same frames and IMU samples."""

    res = simulate(load_scenario("ar_table", duration_s=2.0), 0)
    mcap = tmp_path / "sim.mcap"
    write_recording(mcap, res)
    reader = McapReader(mcap, timeline_type="duration_ns")
    msgs: dict[str, list] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        col = next((n for n in rb.schema.names if n.endswith(":message")), None)
        if col is None:  # a foxglove.* channel: drawn as rerun archetypes, no opaque message column
            continue
        msgs.setdefault(chunk.entity_path.lstrip("/"), []).extend(m[0] for m in rb.column(col).to_pylist())
    assert len(res.sensors) >= 2
    for s in res.sensors:
        a = s.agent_id
        cams = sorted(msgs[f"agent/{a}/camera"], key=lambda m: m["t_ns"])
        assert len(cams) == len(s.frames)
        assert all(m["agent_id"] == a for m in cams)
        t_ns = np.round(np.array([f.t for f in s.frames]) * 1e9)
        np.testing.assert_array_equal([m["t_ns"] for m in cams], t_ns)
        mid = len(cams) // 2
        uv = np.frombuffer(cams[mid]["uv"], "<f8").reshape(-1, 2)
        np.testing.assert_array_equal(uv, s.frames[mid].uv)
        assert sum(m["count"] for m in msgs[f"agent/{a}/imu"]) == len(s.imu.t)
        assert len(msgs[f"agent/{a}/calibration"]) == 1
    rrd = mcap_to_rrd(mcap, tmp_path / "sim.rrd")
    rows = count_rows(rrd)
    assert all(rows[f"agent/{s.agent_id}/camera"] == len(s.frames) for s in res.sensors)
