"""The examples run from a checkout as a user would start them, and print sane tables."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def run_example(name: str, *args: str, timeout: float) -> list[str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.splitlines()


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_ar_session_example_runs_three_agent_processes_and_reports_each():
    lines = run_example("ar_session.py", "--duration", "10", "--variants", "dc-full-history", timeout=140)
    rows = [ln.split() for ln in lines if ln.startswith("dc-full-history")]
    assert [r[1] for r in rows] == ["0", "1", "2", "mean"]
    for r in rows[:3]:
        ate, uplink = float(r[3]), float(r[6])
        assert math.isfinite(ate) and ate < 0.5  # a 10 s handheld walk: centimetres, not metres
        assert 0 < uplink <= 100.0  # kB/s per agent, the protocol's budget


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_building_hub_example_processes_every_frame_and_the_hub_stores_windows():
    lines = run_example("building_hub.py", "--duration", "30", timeout=140)
    rows = [ln.split() for ln in lines if ln[:5].strip().isdigit()]
    assert [r[0] for r in rows] == ["0", "1", "2"]
    assert all(r[-1] == "301" for r in rows)  # 30 s at 10 Hz + the first frame, none lost
    hub = [ln for ln in lines if ln.startswith("hub:")]
    assert hub and int(hub[0].split()[1]) >= 3 * 29  # ~1 s windows from each agent


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_consolidation_example_exact_cm_equals_bls_and_picks_a_grid():
    lines = run_example("consolidation.py", "--duration", "120", "--memory-budget", "200MB", timeout=230)
    rows = {(r[1], r[2]): r for r in (ln.split() for ln in lines) if len(r) == 7 and r[1] in ("cm", "bls")}
    assert ("cm", "exact") in rows and ("bls", "exact") in rows
    assert float(rows[("bls", "exact")][4]) < 0.01  # cm: Theorem 1, BLS and exact CM are one optimum
    assert float(rows[("cm", "4.0")][4]) > 0.0  # sparsified: a different, cheaper optimum
    assert any("-> grid" in ln and "fits" in ln for ln in lines)
