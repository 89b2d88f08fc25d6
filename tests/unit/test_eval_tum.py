"""TUM reading/writing: round trip, extra columns, and clear errors for bad files."""
from __future__ import annotations

import numpy as np
import pytest

from zenvio.eval.tum import read_euroc_csv, read_trajectory, read_tum, write_openvins, write_tum


def test_round_trip_keeps_nanosecond_times(tmp_path):
    rng = np.random.default_rng(0)
    t = 1403637132.88832 + np.cumsum(rng.uniform(0.004, 0.006, 50))
    p = rng.normal(0, 5, (50, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    write_tum(tmp_path / "a.txt", t, p, q)
    t2, p2, q2 = read_tum(tmp_path / "a.txt")
    np.testing.assert_allclose(t2, t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(p2, p, atol=1e-9)
    np.testing.assert_allclose(q2, q, atol=1e-9)


def test_extra_columns_are_ignored(shared_data):
    t, p, q = read_tum(shared_data / "trajectories" / "udel_gore.txt")  # 14 columns
    assert p.shape == (len(t), 3) and q.shape == (len(t), 4)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(q[0], [0.8068135119, 0.0049998380, -0.0068285521, 0.5907455709], atol=1e-6)


GOOD = "# timestamp tx ty tz qx qy qz qw\n0.0 0 0 0 0 0 0 1\n\n0.1 1 0 0 0 0 0 1\n"


@pytest.mark.parametrize("bad_line, what", [
    ("0.2 1 2 3 0 0 0", "expected 8 columns"),
    ("0.2 1 2 x 0 0 0 1", "non-numeric"),
    ("0.2 1 2 nan 0 0 0 1", "non-finite"),
    ("0.2 1 2 3 0 0 0 2", "norm"),
    ("0.05 1 2 3 0 0 0 1", "not after line 4"),
    ("0.1 1 2 3 0 0 0 1", "strictly increasing"),
])
def test_malformed_or_unsorted_rows_name_file_and_line(tmp_path, bad_line, what):
    f = tmp_path / "traj.txt"
    f.write_text(GOOD + bad_line + "\n0.3 1 0 0 0 0 0 1\n")
    with pytest.raises(ValueError) as exc:
        read_tum(f)
    msg = str(exc.value)
    assert f"{f}:5:" in msg and what in msg


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_tum(tmp_path / "nope.txt")
    (tmp_path / "e.txt").write_text("# only a header\n")
    with pytest.raises(ValueError, match="no poses"):
        read_tum(tmp_path / "e.txt")


def test_euroc_csv_ground_truth_reorders_quaternion(shared_data, tmp_path):
    f = shared_data / "euroc" / "MH_04_difficult.csv"
    t, p, q = read_trajectory(f)
    assert t[0] == pytest.approx(1403638128.940097024, abs=1e-6)
    np.testing.assert_allclose(p[0], [4.677066, -1.749440, 0.568567])
    np.testing.assert_allclose(q[0], np.array([-0.761130, -0.355916, -0.485843, 0.240749]) /
                               np.linalg.norm([0.240749, -0.761130, -0.355916, -0.485843]))
    bad = tmp_path / "gt.csv"
    bad.write_text("#timestamp,px,py,pz,qw,qx,qy,qz\n1000,0,0,0,1,0,0,0\n1.5e3,0,0,0,1,0,0,0\n")
    with pytest.raises(ValueError, match=f"{bad}:3: non-numeric"):
        read_euroc_csv(bad)


def test_openvins_covariance_file_gives_ov_eval_nees(tmp_path):
    """A 20-column file (ov_eval's Loader::load_data layout) gives the NEES ov_eval defines:
    e = -Log(R_GtoI_true R_GtoI_est^T) in the body frame against the file's orientation
    block, e = p_true - p_est against its position block."""
    from scipy.spatial.transform import Rotation

    from zenvio.eval import metrics
    from zenvio.eval.cli import trajectories_from_tum
    from zenvio.trajectory_files import read_openvins

    rng = np.random.default_rng(7)
    n = 40
    t = np.arange(n) * 0.1
    R_true = Rotation.from_rotvec(rng.normal(0, 1.0, (n, 3)))
    p_true = rng.normal(0, 2.0, (n, 3))
    R_est = R_true * Rotation.from_rotvec(rng.normal(0, 0.02, (n, 3)))  # body-frame errors
    p_est = p_true + rng.normal(0, 0.05, (n, 3))
    A = rng.normal(0, 1.0, (n, 3, 3))
    P_ori = 1e-4 * (A @ np.swapaxes(A, 1, 2) + np.eye(3))
    B = rng.normal(0, 1.0, (n, 3, 3))
    P_pos = 1e-3 * (B @ np.swapaxes(B, 1, 2) + np.eye(3))
    iu = np.triu_indices(3)
    est = tmp_path / "ov.txt"
    with est.open("w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11 Pt12 Pt13 Pt22 Pt23 Pt33\n")
        for k in range(n):
            vals = [t[k], *p_est[k], *R_est[k].as_quat(), *P_ori[k][iu], *P_pos[k][iu]]
            fh.write(" ".join(f"{v:.15g}" for v in vals) + "\n")
    gt = tmp_path / "gt.tum"
    write_tum(gt, t, p_true, R_true.as_quat())

    R_GtoI_true = R_true.inv().as_matrix()
    R_GtoI_est = R_est.inv().as_matrix()
    want_ori = np.mean([(-Rotation.from_matrix(R_GtoI_true[k] @ R_GtoI_est[k].T).as_rotvec())
                        @ np.linalg.solve(P_ori[k], -Rotation.from_matrix(R_GtoI_true[k] @ R_GtoI_est[k].T).as_rotvec())
                        for k in range(n)])
    want_pos = np.mean([(p_true[k] - p_est[k]) @ np.linalg.solve(P_pos[k], p_true[k] - p_est[k]) for k in range(n)])
    e, g = trajectories_from_tum(est, gt)
    got = metrics.nees(e, g)
    assert got["nees_ori"] == pytest.approx(want_ori, rel=1e-6)
    assert got["nees_pos"] == pytest.approx(want_pos, rel=1e-6)
    # the writer is the reader's inverse
    _, _, q, cov = read_openvins(est)
    write_openvins(tmp_path / "back.txt", t, p_est, q, cov)
    np.testing.assert_allclose(read_openvins(tmp_path / "back.txt")[3], cov, rtol=1e-6, atol=1e-11)  # q at 9 decimals


def test_openvins_file_errors_name_the_line(tmp_path):
    from zenvio.trajectory_files import read_openvins

    mixed = tmp_path / "mixed.txt"
    mixed.write_text("0 0 0 0 0 0 0 1 " + " ".join(["1", "0", "0", "1", "0", "1"] * 2) + "\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"mixed.txt:2: 8 columns after rows of 20"):
        read_openvins(mixed)
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 0 0 0 0 1 " + " ".join(["1", "0", "0", "-1", "0", "1", "1", "0", "0", "1", "0", "1"]) + "\n")
    with pytest.raises(ValueError, match=r"bad.txt:1: the orientation covariance is not positive semi-definite"):
        read_openvins(bad)
