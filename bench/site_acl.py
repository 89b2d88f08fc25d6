"""Who may write what on a `zenvio site` (protocol/site.py): delivered / refused per case,
measured at legitimate subscribers through a real `zenvio router` process (loopback only).

    .venv/bin/python -m bench.site_acl [--n 20] [--out bench/results/site_acl.md]

`zenvio site init` makes a site (fleet "lab", hub "hub", agents 0 and 1) and a second site
(another CA); `zenvio router --zenoh-config DIR/router.json5 --listen tls/127.0.0.1:PORT`
runs as a process; the test opens client sessions with DIR/<name>/client.json5 (connect
endpoint overridden). tests/integration/test_site_acl.py runs the same cases.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from importlib.metadata import version
from pathlib import Path

import zenoh

from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port

REPO = Path(__file__).resolve().parents[1]
FLEET, HUB, AGENTS, OBSERVER = "lab", "hub", ("0", "1"), "recorder"
SETTLE_S = 0.8  # declarations propagate through the router before the first put


def zenvio(*argv: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zenvio.cli", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, OMP_NUM_THREADS="1"), **kw)


def site_init(site: Path, *extra: str) -> subprocess.CompletedProcess:
    return zenvio("site", "init", str(site), "--fleet", FLEET, "--router-host", "localhost", "--hub", HUB,
                  "--agents", ",".join(AGENTS), "--observers", OBSERVER, *extra)


@contextmanager
def router(site: Path, port: int, log: Path):
    """A `zenvio router` process on tls/127.0.0.1:PORT, up when its line is printed."""
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "zenvio.cli", "router", "--zenoh-config",
                                 str(site / "router.json5"), "--listen", f"tls/127.0.0.1:{port}"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=fh, start_new_session=True,
                                env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.monotonic() + 30
        while "listening on" not in log.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"router did not start: {log.read_text()[-2000:]}")
            time.sleep(0.05)
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def client_config(config_file: Path, port: int, drop_cert: bool = False):
    """A participant's config, its connect endpoint replaced the way zenvio's --connect does."""
    conf = build_config(ZenohOptions(mode="client", connect=[f"tls/localhost:{port}"], config_file=str(config_file)))
    if drop_cert:  # a stranger: trusts the CA, presents no certificate
        tls = json.loads(conf.get_json("transport/link/tls"))
        tls.pop("connect_private_key"), tls.pop("connect_certificate")
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def try_open(conf) -> tuple[bool, str]:
    """(opened, error): a session that opens is closed at once."""
    try:
        s = zenoh.open(conf)
    except zenoh.ZError as exc:
        return False, str(exc).split(" at ")[0]
    s.close()
    return True, ""


class Heard:
    """Samples a session's subscriber received, by (key, payload)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, str]] = []

    def __call__(self, sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes().decode(errors="replace")))

    def count(self, payload: str) -> int:
        with self.lock:
            return sum(1 for _, p in self.items if p == payload)

    def keys(self) -> set[str]:
        with self.lock:
            return {k for k, _ in self.items}


def measure(site: Path, port: int, n: int = 20) -> list[dict]:
    """Every case through the router on ``port``: rows of {case, who, expected, sent, delivered}."""
    f = f"zv/{FLEET}"
    sessions = {name: zenoh.open(client_config(site / name / "client.json5", port))
                for name in (HUB, *AGENTS, OBSERVER)}
    hub, a0, a1, obs = sessions[HUB], sessions["0"], sessions["1"], sessions[OBSERVER]
    decls = []
    rows = []
    try:
        at_hub, at_a1, alive, outside = Heard(), Heard(), Heard(), Heard()
        at_obs = Heard()
        decls += [hub.declare_subscriber(f"{f}/**", at_hub), a1.declare_subscriber(f"{f}/**", at_a1),
                  obs.declare_subscriber(f"{f}/**", at_obs),
                  hub.declare_subscriber("zv/other/**", outside),
                  hub.liveliness().declare_subscriber(f"{f}/alive/**", alive)]
        decls += [a0.declare_queryable(f"{f}/agent/0/history", lambda q: q.reply(q.key_expr, b"from 0 own")),
                  a0.declare_queryable(f"{f}/agent/1/history", lambda q: q.reply(q.key_expr, b"from 0 as 1"))]
        time.sleep(SETTLE_S)
        puts = [("agent 0 puts on its own agent/0/state", a0, f"{f}/agent/0/state", at_hub, "hub", True),
                ("agent 0 puts on its own agent/0/sensors/imu", a0, f"{f}/agent/0/sensors/imu", at_hub, "hub", True),
                ("agent 0 puts on agent/1/state", a0, f"{f}/agent/1/state", at_hub, "hub", False),
                ("agent 0 puts on hub/merge", a0, f"{f}/hub/merge", at_hub, "hub", False),
                ("agent 0 puts outside the fleet (zv/other/agent/0/state)", a0, "zv/other/agent/0/state", outside,
                 "hub", False),
                ("the hub puts on hub/merge", hub, f"{f}/hub/merge", at_a1, "agent 1", True),
                ("the hub puts on agent/0/state", hub, f"{f}/agent/0/state", at_a1, "agent 1", False),
                ("the observer puts on agent/0/state", obs, f"{f}/agent/0/state", at_hub, "hub", False),
                ("the observer puts on hub/merge", obs, f"{f}/hub/merge", at_a1, "agent 1", False)]
        for case, session, key, _, _, _ in puts:
            for _ in range(n):
                session.put(key, case.encode())
                time.sleep(0.002)
        tokens = [a0.liveliness().declare_token(f"{f}/alive/agent/0"),
                  a0.liveliness().declare_token(f"{f}/alive/agent/1"),
                  a0.liveliness().declare_token(f"{f}/alive/hub/{HUB}")]
        time.sleep(SETTLE_S)
        for case, _, _, heard, who, ok in puts:
            rows.append(dict(case=case, who=who, expected=ok, sent=n, delivered=heard.count(case)))
        rows.append(dict(case="the observer hears agent 0's and the hub's genuine puts", who="observer",
                         expected=True, sent=3 * n,
                         delivered=sum(at_obs.count(c) for c, *_, ok in puts if ok)))
        for key, ok in ((f"{f}/alive/agent/0", True), (f"{f}/alive/agent/1", False), (f"{f}/alive/hub/{HUB}", False)):
            rows.append(dict(case=f"agent 0 declares liveliness token {key.removeprefix(f + '/')}", who="hub",
                             expected=ok, sent=1, delivered=int(key in alive.keys())))
        for asker_name, asker in (("hub", hub), ("agent 1", a1)):
            for key, ok in ((f"{f}/agent/0/history", True), (f"{f}/agent/1/history", False)):
                got = [r for r in asker.get(key, timeout=2.0) if r.ok is not None]
                rows.append(dict(case=f"agent 0 answers a query on {key.removeprefix(f + '/')}", who=asker_name,
                                 expected=ok, sent=1, delivered=len(got)))
        for t in tokens:
            t.undeclare()
    finally:
        for d in decls:
            d.undeclare()
        for s in sessions.values():
            s.close()
    return rows


