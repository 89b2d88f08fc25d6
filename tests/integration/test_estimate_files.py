"""Estimates leave zenvio as files the field's tools open (issue #19): `zenvio run --estimates
DIR` writes TUM files that evo judges exactly as zenvio does, `--estimates-cov` OpenVINS'
covariance files that `zenvio eval` turns into the same NEES, and the report says which
seed, frame mode, alignment and RPE segments it holds."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from zenvio.cli.main import main

SCENARIO = ["--scenario", "ar_table", "--agents", "2", "--duration", "6"]


def _zenvio(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zenvio.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("estimates")
    p = _zenvio("run", *SCENARIO, "--seed", "2", "--report", str(out / "report.json"),
                "--estimates", str(out / "est"), "--estimates-cov", "-q")
    assert p.returncode == 0, p.stderr
    return out


def _evo_ape(ref, est, relation, align=False, correct_scale=False) -> float:
    traj_ref = file_interface.read_tum_trajectory_file(str(ref))
    traj_est = file_interface.read_tum_trajectory_file(str(est))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=1e-3)
    if align:
        traj_est.align(traj_ref, correct_scale=correct_scale)
    ape = evo_metrics.APE(relation)
    ape.process_data((traj_ref, traj_est))
    return float(ape.get_statistic(evo_metrics.StatisticsType.rmse))


def test_evo_gives_zenvio_ate_on_the_tum_files(run_dir):
    report = json.loads((run_dir / "report.json").read_text())
    assert report["estimates"] == str(run_dir / "est")
    for row in report["agents"]:
        est = run_dir / "est" / f"agent_{row['id']}.tum"
        ref = run_dir / "est" / "truth" / f"agent_{row['id']}.tum"
        rows = [line.split() for line in est.read_text().splitlines() if not line.startswith("#")]
        assert len(rows) == row["n_poses"] and {len(r) for r in rows} == {8}  # evo refuses more columns
        pos = _evo_ape(ref, est, evo_metrics.PoseRelation.translation_part)
        rot = _evo_ape(ref, est, evo_metrics.PoseRelation.rotation_angle_deg)
        assert pos == pytest.approx(row["ate_pos_m"], abs=1e-6)
        assert rot == pytest.approx(row["ate_rot_deg"], abs=1e-5)


def test_sim3_alignment_and_time_offset_agree_with_evo(run_dir, tmp_path):
    est = run_dir / "est" / "agent_0.tum"
    ref = run_dir / "est" / "truth" / "agent_0.tum"
    data = np.loadtxt(est)
    data[:, 1:4] *= 1.7  # a monocular estimate's scale
    data[:, 0] += 1.0  # and a clock 1 s late
    shifted = tmp_path / "scaled_late.tum"
    np.savetxt(shifted, data, fmt="%.9f")
    unshifted = tmp_path / "scaled.tum"
    np.savetxt(unshifted, np.column_stack([data[:, 0] - 1.0, data[:, 1:]]), fmt="%.9f")
    want = _evo_ape(ref, unshifted, evo_metrics.PoseRelation.translation_part, align=True, correct_scale=True)
    out = tmp_path / "eval.json"
    assert main(["eval", str(shifted), str(ref), "--align", "sim3", "--t-offset", "-1.0", "--max-dt", "0.001",
                 "--report", str(out)]) == 0
    got = json.loads(out.read_text())["agents"][0]
    assert got["ate_pos_m"] == pytest.approx(want, abs=1e-6)
    assert got["align_scale"] == pytest.approx(1 / 1.7, rel=0.05)
    assert got["ate_pos_m"] < 0.5 * _evo_ape(ref, unshifted, evo_metrics.PoseRelation.translation_part)
    # without the offset the late clock pairs each pose with the truth 1 s earlier
    assert main(["eval", str(shifted), str(ref), "--align", "sim3", "--max-dt", "0.001",
                 "--report", str(tmp_path / "late.json")]) == 0
    assert json.loads((tmp_path / "late.json").read_text())["agents"][0]["ate_pos_m"] > 1.5 * got["ate_pos_m"]


def test_eval_reads_the_covariance_file_for_the_run_nees(run_dir, tmp_path):
    report = json.loads((run_dir / "report.json").read_text())
    for row in report["agents"]:
        cov = run_dir / "est" / f"agent_{row['id']}_cov.txt"
        assert len(cov.read_text().splitlines()[1].split()) == 20
        out = tmp_path / f"eval_{row['id']}.json"
        assert main(["eval", str(cov), str(run_dir / "est" / "truth" / f"agent_{row['id']}.tum"),
                     "--max-dt", "0.001", "--report", str(out)]) == 0
        got = json.loads(out.read_text())["agents"][0]
        assert got["nees_pos"] == pytest.approx(row["nees_pos"], rel=1e-5)
        assert got["nees_ori"] == pytest.approx(row["nees_ori"], rel=1e-5)
    assert main(["eval", str(run_dir / "est" / "agent_0.tum"), str(run_dir / "est" / "truth" / "agent_0.tum"),
                 "--report", str(tmp_path / "plain.json")]) == 0
    assert json.loads((tmp_path / "plain.json").read_text())["agents"][0]["nees_pos"] is None


def test_report_states_seed_frames_alignment_and_shared_rpe_segments(run_dir, tmp_path):
    report = json.loads((run_dir / "report.json").read_text())
    assert report["seeds"] == [2] and report["frames"] == "shared" and report["align"] == "none"
    segments = report["rpe_segments_m"]
    assert segments and "ov_eval" in report["rpe_convention"]
    for row in report["agents"]:  # every agent on the same segment lengths
        assert sorted(float(k) for k in row["rpe"]) == segments
    # a recording keeps its simulator seed
    rec = tmp_path / "seed5.mcap"
    assert _zenvio("sim", *SCENARIO, "--seed", "5", "--out", str(rec)).returncode == 0
    assert main(["run", "--input", str(rec), "--report", str(tmp_path / "r.json"), "-q"]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["seeds"] == [5]


def test_agent_writes_tum_into_a_folder_and_npz_as_before(tmp_path):
    rec = tmp_path / "rec.mcap"
    assert _zenvio("sim", *SCENARIO, "--out", str(rec)).returncode == 0
    for target in (tmp_path / "tum", tmp_path / "e.npz"):
        p = _zenvio("agent", "--input", str(rec), "--agent", "1", "--fast", "--linger", "0", "-q",
                    "--estimates", str(target), "--listen", "tcp/127.0.0.1:0")
        assert p.returncode == 0, p.stderr
    rows = np.loadtxt(tmp_path / "tum" / "agent_1.tum")
    npz = np.load(tmp_path / "e.npz")
    assert rows.shape == (len(npz["t"]), 8)
    np.testing.assert_allclose(rows[:, 0], npz["t"], atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:4], npz["p_IinG"], atol=1e-8)
