"""Scenario loading and input validation: errors name the file, line or key."""
from __future__ import annotations

import argparse

import numpy as np
import pytest

from zenvio.sim.cli import add_source_args, config_from_args
from zenvio.sim.imu import read_euroc_imu
from zenvio.sim.scenario import BUILTIN_SCENARIOS, config_from_dict, load_scenario
from zenvio.sim.trajectory import read_pose_file


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_builtin_scenarios_load_with_paper_defaults(name):
    cfg = load_scenario(name)
    assert cfg.name == name and cfg.frames == "shared"
    assert cfg.imu.rate_hz == 400.0 and cfg.camera.fps == 10.0 and cfg.camera.pixel_sigma == 1.0
    assert cfg.imu.gyro_white == 1.6968e-04 and cfg.imu.accel_walk == 3.0e-3  # Table I
    # Table I: ~25 features (AR) and ~50 (ETH-like); ar_session models a KLT frontend
    # tracking 150 corners so that devices share enough of them to verify matches.
    expected = {"ar_table": 25, "ar_session": 150}.get(name, 50)
    assert cfg.camera.max_features == expected


def test_overrides_nested_and_flat():
    cfg = load_scenario("ar_table", duration_s=5, camera__fps=20.0, imu={"noise": False})
    assert (cfg.duration_s, cfg.camera.fps, cfg.imu.noise, cfg.imu.rate_hz) == (5.0, 20.0, False, 400.0)


@pytest.mark.parametrize("text, match", [
    ("[camera]\nfps = 0\n", r"bad.toml: camera.fps: expected > 0"),
    ("[camera]\nfpz = 10\n", r"bad.toml: camera.fpz: unknown key"),
    ("colour = 1\n", r"bad.toml: colour: unknown key"),
    ("[imu]\nrate_hz = \"fast\"\n", r"bad.toml: imu.rate_hz: expected a number"),
    ("frames = \"mine\"\n", r"bad.toml: frames: expected"),
    ("[camera]\nfps = 30\n", r"bad.toml: camera.fps: expected a divisor of imu.rate_hz"),
    ("[agents]\ncount = 2\nstart_times_s = [0.0]\n", r"bad.toml: agents.start_times_s"),
    ("[trajectory]\nkind = \"file\"\n", r"bad.toml: trajectory.files: expected one file per agent"),
    ("[world\n", r"bad.toml: invalid TOML"),
])
def test_bad_scenario_files_name_the_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_scenario(str(path))


def test_unknown_scenario_name():
    with pytest.raises(FileNotFoundError, match="not a built-in"):
        load_scenario("no_such_scenario")


def _write(tmp_path, name, lines):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def _tum_lines(n=20):
    return ["# t x y z qx qy qz qw"] + [f"{100 + 0.1 * i:.3f} {i * 0.01} 0 1 0 0 0 1 9 9" for i in range(n)]


def test_tum_reader_ignores_extra_columns_and_is_exact(tmp_path):
    tr = read_pose_file(_write(tmp_path, "ok.txt", _tum_lines()))
    assert tr.t_ns[0] == 100_000_000_000 and tr.t_ns[1] == 100_100_000_000
    np.testing.assert_array_equal(tr.q_xyzw[0], [0, 0, 0, 1])
    assert tr.v is None


def test_euroc_reader_reorders_quaternion(tmp_path):
    rows = ["#timestamp, px, py, pz, qw, qx, qy, qz, vx, vy, vz, bwx, bwy, bwz, bax, bay, baz"]
    rows += [f"{1403638128940097024 + 5000000 * i},{i * 0.01},0,0,0.5,0.5,0.5,0.5,1,2,3,4,5,6,7,8,9"
             for i in range(20)]
    tr = read_pose_file(_write(tmp_path, "gt.csv", rows))
    assert tr.t_ns[1] - tr.t_ns[0] == 5_000_000
    np.testing.assert_array_equal(tr.v[0], [1, 2, 3])
    np.testing.assert_array_equal(tr.ba[0], [7, 8, 9])
    np.testing.assert_allclose(tr.q_xyzw[0], [0.5, 0.5, 0.5, 0.5])


def test_malformed_and_unsorted_trajectory_files_name_the_line(tmp_path):
    lines = _tum_lines()
    bad = lines[:5] + ["100.5 1 2 3"] + lines[6:]
    with pytest.raises(ValueError, match=r"short.txt:6: expected at least 8 columns"):
        read_pose_file(_write(tmp_path, "short.txt", bad))
    bad = lines[:5] + ["100.5 1 2 x 0 0 0 1"] + lines[6:]
    with pytest.raises(ValueError, match=r"nan.txt:6: not a number"):
        read_pose_file(_write(tmp_path, "nan.txt", bad))
    unsorted = lines[:8] + [lines[3]] + lines[8:]
    with pytest.raises(ValueError, match=r"unsorted.txt:9: timestamps not strictly increasing"):
        read_pose_file(_write(tmp_path, "unsorted.txt", unsorted))
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_pose_file(tmp_path / "missing.txt")


def test_unsorted_imu_file_names_the_line(tmp_path):
    rows = ["#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z"]
    rows += [f"{1000 + 5 * i},0,0,0,0,0,9.81" for i in range(20)]
    rows[7], rows[8] = rows[8], rows[7]
    with pytest.raises(ValueError, match=r"imu0.csv:9: timestamps not strictly increasing"):
        read_euroc_imu(_write(tmp_path, "imu0.csv", rows))


def test_cli_source_flags_map_to_config(tmp_path):
    ap = argparse.ArgumentParser()
    add_source_args(ap)
    tum = tmp_path / "a.txt"
    tum.write_text("\n".join(_tum_lines(40)) + "\n")
    args = ap.parse_args(["--trajectory", str(tum), "--trajectory", str(tum), "--duration", "7",
                          "--frames", "own", "--seed", "4"])
    cfg = config_from_args(args)
    assert cfg.name == "room" and cfg.agents.count == 2 and cfg.trajectory.kind == "file"
    assert cfg.trajectory.files == [str(tum)] * 2 and cfg.duration_s == 7.0 and cfg.frames == "own"
    args = ap.parse_args(["--scenario", "building", "--agents", "4"])
    cfg = config_from_args(args)
    assert cfg.world.kind == "building" and cfg.agents.count == 4
    with pytest.raises(ValueError, match="--agents 3 does not match"):
        config_from_args(ap.parse_args(["--trajectory", str(tum), "--agents", "3"]))
    # A config survives the JSON-able dict form stored in recordings.
    again = config_from_dict(cfg.to_dict())
    assert again == cfg