def connect_cases(site: Path, other_site: Path, port: int) -> list[dict]:
    rows = []
    for case, conf in (("a participant of this site (agent 0)", client_config(site / "0" / "client.json5", port)),
                       ("no client certificate", client_config(site / "0" / "client.json5", port, drop_cert=True)),
                       ("a certificate of another site's CA", client_config(other_site / "0" / "client.json5", port))):
        opened, err = try_open(conf)
        rows.append(dict(case=f"open a session: {case}", who="router", expected=case.startswith("a participant"),
                         sent=1, delivered=int(opened), note=err))
    return rows


def synthetic_agent(site: Path, port: int, seconds: float = 3.0) -> tuple[int, subprocess.CompletedProcess]:
    """`zenvio agent --synthetic` with agent 0's client.json5: how many of its messages the
    hub's session hears on zv/<fleet>/agent/0/*."""
    hub = zenoh.open(client_config(site / HUB / "client.json5", port))
    heard = Heard()
    sub = hub.declare_subscriber(f"zv/{FLEET}/agent/0/*", heard)
    try:
        time.sleep(SETTLE_S)
        proc = zenvio("agent", "--synthetic", str(seconds), "--fleet", FLEET, "--id", "0", "--zenoh-config",
                      str(site / "0" / "client.json5"), "--connect", f"tls/localhost:{port}")
        time.sleep(0.3)
        with heard.lock:
            count = len(heard.items)
    finally:
        sub.undeclare()
        hub.close()
    return count, proc


def table(rows: list[dict]) -> str:
    out = ["| case | measured at | expected | sent | delivered |", "|---|---|---|---|---|"]
    for r in rows:
        exp = "delivered" if r["expected"] else "refused"
        note = f" ({r['note']})" if r.get("note") else ""
        out.append(f"| {r['case']} | {r['who']} | {exp} | {r['sent']} | {r['delivered']}{note} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="puts per case")
    ap.add_argument("--out", help="write the Markdown table here")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for s in ("site", "other"):
            r = site_init(tmp / s)
            assert r.returncode == 0, r.stderr
        port = free_tcp_port()
        t0 = time.monotonic()
        with router(tmp / "site", port, tmp / "router.log"):
            rows = measure(tmp / "site", port, args.n)
            rows += connect_cases(tmp / "site", tmp / "other", port)
            count, proc = synthetic_agent(tmp / "site", port)
            rows.append(dict(case="`zenvio agent --synthetic 3` with 0/client.json5 (messages on agent/0/*)",
                             who="hub", expected=True, sent="-", delivered=count))
        elapsed = time.monotonic() - t0
    text = table(rows)
    print(text)
    bad = [r["case"] for r in rows if bool(r["delivered"]) != r["expected"]
           or (r["expected"] and r["sent"] != "-" and r["delivered"] != r["sent"])]
    verdict = "all as expected" if not bad else "UNEXPECTED: " + "; ".join(bad)
    print(f"\n{len(rows)} cases in {elapsed:.1f} s; {verdict}")
    if args.out:
        Path(args.out).write_text(
            "# Access control on a `zenvio site` (measured)\n\n"
            f"`.venv/bin/python -m bench.site_acl --n {args.n} --out {args.out}` "
            f"(eclipse-zenoh {version('eclipse-zenoh')}, "
            "loopback, `zenvio router` process, default deny; protocol/site.py holds the rules). Counts are "
            "what a legitimate subscriber (or querier) received.\n\n" + text + "\n")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
