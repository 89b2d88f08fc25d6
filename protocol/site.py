"""A zenvio site: its PKI (a CA, a server-only router certificate, client-only participant
certificates) and its Zenoh configurations, with access control bound to the certificates'
common names (`zenvio site init`, deploy/README.md "A site").

    DIR/ca.crt, DIR/ca.key (0600)            the site's CA (keep ca.key off the hosts)
    DIR/router.crt, router.key, router.json5 the router: serverAuth only, SAN = its host
    DIR/<name>/client.{crt,key,json5}, ca.crt one directory per participant (copy it to
                                             its host): clientAuth only, CN = the name

Agents are named by the id in their keys, the hub by its name. The router's config denies
by default; with deny, a delivery needs the publisher's message allowed on the router's
ingress flow and the receiver's side on its egress flow (/work/shared/ZENOH.md "Access
control"). The rules (``acl_rules``):

- everyone, ingress: declare_subscriber, query, declare_liveliness_subscriber,
  liveliness_query on ``zv/<fleet>/**``;
- everyone, egress: every message type zenvio uses, on ``zv/<fleet>/**`` (what a member
  may receive);
- agent <id>, ingress: put on ``zv/<fleet>/agent/<id>/**``, declare_queryable and reply
  on ``zv/<fleet>/agent/<id>/history``, liveliness_token ``zv/<fleet>/alive/agent/<id>``;
- the hub, ingress: put on ``zv/<fleet>/hub/**``, declare_queryable and reply on
  ``zv/<fleet>/hub/history``, liveliness_token ``zv/<fleet>/alive/hub/<name>``;
- an observer (``--observers``: a recorder, a viewer): nothing more than everyone.

Nothing outside the fleet, no delete. Pure functions build the certificates and configs;
``init_site`` writes them. Paths in the configs are absolute (zenoh resolves a relative
path against the process's working directory, not the config file's), under
``install_root`` when the files will live elsewhere on the hosts.
"""
from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from zenvio.protocol.keys import ROOT, validate_name

DEFAULT_PORT = 7448
ROUTER_FILES = ("ca.crt", "router.crt", "router.key", "router.json5")
CLIENT_FILES = ("ca.crt", "client.crt", "client.key", "client.json5")

# What every member may receive (egress) and ask for (ingress) within its fleet.
EGRESS_ALL = ["put", "declare_subscriber", "query", "reply", "declare_queryable",
              "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
INGRESS_ASK = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]


@dataclass(frozen=True)
class SitePlan:
    """What ``zenvio site init`` writes: fleet, router host and port, hub name, agent ids,
    observers (read-only participants: a recorder, a viewer); days: certificate validity;
    install_root: where DIR will be on the hosts (None: DIR)."""

    fleet: str
    router_host: str
    hub: str
    agents: tuple[str, ...]
    port: int = DEFAULT_PORT
    observers: tuple[str, ...] = ()
    days: int = 365
    install_root: str | None = None

    def __post_init__(self):
        validate_name(self.fleet, "fleet")
        validate_name(self.hub, "hub name")
        if not self.agents:
            raise ValueError("--agents: name at least one agent id")
        for a in self.agents:
            validate_name(a, "agent id")
        for a in self.observers:
            validate_name(a, "observer name")
        names = [self.hub, *self.agents, *self.observers]
        if len(set(names)) != len(names):
            raise ValueError(f"participant names must be distinct (they are the certificates' common names): {names}")
        if not self.router_host or any(c in self.router_host for c in "/ :[]"):
            raise ValueError(f"--router-host {self.router_host!r}: expected HOST or HOST:PORT")
        if not 0 < int(self.port) < 65536:
            raise ValueError(f"router port {self.port}: must be 1..65535")
        if not self.days > 0:
            raise ValueError(f"certificate days {self.days}: must be > 0")

    @property
    def participants(self) -> list[str]:
        return [*self.agents, self.hub, *self.observers]


def parse_host_port(text: str, default_port: int = DEFAULT_PORT) -> tuple[str, int]:
    """'HOST[:PORT]' (IPv6 as '[::1]:PORT') -> (host, port)."""
    text = text.strip()
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    elif text.count(":") == 1:
        host, port = text.split(":")
    else:
        host, port = text, ""
    if not host:
        raise ValueError(f"--router-host {text!r}: no host")
    try:
        return host, int(port) if port else default_port
    except ValueError:
        raise ValueError(f"--router-host {text!r}: port {port!r} is not a number") from None


def _host_literal(host: str) -> str:
    try:
        return f"[{host}]" if ipaddress.ip_address(host).version == 6 else host
    except ValueError:
        return host


# ---------------------------------------------------------------------------------- PKI
def new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def key_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _builder(subject: str, issuer: x509.Name, public_key, days: int) -> x509.CertificateBuilder:
    now = _dt.datetime.now(_dt.timezone.utc)
    return (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer)
            .public_key(public_key).serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=days))
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False))


