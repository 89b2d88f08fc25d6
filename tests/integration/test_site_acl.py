"""A `zenvio site` (protocol/site.py): a participant's certificate cannot write another's keys
or liveliness, measured at legitimate subscribers through a real `zenvio router` process;
no certificate or another site's CA cannot connect; genuine traffic (puts, liveliness,
history queries, a `zenvio agent --synthetic` run stored by a `zenvio hub` process) still
flows. bench/site_acl.py runs the same cases and writes bench/results/site_acl.md."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bench.site_acl import AGENTS, FLEET, HUB, OBSERVER, REPO, connect_cases, measure, router, site_init, zenvio
from tests.integration.procs import stop_process_groups, wait_for
from zenvio.cli.main import build_parser
from zenvio.hub.service.store import HistoryStore
from zenvio.protocol.site import SitePlan, init_site
from zenvio.protocol.zenoh_config import build_config, free_tcp_port, zenoh_options_from_args


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """(site dir, another site's dir, router port) with the router running."""
    tmp = tmp_path_factory.mktemp("site")
    for name in ("site", "other"):
        r = site_init(tmp / name)
        assert r.returncode == 0, r.stderr
    port = free_tcp_port()
    with router(tmp / "site", port, tmp / "router.log"):
        yield tmp / "site", tmp / "other", port


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_site_init_writes_a_ca_server_only_router_and_client_only_participants(site, tmp_path, monkeypatch):
    d, other, _ = site
    assert stat.S_IMODE((d / "ca.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "router.key").stat().st_mode) == 0o600
    ca = _cert(d / "ca.crt")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    router_cert = _cert(d / "router.crt")
    assert list(router_cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        ExtendedKeyUsageOID.SERVER_AUTH]
    assert router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
        x509.DNSName) == ["localhost"]
    for name in (*AGENTS, HUB, OBSERVER):
        c = _cert(d / name / "client.crt")
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
            ExtendedKeyUsageOID.CLIENT_AUTH]
        assert c.issuer == ca.subject
        assert stat.S_IMODE((d / name / "client.key").stat().st_mode) == 0o600
    # every config loads from any working directory: its paths are absolute
    monkeypatch.chdir(tmp_path)
    for conf in [d / "router.json5", *(d / n / "client.json5" for n in (*AGENTS, HUB))]:
        c = zenoh.Config.from_file(str(conf))
        assert all(v.startswith("/") for v in json.loads(c.get_json("transport/link/tls")).values()
                   if isinstance(v, str))
    acl = json.loads(zenoh.Config.from_file(str(d / "router.json5")).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert sorted(n for s in acl["subjects"] for n in s["cert_common_names"]) == sorted([*AGENTS, HUB, OBSERVER])


def test_site_init_refuses_an_existing_site_without_force_and_bad_names(site, tmp_path):
    d, _, _ = site
    before = (d / "ca.crt").read_bytes()
    r = site_init(d)
    assert r.returncode == 2 and "--force" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (d / "ca.crt").read_bytes() == before
    plan = SitePlan(fleet=FLEET, router_host="localhost", hub=HUB, agents=AGENTS)
    init_site(tmp_path / "again", plan)
    with pytest.raises(FileExistsError, match="--force"):
        init_site(tmp_path / "again", plan)
    init_site(tmp_path / "again", plan, force=True)
    for bad in (dict(agents=("0", "a/b")), dict(agents=("0", "hub")), dict(agents=()), dict(fleet="l*b"),
                dict(router_host="a b")):
        with pytest.raises(ValueError):
            SitePlan(**{**dict(fleet=FLEET, router_host="localhost", hub=HUB, agents=AGENTS), **bad})


def test_a_participant_cannot_write_another_participants_keys_or_liveliness(site):
    d, _, port = site
    rows = measure(d, port, n=20)
    by_case = {(r["case"], r["who"]): r for r in rows}
    for r in rows:
        if r["expected"]:
            assert r["delivered"] == r["sent"], r
        else:
            assert r["delivered"] == 0, r
    assert by_case[("agent 0 puts on agent/1/state", "hub")]["delivered"] == 0
    assert by_case[("agent 0 puts on hub/merge", "hub")]["delivered"] == 0
    assert by_case[("agent 0 declares liveliness token alive/agent/1", "hub")]["delivered"] == 0
    assert by_case[("the hub puts on hub/merge", "agent 1")]["delivered"] == 20


def test_no_certificate_or_another_ca_cannot_open_a_session(site):
    d, other, port = site
    rows = {r["case"]: r for r in connect_cases(d, other, port)}
    assert rows["open a session: a participant of this site (agent 0)"]["delivered"] == 1
    assert rows["open a session: no client certificate"]["delivered"] == 0
    assert rows["open a session: a certificate of another site's CA"]["delivered"] == 0


def test_router_command_errors_are_one_line(tmp_path):
    (tmp_path / "bad.json5").write_text("{ not json")
    for path in (tmp_path / "bad.json5", tmp_path / "missing.json5"):
        r = zenvio("router", "--zenoh-config", str(path))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.timeout(120)
def test_the_hub_and_an_agent_on_their_site_configs_store_every_window(site, tmp_path):
    # genuine traffic through the access control: the agent's windows, keyframes, info and
    # liveliness reach the real hub process, which stores every window it was sent
    d, _, port = site
    env = dict(os.environ, OMP_NUM_THREADS="1")
    connect = ["--connect", f"tls/localhost:{port}"]
    hub_log = open(tmp_path / "hub.log", "wb")
    hub = subprocess.Popen([sys.executable, "-m", "zenvio.cli", "hub", "--fleet", FLEET, "--id", HUB, "--data-dir",
                            str(tmp_path / "hub"), "--zenoh-config", str(d / HUB / "client.json5"), *connect,
                            "--events", str(tmp_path / "events.jsonl"), "--report", str(tmp_path / "hub.json")],
                           cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=hub_log, start_new_session=True)
    try:
        wait_for(lambda: (tmp_path / "events.jsonl").exists() and '"ready"' in (tmp_path / "events.jsonl").read_text(),
                 30, "the hub ready")
        r = zenvio("agent", "--synthetic", "3", "--fleet", FLEET, "--id", "0", "--zenoh-config",
                   str(d / "0" / "client.json5"), *connect, "--report", str(tmp_path / "agent.json"))
        assert r.returncode == 0, r.stderr[-2000:]
        sent = json.loads((tmp_path / "agent.json").read_text())["bandwidth"]["by_type"]
        n_windows = sent["HistoryWindow"]["sent_msgs"]
        wait_for(lambda: _hub_windows(tmp_path / "hub" / "history.sqlite") >= n_windows, 20, "the hub to store them")
    finally:
        stop_process_groups([hub])
        hub_log.close()
    assert n_windows >= 3 and hub.returncode == 0, (tmp_path / "hub.log").read_text()[-2000:]
    report = json.loads((tmp_path / "hub.json").read_text())
    assert report["stored"]["window"] == {"0": n_windows} and report["rejected_total"] == 0


def _hub_windows(db) -> int:
    if not db.exists():
        return 0
    with HistoryStore(db) as s:
        return len(s.ids("window", 0))


def test_a_site_config_makes_a_client_without_mode_and_flags_override_its_endpoints(site):
    d, _, _ = site
    args = build_parser("agent").parse_args(["agent", "--synthetic", "1",
                                             "--zenoh-config", str(d / "0" / "client.json5"),
                                             "--connect", "tls/localhost:1234"])
    opts = zenoh_options_from_args(args)
    assert opts.mode == "client"
    conf = build_config(opts)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/localhost:1234"]
    assert json.loads(conf.get_json("mode")) == "client"
    assert zenoh_options_from_args(build_parser("agent").parse_args(["agent", "--synthetic", "1"])).mode == "peer"
