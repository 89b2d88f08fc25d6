"""deploy/: the systemd units of a multi-host site (TLS router, hub, agents) cannot rot
silently. Every ``zenvio`` command line in the units and in deploy/README.md's code blocks
parses with today's CLI (flags, choices, required arguments), every file they name ships
in deploy/, the Zenoh configs load; and the units' own command lines, rebased into a
temporary root with certificates from deploy/make-certs.sh, run a router with mutual TLS,
the hub and an agent as TLS clients on this machine: the hub stores every window."""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from tests.integration.procs import stop_process_groups, wait_for
from zenvio.cli.main import build_parser
from zenvio.hub.service.store import HistoryStore
from zenvio.protocol.zenoh_config import free_tcp_port

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
ZENVIO_BIN = "/opt/zenvio/.venv/bin/zenvio"


def exec_lines(unit: Path) -> dict[str, list[str]]:
    """{ExecStart / ExecStartPre: argv} of a unit (continuation lines joined, %i = 0)."""
    text = re.sub(r"\\\n\s*", " ", unit.read_text())
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(ExecStart(?:Pre)?)=(.*)$", line.strip())
        if m:
            out[m.group(1)] = shlex.split(m.group(2).replace("%i", "0").replace("%%", "%"))
    return out


def readme_commands() -> list[list[str]]:
    """The ``zenvio ...`` lines of deploy/README.md's fenced code blocks."""
    text = (DEPLOY / "README.md").read_text()
    cmds = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            if line.strip().startswith("zenvio "):
                cmds.append(shlex.split(line.strip()))
    return cmds


def test_every_zenvio_command_in_deploy_parses_and_names_shipped_files():
    parser = build_parser()
    units = {u.name: exec_lines(u) for u in UNITS}
    assert {"zenvio-router.service", "zenvio-router-python.service", "zenvio-hub.service",
            "zenvio-agent@.service"} <= set(units)
    cmds = [(f"{name} {k}", argv) for name, ex in units.items() for k, argv in ex.items()]
    cmds += [("deploy/README.md", argv) for argv in readme_commands()]
    zenvio_cmds = [(where, argv) for where, argv in cmds if Path(argv[0]).name == "zenvio"]
    assert len(zenvio_cmds) >= 8, zenvio_cmds
    seen = set()
    for where, argv in zenvio_cmds:
        try:
            args = parser.parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"{where}: `{shlex.join(argv)}` does not parse with today's zenvio CLI")
        seen.add(args.command)
        assert getattr(args, "func", None), (where, argv)
    assert {"hub", "agent", "record"} <= seen
    # every config the units and the README name is one deploy/zenoh/ ships
    named = {Path(a).name for _, argv in cmds for a in argv if a.endswith(".json5")}
    assert named and all((DEPLOY / "zenoh" / n).is_file() for n in named), named
    assert {"router-tls.json5", "client-tls.json5"} <= named
    assert units["zenvio-router.service"]["ExecStart"][-2:] == ["-c", "/etc/zenvio/zenoh/router-tls.json5"]


def unit_settings(unit: Path) -> dict[str, dict[str, str]]:
    """{section: {key: value}} of a unit file (comments and continuation lines skipped)."""
    out: dict[str, dict[str, str]] = {}
    section = None
    for line in re.sub(r"\\\n\s*", " ", unit.read_text()).splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
        elif "=" in line and section is not None:
            k, v = line.split("=", 1)
            section[k.strip()] = v.strip()
    return out


def test_the_agent_unit_restarts_after_a_clean_idle_exit():
    # --idle-timeout ends the agent with exit code 0 when the sensor stream stops: only
    # Restart=always brings it back, and a start limit must not stop that for good.
    unit = unit_settings(DEPLOY / "systemd" / "zenvio-agent@.service")
    assert "--idle-timeout" in exec_lines(DEPLOY / "systemd" / "zenvio-agent@.service")["ExecStart"]
    assert unit["Service"]["Restart"] == "always"
    assert float(unit["Service"]["RestartSec"].rstrip("s")) >= 1
    limit = unit["Unit"].get("StartLimitIntervalSec", unit["Service"].get("StartLimitIntervalSec"))
    burst = unit["Unit"].get("StartLimitBurst", unit["Service"].get("StartLimitBurst"))
    assert limit == "0" or (burst is not None and int(burst) * float(unit["Service"]["RestartSec"]) > float(limit))


