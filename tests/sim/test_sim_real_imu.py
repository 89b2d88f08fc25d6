"""Real-IMU mode: the recorded EuRoC IMU and the ground-truth camera poses line up."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.trajectory import read_pose_file, remove_position_steps


def _strapdown(t, gyro, accel, q0, p0, v0, bg, ba, gravity):
    """Midpoint strapdown integration with per-sample biases; returns positions (N, 3)."""
    R = Rotation.from_quat(q0).as_matrix()
    p, v = p0.copy(), v0.copy()
    g = np.array([0.0, 0.0, -gravity])
    out = [p.copy()]
    for i in range(len(t) - 1):
        dt = t[i + 1] - t[i]
        w = 0.5 * (gyro[i] + gyro[i + 1]) - bg[i]
        a0 = R @ (accel[i] - ba[i])
        R1 = R @ Rotation.from_rotvec(w * dt).as_matrix()
        a1 = R1 @ (accel[i + 1] - ba[i])
        a = 0.5 * (a0 + a1) + g
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        R = R1
        out.append(p.copy())
    return np.array(out)


@pytest.mark.parametrize("seq", ["MH_04_difficult", "MH_05_difficult"])
def test_real_imu_integrates_along_ground_truth(shared_data, seq):
    d = shared_data / "euroc"
    cfg = load_scenario("room", duration_s=31.0, agents={"count": 1},
                        trajectory={"kind": "file", "files": [str(d / f"{seq}.csv")]},
                        imu={"files": [str(d / f"{seq}_imu0.csv")]})
    res = simulate(cfg, seed=0)
    s, tr = res.sensors[0], res.truth[0]
    assert s.calibration.imu_rate_hz == pytest.approx(200.0, rel=1e-3)
    assert s.calibration.camera_rate_hz == pytest.approx(20.0, rel=1e-3)
    # Frames are IMU samples; the IMU covers [first frame, last frame]; truth on the IMU grid.
    assert set(f.t for f in s.frames) <= set(s.imu.t.tolist())
    assert s.imu.t[0] == s.frames[0].t == 0.0 and s.imu.t[-1] == s.frames[-1].t
    np.testing.assert_array_equal(tr.t, s.imu.t)
    # The initial state is the truth with the file's biases.
    np.testing.assert_array_equal(s.initial.bg, tr.bg[0])
    np.testing.assert_array_equal(s.initial.p_IinG, tr.p_IinG[0])

    def window_error(t0, shift):
        i0 = int(np.searchsorted(s.imu.t, t0))
        n = int(round(4.0 * s.calibration.imu_rate_hz))  # 4 s windows
        sl = slice(i0, i0 + n)
        p = _strapdown(s.imu.t[sl], s.imu.gyro[i0 + shift:i0 + shift + n],
                       s.imu.accel[i0 + shift:i0 + shift + n], tr.q_ItoG[i0], tr.p_IinG[i0],
                       tr.v_IinG[i0], tr.bg[sl], tr.ba[sl], s.calibration.gravity_mps2)
        return np.linalg.norm(p - tr.p_IinG[sl], axis=1).max()

    starts = [2.0, 8.0, 20.0, 26.0]
    aligned = np.array([window_error(t0, 0) for t0 in starts])
    assert np.median(aligned) < 0.3 and aligned.max() < 0.5, f"{seq}: {aligned}"
    # Sensitive to the clock: the IMU 0.2 s late drifts far more.
    shifted = np.array([window_error(t0, 40) for t0 in starts])
    assert shifted.mean() > 2 * aligned.mean(), f"{seq}: {aligned} vs {shifted}"


def test_imu_file_not_covering_trajectory_is_rejected(shared_data, tmp_path):
    d = shared_data / "euroc"
    lines = (d / "MH_04_difficult_imu0.csv").read_text().splitlines()
    short = tmp_path / "short_imu0.csv"
    short.write_text("\n".join(lines[:3000]) + "\n")  # ~15 s of a ~100 s sequence
    cfg = load_scenario("room", duration_s=30.0, agents={"count": 1},
                        trajectory={"kind": "file", "files": [str(d / "MH_04_difficult.csv")]},
                        imu={"files": [str(short)]})
    with pytest.raises(ValueError, match="short_imu0.csv.*does not cover"):
        simulate(cfg, seed=0)


def test_keep_clocks_models_visits_at_different_times(shared_data):
    d = shared_data / "euroc"
    files = [str(d / "MH_04_difficult.csv"), str(d / "MH_05_difficult.csv")]
    rebased = simulate(load_scenario("room", duration_s=3.0, agents={"count": 2},
                                     trajectory={"kind": "file", "files": files}), seed=0)
    kept = simulate(load_scenario("room", duration_s=3.0, agents={"count": 2},
                                  trajectory={"kind": "file", "files": files, "keep_clocks": True}), seed=0)
    assert [s.frames[0].t for s in rebased.sensors] == [0.0, 0.0]
    gap = kept.sensors[1].frames[0].t - kept.sensors[0].frames[0].t
    # MH_05's ground truth starts ~390.6 s after MH_04's (file clocks, ns).
    expected = (read_pose_file(files[1]).t_ns[0] - read_pose_file(files[0]).t_ns[0]) * 1e-9
    assert gap == pytest.approx(expected, abs=1.0 / 400 + 1e-9)
    # Same motion, at most one IMU sample (2.5 ms) apart after snapping to the grid.
    n = min(len(kept.truth[1].t), len(rebased.truth[1].t))
    assert n > 1000
    np.testing.assert_allclose(kept.truth[1].p_IinG[:n], rebased.truth[1].p_IinG[:n], atol=2e-3)


def _real_sim(d, seq, gt, duration):
    cfg = load_scenario("room", duration_s=duration, agents={"count": 1},
                        trajectory={"kind": "file", "files": [str(d / gt)]},
                        imu={"files": [str(d / f"{seq}_imu0.csv")]})
    return simulate(cfg, seed=0)


def test_real_imu_clock_and_frames_match_the_truth(shared_data):
    """The camera's truth and the real IMU share clock and body frame (MH_05: static first second)."""
    res = _real_sim(shared_data / "euroc", "MH_05_difficult", "MH_05_difficult.csv", 20.0)
    s, tr = res.sensors[0], res.truth[0]
    # Frame: at rest the accelerometer reads R_GtoI (0, 0, +g) + ba.
    rest = s.imu.t < 0.8
    f_I = (s.imu.accel[rest] - tr.ba[rest]).mean(axis=0)
    up_I = Rotation.from_quat(tr.q_ItoG[0]).inv().apply([0.0, 0.0, 1.0])
    angle = np.degrees(np.arccos(np.clip(f_I @ up_I / np.linalg.norm(f_I), -1, 1)))
    assert angle < 0.5, f"gravity in the IMU frame {angle:.2f} deg off the truth's attitude"
    # Clock: the gyro best matches the truth's body rate at zero shift (to 1 ms).
    R = Rotation.from_quat(tr.q_ItoG)
    w_truth = (R[:-1].inv() * R[1:]).as_rotvec() / np.diff(tr.t)[:, None]  # at interval midpoints
    t_mid = 0.5 * (tr.t[1:] + tr.t[:-1])
    moving = s.imu.t > 2.0
    shifts = np.arange(-10, 11) * 1e-3
    err = []
    for sh in shifts:
        w = np.column_stack([np.interp(s.imu.t[moving] + sh, t_mid, w_truth[:, i]) for i in range(3)])
        err.append(np.sqrt(np.mean((s.imu.gyro[moving] - tr.bg[moving] - w) ** 2)))
    assert abs(shifts[int(np.argmin(err))]) <= 1e-3, dict(zip(shifts.round(3), np.round(err, 4)))


