"""`zenvio fleet --hub`: the hub process runs beside the agents, stores every window they
publish (counted against what each agent says it sent), merges, and the agents' reports
carry the hub's MergeResult."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import read_truth, write_recording

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(90)
def test_fleet_with_hub_stores_every_window_and_reports_the_merge(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "zenvio.cli.fleet", "--report", str(tmp_path / "report.json"), "--workdir",
           str(tmp_path / "work"), "--fleet", f"fh{os.getpid()}", "-q", "--synthetic-agents", "2",
           "--synthetic", "6", "--speed", "2", "--window-s", "0.5", "--hub", "--hub-consolidation", "0.5"]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, timeout=80)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    assert b"windows stored" in out.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    hub = report["hub"]
    assert hub["exit_code"] == 0 and hub["rejected_total"] == 0
    for row in report["agents"]:
        aid = str(row["id"])
        sent = row["bandwidth"]["by_type"]["HistoryWindow"]["sent_msgs"]
        assert sent >= 10 and hub["windows_stored"][aid] == sent, (aid, sent, hub["windows_stored"])
        # the agent's own report carries the hub's latest merge (synthetic sources share
        # no features: agent 0 is the root, agent 1 stays unmerged)
        agent_report = json.loads((tmp_path / "work" / f"agent_{aid}.json").read_text())
        assert agent_report["merge"] is not None and agent_report["merge"]["root"] == "0"
        assert agent_report["merge"]["merged"] == (aid == "0")
        assert row["merge"]["root"] == "0"
    assert hub["merges"] >= 1 and hub["merge"]["transforms"].keys() == {"0"}
    root_row = next(r for r in report["agents"] if str(r["id"]) == "0")
    assert root_row["merge"]["merged"] and root_row["merge"]["p_AinRoot"] == [0.0, 0.0, 0.0]


@pytest.mark.timeout(120)
def test_fleet_with_hub_on_simulated_agents_in_own_frames_merges_them(tmp_path):
    """Real estimators (indp-slam) on the AR-table simulation, each agent in its own
    frame: the hub's Initialization-level merge finds the transform between the frames,
    and the fleet report puts each agent's final pose in the root's frame (scored here
    against the simulation's truth)."""

    rec = tmp_path / "ar.mcap"
    cfg = load_scenario("ar_table", duration_s=10.0, frames="own", agents__count=2, camera__max_features=150)
    write_recording(rec, simulate(cfg, 2))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "zenvio.cli.fleet", "--input", str(rec), "--variant", "indp-slam", "--fast", "--hub",
           "--hub-consolidation", "0.5",
           "--report", str(tmp_path / "report.json"), "--workdir", str(tmp_path / "work"), "--fleet",
           f"fr{os.getpid()}", "-q"]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, timeout=110)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    merge = report["hub"]["merge"]
    assert merge["root"] == "0" and set(merge["transforms"]) == {"0", "1"}, merge["pairs"]
    truths, _ = read_truth(rec)
    T = {str(t.agent_id): t for t in truths}
    T_1to0 = np.linalg.inv(T["0"].T_ownToWorld) @ T["1"].T_ownToWorld
    tr = merge["transforms"]["1"]
    rot_err = Rotation.from_matrix(Rotation.from_quat(tr["q_AtoRoot"]).as_matrix() @ T_1to0[:3, :3].T).magnitude()
    pos_err = np.linalg.norm(np.asarray(tr["p_AinRoot"]) - T_1to0[:3, 3])
    assert np.degrees(rot_err) < 1.0 and pos_err < 0.15, (np.degrees(rot_err), pos_err)
    # reported uncertainty is not overconfident by much (first-order, initialization level)
    assert pos_err < 4 * np.sqrt(max(tr["covariance_diag"][3:])), (pos_err, tr["covariance_diag"])
    for row in report["agents"]:
        aid = str(row["id"])
        truth = T[aid]
        p_true = (np.linalg.inv(T["0"].T_ownToWorld) @ truth.T_ownToWorld @ np.r_[truth.p_IinG[-1], 1.0])[:3]
        assert np.linalg.norm(np.asarray(row["merge"]["final_p_IinRoot"]) - p_true) < 0.3
        # the agent itself received the hub's MergeResult: its pose in the common frame
        own = json.loads((tmp_path / "work" / f"agent_{aid}.json").read_text())["merge"]
        assert own is not None and own["merged"] and own["root"] == "0", own
        assert np.linalg.norm(np.asarray(own["p_IinRoot"]) - p_true) < 0.3
    # the hub's product: a CM-refined merged map, written as files, judged with no fitting
    # against the truth (and beside the agents' own estimates moved by its transforms)
    assert report["hub"]["merge"]["level"] == "cm", report["hub"]["merge"].get("refine")
    mdir = Path(report["hub"]["data_dir"]) / "merged_map"
    doc = json.loads((mdir / "merge.json").read_text())
    assert doc["components"][0]["agents"] == ["0", "1"] and (mdir / "agent_1.tum").is_file()
    mm = report["average"]["merged_map"]
    assert mm["agents"] == 2 and mm["map_ate_pos_m"] < 0.1, mm
    # each agent's last pose placed on the merged map through its session anchor (the agents
    # of a 10 s run stop before the final, refined merge reaches them: the fleet applies it)
    for row in report["agents"]:
        aid = str(row["id"])
        truth = T[aid]
        p_true = (np.linalg.inv(T["0"].T_ownToWorld) @ truth.T_ownToWorld @ np.r_[truth.p_IinG[-1], 1.0])[:3]
        assert np.linalg.norm(np.asarray(row["merge"]["final_p_IinSession"]) - p_true) < 0.3, row["merge"]