def test_the_zenoh_configs_load():
    for path in sorted((DEPLOY / "zenoh").glob("*.json5")):
        zenoh.Config.from_file(str(path))  # raises on a key zenoh does not know


def rebase(argv: list[str], root: Path) -> list[str]:
    """A unit's command line with its paths under ``root`` and zenvio from this checkout."""
    out = [sys.executable, "-m", "zenvio.cli"] if argv[0] == ZENVIO_BIN else [argv[0]]
    return out + [a.replace("/etc/zenvio/", f"{root}/etc/").replace("/var/lib/zenvio/", f"{root}/var/")
                  for a in argv[1:]]


@pytest.mark.timeout(120)
def test_the_units_run_a_tls_site_router_hub_and_agent(tmp_path):
    port = free_tcp_port()
    etc = tmp_path / "etc"
    (etc / "zenoh").mkdir(parents=True)
    subprocess.run(["bash", str(DEPLOY / "make-certs.sh"), str(etc / "tls"), "localhost"], check=True,
                   capture_output=True, timeout=60)
    router_cfg = (DEPLOY / "zenoh" / "router-tls.json5").read_text().replace("tls/0.0.0.0:7448", f"tls/127.0.0.1:{port}")
    client_cfg = (DEPLOY / "zenoh" / "client-tls.json5").read_text().replace("router.example.org:7448",
                                                                              f"localhost:{port}")
    assert f"127.0.0.1:{port}" in router_cfg and f"localhost:{port}" in client_cfg
    for name, text in (("router-tls.json5", router_cfg), ("client-tls.json5", client_cfg)):
        (etc / "zenoh" / name).write_text(text.replace("/etc/zenvio/tls/", f"{etc}/tls/"))
    for d in ("router", "hub", "agent-0"):
        (tmp_path / "var" / d).mkdir(parents=True)
    router = rebase(exec_lines(DEPLOY / "systemd" / "zenvio-router-python.service")["ExecStart"], tmp_path)
    hub = rebase(exec_lines(DEPLOY / "systemd" / "zenvio-hub.service")["ExecStart"], tmp_path)
    agent = rebase(exec_lines(DEPLOY / "systemd" / "zenvio-agent@.service")["ExecStart"], tmp_path)
    # the device's sensor driver is not here: the agent runs its synthetic source instead
    agent[agent.index("--sensors-from-zenoh")] = "--synthetic"
    agent[agent.index("--synthetic") + 1:agent.index("--synthetic") + 1] = ["3"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("router", "hub", "agent")}
    spawn = lambda n, cmd: subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=logs[n],
                                            start_new_session=True)
    procs = [spawn("router", router)]
    var = tmp_path / "var"
    try:
        wait_for(lambda: (var / "router" / "site.mcap").exists(), 30, "the router")
        procs.append(spawn("hub", hub))
        wait_for(lambda: '"ready"' in _read(var / "hub" / "events.jsonl"), 30, "the hub (TLS client) ready")
        procs.append(spawn("agent", agent))
        assert procs[-1].wait(60) == 0, (tmp_path / "agent.log").read_text()[-2000:]
        sent = json.loads((var / "agent-0" / "report.json").read_text())["bandwidth"]["by_type"]
        n_windows = sent["HistoryWindow"]["sent_msgs"]
        wait_for(lambda: _hub_windows(var / "hub" / "history.sqlite") >= n_windows, 20, "the hub to store them")
    finally:
        stop_process_groups(procs)
        for f in logs.values():
            f.close()
    assert n_windows >= 3 and procs[1].returncode == 0, (tmp_path / "hub.log").read_text()[-2000:]
    report = json.loads((var / "hub" / "report.json").read_text())
    assert report["stored"]["window"] == {"0": n_windows} and report["rejected_total"] == 0
    assert report["stored"]["keyframe"]["0"] == sent["Keyframe"]["sent_msgs"]


def _read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def _hub_windows(db: Path) -> int:
    if not db.exists():
        return 0
    with HistoryStore(db) as s:
        return len(s.ids("window", 0))