def test_real_imu_truth_is_the_recorded_ground_truth_without_its_steps(shared_data):
    """Camera truth = the recorded poses (not a smoothed spline), with EuRoC's one-sample
    position steps (tens of m/s, not measured by the IMU) taken out."""

    d = shared_data / "euroc"
    res = _real_sim(d, "MH_04_difficult", "MH_04_difficult.csv", 50.0)
    tr = res.truth[0]
    track = read_pose_file(d / "MH_04_difficult.csv")
    t_file = (track.t_ns - track.t_ns[0]) * 1e-9
    on = np.isin(np.round(t_file, 6), np.round(tr.t, 6))  # file samples that are IMU samples
    assert on.sum() > 5000
    i_tr = np.searchsorted(np.round(tr.t, 6), np.round(t_file[on], 6))
    dR = (Rotation.from_quat(tr.q_ItoG[i_tr]).inv() * Rotation.from_quat(track.q_xyzw[on])).magnitude()
    assert np.degrees(dR.max()) < 1e-3  # the spline of 0.15 s knots was off by up to 2 deg here
    p_clean, steps = remove_position_steps(track.p)
    assert len(steps) >= 5 and np.linalg.norm(steps, axis=1).max() > 0.05  # MH_04 has them (13 cm)
    np.testing.assert_allclose(tr.p_IinG[i_tr], p_clean[on], atol=1e-6)
    acc2 = np.linalg.norm(np.diff(tr.p_IinG, 2, axis=0), axis=1) / (1 / 200.0) ** 2
    assert acc2.max() < 60.0, f"truth jumps: {acc2.max():.0f} m/s^2"


def test_real_imu_without_file_biases_gets_an_honest_prior(shared_data):
    """MH_03 (pose-only truth): gyro bias from the static pre-roll, wide accel-bias prior."""
    d = shared_data / "euroc"
    res = _real_sim(d, "MH_03_medium", "MH_03_medium.txt", 3.0)
    init = res.sensors[0].initial
    sd = np.sqrt(np.diag(init.covariance))
    # Same ADIS16448 in MH_04/05, whose files give bg ~ (-0.002, 0.021, 0.077) rad/s.
    bg_ref = read_pose_file(d / "MH_04_difficult.csv").bg[0]
    assert np.abs(init.bg - bg_ref).max() < 3e-3
    assert np.all(np.abs(init.bg - bg_ref) < 3 * sd[9:12])
    assert np.all(sd[12:15] >= 0.15)  # accel bias (~0.14 m/s^2 on this IMU) not known
