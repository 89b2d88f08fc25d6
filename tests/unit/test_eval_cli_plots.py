"""`zenvio eval EST GT` end to end, and the PNG plots."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.cli.main import main
from zenvio.eval import metrics
from zenvio.eval.cli import trajectories_from_tum
from zenvio.eval.plots import plot_errors, plot_monte_carlo, plot_nees, plot_trajectories
from zenvio.eval.tum import read_tum, write_tum
from zenvio.sensors import PoseEstimates
from zenvio.sim.types import AgentTruth


@pytest.fixture(scope="module")
def tum_pair(shared_data, tmp_path_factory):
    gt = shared_data / "trajectories" / "udel_gore.txt"
    t, p, q = read_tum(gt)
    rng = np.random.default_rng(4)
    sel = np.arange(0, len(t), 3)
    yaw = Rotation.from_euler("z", 30, degrees=True)
    pe = yaw.apply(p[sel]) + [1.0, 2.0, 0.0] + rng.normal(0, 0.02, (len(sel), 3))
    qe = (yaw * Rotation.from_quat(q[sel])).as_quat()
    est = tmp_path_factory.mktemp("tum") / "est.txt"
    write_tum(est, t[sel] + 0.003, pe, qe)  # a clock offset within --max-dt
    return est, gt


@pytest.mark.parametrize("align", ["none", "4dof"])
def test_zenvio_eval_prints_ate_and_writes_json(tum_pair, tmp_path, capsys, align):
    est, gt = tum_pair
    report = tmp_path / "r.json"
    rc = main(["eval", str(est), str(gt), "--align", align, "--report", str(report)])
    assert rc == 0
    out = capsys.readouterr().out
    e, g = trajectories_from_tum(est, gt)
    expected = metrics.ate(e, g, align=align, max_dt=0.01)
    assert f"ATE  {expected['ate_pos_m']:.4f} m" in out
    assert "NEES" not in out  # TUM files carry no covariance
    rep = json.loads(report.read_text())
    agent = rep["agents"][0]
    assert agent["ate_pos_m"] == pytest.approx(expected["ate_pos_m"], abs=1e-12)
    assert rep["average"]["ate_pos_m"] == pytest.approx(expected["ate_pos_m"], abs=1e-12)
    assert agent["nees_pos"] is None and agent["path_length_m"] > 10
    assert agent["rpe"] and all(v["n"] > 0 for v in agent["rpe"].values())
    if align == "4dof":
        assert expected["ate_pos_m"] < 0.05  # the yaw + shift is removed
    else:
        assert expected["ate_pos_m"] > 1.0


def test_zenvio_eval_reports_bad_file_without_traceback(tum_pair, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0\n")
    rc = main(["eval", str(bad), str(tum_pair[1])])
    err = capsys.readouterr().err
    assert rc == 2 and f"{bad}:2:" in err and "Traceback" not in err


def _agent(i, rng, n=300):
    t = np.linspace(0, 30, n)
    a = t / 30 * 2 * np.pi
    p = np.column_stack([(3 + i) * np.cos(a) + i, (2 + i) * np.sin(a), 0.2 * np.sin(2 * a)])
    q = Rotation.from_euler("z", a[:, None]).as_quat()
    z = np.zeros((n, 3))
    truth = AgentTruth(i, t, q, p, z, z.copy(), z.copy(), np.eye(4))
    drift = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    cov = np.zeros((n, 6, 6))
    cov[:, :3, :3] = 1e-4 * np.eye(3)
    cov[:, 3:, 3:] = (np.arange(1, n + 1) * 1e-4)[:, None, None] * np.eye(3)
    return PoseEstimates(t, q, p + drift, cov), truth


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(0)
    ests, truths = zip(*[_agent(i, rng) for i in range(3)])
    outs = [plot_trajectories(tmp_path / "traj.png", ests, truths, title="test"),
            plot_errors(tmp_path / "err.png", ests, truths),
            plot_nees(tmp_path / "nees.png", ests, truths),
            plot_monte_carlo(tmp_path / "mc.png", {t.agent_id: [(e, t), (e, t)] for e, t in zip(ests, truths)})]
    for f in outs:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 20_000
