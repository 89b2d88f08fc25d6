"""Dataset folders end to end: `zenvio run / track / agent / fleet --dataset` on real EuRoC
images (tests/data: 6 frames; the 95-frame slice in ../shared when present)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conftest import SHARED_DATA
from zenvio.cli.run import dataset_seed_run
from zenvio.protocol.recording import read_sensors

REPO = Path(__file__).resolve().parents[2]
MICRO = REPO / "tests" / "data" / "euroc_micro_v1_01"
FULL = SHARED_DATA / "euroc_micro_v1_01"
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def zenvio(*argv, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zenvio.cli", *map(str, argv)], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def _stamps(folder: Path) -> list[int]:
    rows = (folder / "mav0" / "cam0" / "data.csv").read_text().splitlines()[1:]
    return [int(r.split(",")[0]) for r in rows if r.strip()]


@pytest.mark.timeout(300)
def test_run_on_a_dataset_reports_the_front_end(tmp_path):
    out = zenvio("run", "--dataset", MICRO, "--variant", "indp-slam", "--report", tmp_path / "r.json", "-q")
    assert out.returncode == 0, out.stderr[-2000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    (agent,) = rep["agents"]
    assert agent["frames"] == 6
    fe = agent["frontend"]
    assert fe["tracks_per_frame_mean"] >= 100 and fe["ms_per_frame_mean"] > 0
    assert agent["ate_pos_m"] is None  # the slice has no ground truth: nothing to judge, not a made-up number


@pytest.mark.timeout(300)
def test_track_writes_camera_frames_on_the_dataset_clock_and_overlays(tmp_path):
    rec, overlay = tmp_path / "tracks.mcap", tmp_path / "overlay"
    out = zenvio("track", MICRO, "--out", rec, "--overlay", overlay, "-q")
    assert out.returncode == 0, out.stderr[-2000:]
    (s,) = read_sensors(rec)
    stamps = _stamps(MICRO)
    assert s.t0_ns == stamps[0] and s.initial is None and s.frame_mode == "own"
    got = [s.t0_ns + int(round(f.t * 1e9)) for f in s.frames]
    assert got == stamps  # exactly the dataset's stamps
    assert all(len(f.track_ids) >= 100 for f in s.frames)
    assert sorted(p.name for p in overlay.glob("*.png")) == [f"{t}.png" for t in stamps]
    # the recording runs like any other (a static start needs more than 0.25 s: no pose yet)
    run = zenvio("run", "--input", rec, "--variant", "indp", "--report", tmp_path / "r.json", "-q")
    assert run.returncode == 0, run.stderr[-2000:]


def _still_with_ground_truth(tmp_path: Path, n_frames: int = 70) -> Path:
    """A 3.5 s dataset of a still camera (the test slice's 6 images in turn: the scene does
    not move) with the slice's IMU — still, but for its rotors' vibration, which the static
    initialization waits out until about 2.5 s — and a ground-truth file (at rest, tilted)."""
    d = tmp_path / "still_with_gt"
    shutil.copytree(MICRO, d)
    files = sorted((d / "mav0" / "cam0" / "data").glob("*.png"))
    t0 = _stamps(MICRO)[0]
    stamps = [t0 + k * 50_000_000 for k in range(n_frames)]
    (d / "mav0" / "cam0" / "data.csv").write_text(
        "#timestamp [ns],filename\n" + "".join(f"{t},{files[k % len(files)].name}\n" for k, t in enumerate(stamps)))
    gt = d / "mav0" / "state_groundtruth_estimate0"
    gt.mkdir()
    t = np.arange(t0 - 10**9, t0 + 6 * 10**9, 5 * 10**6, dtype=np.int64)
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
            "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
            "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"]
    rows += [f"{k},0.8,2.2,0.9,0.5,-0.5,0.5,-0.5,0,0,0,0,0,0,0,0,0" for k in t]
    (gt / "data.csv").write_text("\n".join(rows) + "\n")
    return d


@pytest.mark.timeout(300)
def test_a_bad_dataset_is_one_line_not_a_traceback(tmp_path):
    out = zenvio("run", "--dataset", tmp_path / "nothing-here", "--report", tmp_path / "r.json")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert "nothing-here" in out.stderr


@pytest.mark.timeout(400)
def test_agent_and_fleet_take_datasets(tmp_path):
    """One agent process, then a fleet of two (the same slice twice), each tracking its own images."""
    out = zenvio("agent", "--dataset", MICRO, "--agent", "0", "--fleet", f"ds{os.getpid()}", "--fast",
                 "--report", tmp_path / "agent.json", "--estimates", tmp_path / "agent.npz", "--linger", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    rep = json.loads((tmp_path / "agent.json").read_text())
    assert rep["frames"] == 6 and rep["frontend"]["tracks_per_frame_mean"] >= 100
    with np.load(tmp_path / "agent.npz") as z:
        assert int(z["t0_ns"]) == _stamps(MICRO)[0]
    still = _still_with_ground_truth(tmp_path)
    out = zenvio("fleet", "--dataset", MICRO, "--dataset", still, "--variant", "indp-slam", "--fast",
                 "--workdir", tmp_path / "fleet", "--report", tmp_path / "fleet.json", "-q", timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    rep = json.loads((tmp_path / "fleet.json").read_text())
    assert [a["id"] for a in rep["agents"]] == [0, 1]
    assert [a["frames"] for a in rep["agents"]] == [6, 70]
    assert all(a["frontend"]["tracks_per_frame_mean"] >= 100 for a in rep["agents"])
    # the still dataset initializes from the IMU at rest and is judged in its own frame
    assert rep["agents"][0]["ate_pos_m"] is None
    assert rep["agents"][1]["n_poses"] > 0 and rep["agents"][1]["ate_pos_m"] < 0.05


@pytest.mark.timeout(400)
def test_the_estimate_of_a_still_vehicle_stays_still(tmp_path, shared_data):
    """The 95-frame slice (4.7 s): the vehicle sits on the floor with its rotors running; the
    static initialization waits out their vibration (about 2.5 s), then the estimate holds."""
    out = zenvio("run", "--dataset", FULL, "--variant", "indp-slam", "--report", tmp_path / "r.json", "-q")
    assert out.returncode == 0, out.stderr[-2000:]
    (agent,) = json.loads((tmp_path / "r.json").read_text())["agents"]
    assert agent["frames"] == 95 and agent["frontend"]["tracks_per_frame_mean"] >= 100
    assert agent["n_poses"] >= 40 and agent["duration_s"] >= 2.0
    (run,) = dataset_seed_run("indp-slam", [FULL], quiet=True).runs
    e = run.estimates
    drift = np.linalg.norm(e.p_IinG - e.p_IinG[0], axis=1).max()
    turn = (Rotation.from_quat(e.q_ItoG) * Rotation.from_quat(e.q_ItoG[0]).inv()).magnitude().max()
    assert drift < 0.02 and np.degrees(turn) < 1.0, (drift, np.degrees(turn))
