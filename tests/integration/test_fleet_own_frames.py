"""Cooperative fusion over Zenoh with every device in its own frame (frames = "own").

ar_table, seed 0, 10 s, 150 tracked features, `zenvio fleet --variant dc-full-window` on an
own-frame recording: each agent process must take the frame mode from the recording,
estimate the 4-dof transform to both peers (agent/fusion/peer_frames.py) before fusing
them, and stay consistent; a shared-frame fusion of own-frame data would mix frames and
blow up the NEES.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(240)
def test_own_frame_fleet_aligns_every_peer_then_fuses_consistently(tmp_path):
    rec = tmp_path / "own.mcap"
    cfg = load_scenario("ar_table", duration_s=10.0, camera__max_features=150, frames="own")
    write_recording(rec, simulate(cfg, 0))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "zenvio.cli.fleet", "--input", str(rec), "--variant", "dc-full-window", "--fast",
           "--report", str(tmp_path / "r.json"), "--workdir", str(tmp_path / "w"), "--fleet", f"own{os.getpid()}",
           "-q"]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, timeout=200)
    assert out.returncode == 0, out.stderr.decode()[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    rows = rep["agents"]
    assert sorted(int(r["id"]) for r in rows) == [0, 1, 2]
    for r in rows:
        c = r["counters"]
        peers = sorted({0, 1, 2} - {int(r["id"])})
        aligned = {p: c.get(f"aligned_peer{p}_at_s") for p in peers}
        assert all(v is not None for v in aligned.values()), (r["id"], aligned)
        assert all(v < 8.0 for v in aligned.values()), (r["id"], aligned)   # early in the 10 s run
        assert c["common_features"] > 0 and c["ci_updates"] > 0, (r["id"], c)
    avg = rep["average"]
    print(f"own frames over Zenoh: ATE {avg['ate_pos_m']:.4f} m, NEES {avg['nees_pos']:.2f} / {avg['nees_ori']:.2f}")
    assert avg["nees_pos"] <= 3.0 and avg["nees_ori"] <= 3.0