def make_ca(days: int = 3650, cn: str = "zenvio-ca"):
    """(key, certificate) of a self-signed CA (X.509 v3: rustls refuses v1)."""
    key = new_key()
    cert = (_builder(cn, _name(cn), key.public_key(), days)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(ca_key, ca_cert: x509.Certificate, cn: str, *, server_host: str | None = None, days: int = 365):
    """(key, certificate) signed by the CA: a server-only certificate (serverAuth,
    SAN = server_host) when server_host is given, else a client-only one (clientAuth)."""
    key = new_key()
    b = (_builder(cn, ca_cert.subject, key.public_key(), days)
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                      crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if server_host is not None:
        try:
            san = x509.IPAddress(ipaddress.ip_address(server_host))
        except ValueError:
            san = x509.DNSName(server_host)
        b = (b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
             .add_extension(x509.SubjectAlternativeName([san]), critical=False))
    else:
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


# ------------------------------------------------------------------------------ configs
def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
            "key_exprs": list(key_exprs)}


def acl_rules(plan: SitePlan) -> dict:
    """The router's ``access_control`` section (see the module docstring)."""
    f = f"{ROOT}/{plan.fleet}"
    rules = [_rule("fleet-receive", EGRESS_ALL, ["egress"], [f"{f}/**"]),
             _rule("fleet-ask", INGRESS_ASK, ["ingress"], [f"{f}/**"])]
    subjects, policies = [], []
    speaks = [("agent", a, f"{f}/agent/{a}", f"{f}/agent/{a}/history", f"{f}/alive/agent/{a}") for a in plan.agents]
    speaks.append(("hub", plan.hub, f"{f}/hub", f"{f}/hub/history", f"{f}/alive/hub/{plan.hub}"))
    for role, name, prefix, served, token in speaks:
        rid = f"{role}-{name}"
        rules += [_rule(f"{rid}-put", ["put"], ["ingress"], [f"{prefix}/**"]),
                  _rule(f"{rid}-serve", ["declare_queryable", "reply"], ["ingress"], [served]),
                  _rule(f"{rid}-token", ["liveliness_token"], ["ingress"], [token])]
        subjects.append({"id": rid, "cert_common_names": [name]})
        policies.append({"id": rid, "rules": ["fleet-receive", "fleet-ask", f"{rid}-put", f"{rid}-serve",
                                              f"{rid}-token"], "subjects": [rid]})
    for name in plan.observers:
        rid = f"observer-{name}"
        subjects.append({"id": rid, "cert_common_names": [name]})
        policies.append({"id": rid, "rules": ["fleet-receive", "fleet-ask"], "subjects": [rid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(plan: SitePlan, root: str) -> dict:
    """The router's zenoh config (files under ``root``, an absolute path)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{plan.port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": f"{root}/ca.crt",
            "listen_private_key": f"{root}/router.key",
            "listen_certificate": f"{root}/router.crt",
            "enable_mtls": True,
        }}},
        "access_control": acl_rules(plan),
    }


def client_config(plan: SitePlan, root: str) -> dict:
    """A participant's zenoh config (its files under ``root``, an absolute path)."""
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{_host_literal(plan.router_host)}:{plan.port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": f"{root}/ca.crt",
            "connect_private_key": f"{root}/client.key",
            "connect_certificate": f"{root}/client.crt",
            "enable_mtls": True,
        }}},
    }


def _dump(config: dict, header: str) -> str:
    note = "Written by `zenvio site init`; zenvio's --listen / --connect flags override the endpoints."
    return f"// {header}\n// {note}\n" + json.dumps(config, indent=2) + "\n"


def _write(path: Path, data: bytes | str, mode: int = 0o644) -> None:
    data = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, mode)


def init_site(out_dir: str | os.PathLike, plan: SitePlan, force: bool = False) -> dict[str, Path]:
    """Write the site's CA, router and participant files into ``out_dir``; refuse a
    directory that already holds a site (or any file) unless ``force``. Returns
    {'ca': …, 'router': router.json5, <participant>: its client.json5}."""
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise FileExistsError(f"{out} is not empty (a site is there already?): pass --force to overwrite it")
    out.mkdir(parents=True, exist_ok=True)
    root = str(Path(plan.install_root)) if plan.install_root else str(out)
    if not root.startswith("/"):
        raise ValueError(f"--install-root {plan.install_root!r}: must be an absolute path")
    ca_key, ca_cert = make_ca(days=max(plan.days, 3650), cn=f"zenvio-ca {plan.fleet}")
    _write(out / "ca.key", key_pem(ca_key), 0o600)
    _write(out / "ca.crt", cert_pem(ca_cert))
    r_key, r_cert = make_leaf(ca_key, ca_cert, plan.router_host, server_host=plan.router_host, days=plan.days)
    _write(out / "router.key", key_pem(r_key), 0o600)
    _write(out / "router.crt", cert_pem(r_cert))
    _write(out / "router.json5", _dump(router_config(plan, root), f"zenvio site {plan.fleet}: the router"))
    written = {"ca": out / "ca.crt", "router": out / "router.json5"}
    for name in plan.participants:
        d = out / name
        d.mkdir(exist_ok=True)
        k, c = make_leaf(ca_key, ca_cert, name, days=plan.days)
        _write(d / "client.key", key_pem(k), 0o600)
        _write(d / "client.crt", cert_pem(c))
        _write(d / "ca.crt", cert_pem(ca_cert))
        role = "the hub" if name == plan.hub else f"observer {name}" if name in plan.observers else f"agent {name}"
        _write(d / "client.json5", _dump(client_config(plan, f"{root}/{name}"), f"zenvio site {plan.fleet}: {role}"))
        written[name] = d / "client.json5"
    return written
