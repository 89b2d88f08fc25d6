"""What a person sees from real processes: the agent's status lines, -q after the
subcommand, one-line errors (busy Zenoh port, malformed zenoh config, a file that is not
MCAP) and a fleet with a relative --workdir."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, OMP_NUM_THREADS="1")


def zenvio(*argv, cwd=REPO, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zenvio.cli", *map(str, argv)], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(out: subprocess.CompletedProcess, command: str) -> str:
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"zenvio {command}: error: "), out.stderr
    return lines[0]


@pytest.mark.timeout(60)
def test_agent_status_lines_off_a_terminal_and_quiet_after_the_subcommand(tmp_path):
    fleet = f"cs{os.getpid()}"
    out = zenvio("agent", "--synthetic", "1.5", "--fleet", fleet, "--linger", "0", "--report", tmp_path / "a.json")
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("agent 0 [")]
    assert "\r" not in out.stderr and 1 <= len(lines) <= 6, out.stderr
    assert "15/15" in lines[-1] and "x real time" in lines[-1] and "peers" in lines[-1] and "uplink" in lines[-1]
    quiet = zenvio("agent", "--synthetic", "0.5", "--fleet", fleet, "--linger", "0", "--fast", "-q")
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr


@pytest.mark.timeout(60)
def test_a_busy_listen_port_is_one_line(tmp_path):
    port = free_tcp_port()
    with zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(port)]))):
        out = zenvio("agent", "--synthetic", "1", "--listen", loopback_endpoint(port))
    assert out.returncode == 1
    line = one_line_error(out, "agent")
    assert "zenoh" in line and str(port) in line and ".rs:" not in line


@pytest.mark.timeout(60)
def test_a_malformed_zenoh_config_and_a_file_that_is_not_mcap_are_one_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ }\n')
    out = zenvio("agent", "--synthetic", "1", "--zenoh-config", bad)
    assert out.returncode == 2
    assert str(bad) in one_line_error(out, "agent")
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap file\n")
    out = zenvio("replay", junk, "--wait", "0")
    assert out.returncode == 2
    assert "junk.mcap" in one_line_error(out, "replay")


@pytest.mark.timeout(90)
def test_fleet_with_a_relative_workdir(tmp_path):
    out = zenvio("fleet", "--synthetic-agents", "2", "--synthetic", "1", "--fast", "--workdir", "rel/work",
                 "--report", "rel/report.json", "--fleet", f"cr{os.getpid()}", "-q", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads((tmp_path / "rel" / "report.json").read_text())
    assert report["fleet"]["exit_codes"] == {"0": 0, "1": 0}
    assert Path(report["fleet"]["workdir"]) == (tmp_path / "rel" / "work").resolve()
    assert (tmp_path / "rel" / "work" / "agent_1.json").is_file()
    assert "ATE nan" not in out.stdout
