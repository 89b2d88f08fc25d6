"""zenvio.eval.datasets: ASL ground truth (EuRoC state_groundtruth_estimate0, TUM-VI mocap0)
and its mapping into an agent's own frame, on synthetic CSVs of a known motion."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.eval.datasets import own_frame_transform, read_asl_truth, truth_in_own_frame
from zenvio.sim.simulate import _own_frame

REPO = Path(__file__).resolve().parents[2]
T0 = 1_403_715_273_262_142_976
DT_NS = 5_000_000  # 200 Hz
N = 201
# The motion: yaw at a constant rate over a fixed roll (R = Rz(yaw0 + w t) Rx(roll)), so
# slerp between samples is exact; position and velocity linear / constant, so linear
# interpolation is exact too.
YAW0, YAW_RATE, ROLL = 0.7, 0.4, 0.15
P0, V = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.2, -0.1])
BG, BA = np.array([1e-3, -2e-3, 3e-3]), np.array([0.02, -0.03, 0.04])


def _rot(t):
    return Rotation.from_euler("z", (YAW0 + YAW_RATE * np.asarray(t)).reshape(-1, 1)) * Rotation.from_euler("x", ROLL)


def _motion(t0_ns: int = T0):
    t_ns = t0_ns + DT_NS * np.arange(N, dtype=np.int64)
    t = (t_ns - t0_ns) * 1e-9
    return t_ns, _rot(t), P0 + t[:, None] * V


def _num(x) -> str:
    return repr(float(x))  # shortest round-trip text of the float


def _write(path: Path, header: str, rows: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def _euroc(root: Path, t0_ns: int = T0) -> Path:
    t_ns, R, p = _motion(t0_ns)
    q = R.as_quat()  # xyzw; the file is w first
    rows = [",".join([str(t_ns[i]), *map(_num, p[i]), _num(q[i, 3]), *map(_num, q[i, :3]),
                      *map(_num, V), *map(_num, BG), *map(_num, BA)]) for i in range(N)]
    return _write(root / "mav0/state_groundtruth_estimate0/data.csv",
                  "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                  "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                  "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                  "b_a_RS_S_z [m s^-2]", rows)


def _mocap(root: Path) -> Path:
    t_ns, R, p = _motion()
    q = R.as_quat()
    rows = [",".join([str(t_ns[i]), *map(_num, p[i]), _num(q[i, 3]), *map(_num, q[i, :3])]) for i in range(N)]
    return _write(root / "mav0/mocap0/data.csv",
                  "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []",
                  rows)


def _same_rotation(q_a, q_b, atol=1e-9):
    d = (Rotation.from_quat(q_a).inv() * Rotation.from_quat(q_b)).magnitude()
    assert np.max(d) < atol, np.max(d)


def test_euroc_ground_truth_is_read_with_xyzw_quaternions(tmp_path):
    _euroc(tmp_path)
    truth = read_asl_truth(tmp_path)
    t_ns, R, p = _motion()
    assert truth.source.parent.name == "state_groundtruth_estimate0" and len(truth) == N
    assert truth.t_ns.dtype == np.int64
    np.testing.assert_array_equal(truth.t_ns, t_ns)
    # wxyz in the file -> xyzw: the same numbers, reordered, not only the same rotation.
    np.testing.assert_allclose(truth.q_ItoW, R.as_quat(), atol=1e-15)
    np.testing.assert_allclose(truth.p_IinW, p, atol=1e-15)
    np.testing.assert_array_equal(truth.v_IinW, np.tile(V, (N, 1)))
    np.testing.assert_array_equal(truth.bg, np.tile(BG, (N, 1)))
    np.testing.assert_array_equal(truth.ba, np.tile(BA, (N, 1)))
    assert read_asl_truth(tmp_path / "mav0").t_ns[0] == T0  # mav0 itself works too


def test_a_wxyz_quaternion_is_not_read_as_xyzw(tmp_path):
    # (w, x, y, z) = (0, 0, 0, 1), a 180 deg yaw: read as xyzw it would be the identity.
    _write(tmp_path / "mav0/mocap0/data.csv", "#timestamp,px,py,pz,qw,qx,qy,qz",
           [f"{T0},0,0,0,0,0,0,1", f"{T0 + DT_NS},0,0,0,0,0,0,1"])
    truth = read_asl_truth(tmp_path)
    np.testing.assert_array_equal(truth.q_ItoW[0], [0, 0, 1, 0])


def test_mocap0_is_the_fallback_without_velocity_and_biases(tmp_path):
    _mocap(tmp_path)
    truth = read_asl_truth(tmp_path)
    assert truth.source.parent.name == "mocap0"
    _, R, p = _motion()
    _same_rotation(truth.q_ItoW, R.as_quat())
    np.testing.assert_allclose(truth.p_IinW, p, atol=1e-15)
    for a in (truth.v_IinW, truth.bg, truth.ba):
        assert a.shape == (N, 3) and np.all(np.isnan(a))
    _euroc(tmp_path)  # with both, the estimate (it has v and biases) wins
    assert read_asl_truth(tmp_path).source.parent.name == "state_groundtruth_estimate0"


def test_no_ground_truth_is_none():
    assert read_asl_truth(REPO / "tests/data/euroc_micro_v1_01") is None


def test_a_folder_that_is_no_dataset_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        read_asl_truth(tmp_path / "nowhere")


@pytest.mark.parametrize("row, match", [
    (f"{T0 + 3 * DT_NS},1,2,3,1,0,0", r"data.csv:5: expected 8 comma-separated columns"),
    (f"{T0 + 3 * DT_NS},1,2,x,1,0,0,0", r"data.csv:5: non-numeric value"),
    (f"{T0 + 3 * DT_NS},1,2,3,2,0,0,0", r"data.csv:5: quaternion \(qw qx qy qz\) has norm 2"),
    (f"{T0 + 1 * DT_NS},1,2,3,1,0,0,0", r"data.csv:5: timestamp \d+ is not after line 4's"),
])
def test_bad_rows_name_the_file_and_line(tmp_path, row, match):
    rows = [f"{T0 + i * DT_NS},1,2,3,1,0,0,0" for i in range(6)]
    rows[3] = row
    _write(tmp_path / "mav0/mocap0/data.csv", "#timestamp,px,py,pz,qw,qx,qy,qz", rows)
    with pytest.raises(ValueError, match=match):
        read_asl_truth(tmp_path)


def test_own_frame_is_the_pose_at_t_start_with_yaw_and_position_zeroed(tmp_path):
    _euroc(tmp_path)
    truth = read_asl_truth(tmp_path)
    t0_ns = T0 - 20_000_000          # the source's t0: 20 ms before the first truth sample
    t_start = 0.02 + 0.3 + 0.0025     # halfway between two samples, s since t0_ns
    own = truth_in_own_frame(truth, t0_ns, t_start, agent_id=3)
    assert own.agent_id == 3
    np.testing.assert_allclose(own.t, 0.02 + DT_NS * 1e-9 * np.arange(N), atol=1e-12)

    # The frame: the interpolated true pose at t_start (exact for this motion), yaw kept.
    ts = t_start - 0.02  # since the first truth sample
    T = own.T_ownToWorld
    np.testing.assert_allclose(T[:3, 3], P0 + ts * V, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("z", YAW0 + YAW_RATE * ts).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])

    # Everything mapped into it: at t_start the pose is (Rx(roll), 0), yaw and position zeroed.
    i = np.searchsorted(own.t, t_start)
    a = (t_start - own.t[i - 1]) / (own.t[i] - own.t[i - 1])
    np.testing.assert_allclose((1 - a) * own.p_IinG[i - 1] + a * own.p_IinG[i], 0.0, atol=1e-12)
    yaw_rel = YAW_RATE * (own.t - t_start)
    _same_rotation(own.q_ItoG, (Rotation.from_euler("z", yaw_rel[:, None]) * Rotation.from_euler("x", ROLL)).as_quat())
    # Gravity-aligned: the own frame's z is the world's.
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 0, 1], atol=1e-15)
    R_wo = T[:3, :3]
    np.testing.assert_allclose(own.v_IinG, np.tile(R_wo.T @ V, (N, 1)), atol=1e-12)
    np.testing.assert_array_equal(own.bg, truth.bg)  # biases live in the IMU frame
    np.testing.assert_array_equal(own.ba, truth.ba)

    # T_ownToWorld maps the own-frame truth back onto the world truth.
    np.testing.assert_allclose(own.p_IinG @ R_wo.T + T[:3, 3], truth.p_IinW, atol=1e-12)
    _same_rotation((Rotation.from_matrix(R_wo) * Rotation.from_quat(own.q_ItoG)).as_quat(), truth.q_ItoW)


def test_own_frame_at_a_sample_time_and_without_velocity(tmp_path):
    _mocap(tmp_path)
    truth = read_asl_truth(tmp_path)
    own = truth_in_own_frame(truth, T0, 0.5, agent_id=0)
    k = 100  # t = 0.5 s
    np.testing.assert_allclose(own.p_IinG[k], 0.0, atol=1e-12)
    _same_rotation(own.q_ItoG[k], Rotation.from_euler("x", ROLL).as_quat())
    assert np.all(np.isnan(own.v_IinG)) and np.all(np.isnan(own.bg))


def test_own_frame_yaw_mirrors_the_simulator():
    rng = np.random.default_rng(7)
    for q in Rotation.random(50, random_state=rng).as_quat():
        p = rng.normal(size=3)
        np.testing.assert_array_equal(own_frame_transform(q, p), _own_frame(q, p))


def test_t_start_outside_the_truth_is_an_error(tmp_path):
    _euroc(tmp_path)
    truth = read_asl_truth(tmp_path)
    with pytest.raises(ValueError, match=r"t_start 1.500000 s is outside the ground truth's 0.000000 .. 1.000000 s"):
        truth_in_own_frame(truth, T0, 1.5, agent_id=0)
    with pytest.raises(ValueError, match="outside"):
        truth_in_own_frame(truth, T0 + 10_000_000, 0.0 - 0.02, agent_id=0)


def test_own_frame_is_the_one_the_estimator_starts_in_even_with_the_imu_x_axis_up():
    """A dataset's agent starts itself (no initial state): its frame is
    gravity_aligned_rotation's, which takes the heading of the IMU's y axis when x is near
    vertical (EuRoC's IMU). The truth is judged in that frame, not one turned about gravity."""
    from zenvio.agent.estimator.static_init import gravity_aligned_rotation
    from zenvio.eval.datasets import DatasetTruth

    rng = np.random.default_rng(3)
    for tilt_deg in (5.0, 80.0, 88.0):  # x axis 85, 10 and 2 deg from vertical
        R = Rotation.from_euler("zy", [rng.uniform(-3, 3), -tilt_deg], degrees=True)
        R = Rotation.from_euler("z", rng.uniform(-3, 3)) * R
        n = 5
        truth = DatasetTruth(source="t", t_ns=np.arange(n, dtype=np.int64) * 10**8, p_IinW=rng.normal(size=(n, 3)),
                             q_ItoW=np.tile(R.as_quat(), (n, 1)), v_IinW=np.zeros((n, 3)), bg=np.zeros((n, 3)),
                             ba=np.zeros((n, 3)))
        own = truth_in_own_frame(truth, 0, 0.2, agent_id=0)
        R_est = gravity_aligned_rotation(R.inv().apply([0.0, 0.0, 1.0]))  # at rest: specific force is up
        _same_rotation(own.q_ItoG[2], Rotation.from_matrix(R_est).as_quat())
