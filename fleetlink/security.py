"""Who may talk on the fleet link: a fleet certificate authority, one certificate per process,
the router's access control, and the check that refuses a Zenoh config that would listen or
connect without TLS (docs/security.md).

The design: every process is a Zenoh *client* of one router; the router listens on TLS only and
requires a client certificate from the fleet CA (mutual TLS); its access control denies by
default and lets each process put only its own keys, the subject matched by the certificate's
common name. Nothing listens on plain TCP and nothing scouts.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from .wire import Keys

CA_CERT = "ca.pem"
# The one certificate that may serve: only it carries the router's DNS names and IPs and the
# server-auth usage, so a stolen process key cannot pose as the router (docs/security.md).
ROUTER = "router"


class SecurityError(RuntimeError):
    """A configuration that would leave the link open to outsiders, or unusable key material."""


# --- key material -------------------------------------------------------------------------------


def write_secret(path: Path, data: bytes) -> Path:
    """Write ``data`` readable by its owner only (mode 0600 from the first byte, not chmod after)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(path.parent, 0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)  # an existing file keeps its old mode through O_CREAT
    return path


@dataclass(frozen=True)
class Identity:
    """One process's TLS material: the fleet CA to trust, its own certificate and private key."""

    ca: Path
    cert: Path
    key: Path


@dataclass
class FleetPki:
    """A directory of PEM files: ``ca.pem`` and ``<name>.pem`` / ``<name>.key`` per process.

    ``ensure`` makes what is missing with a fresh CA whose private key is never written, so nobody
    can mint another fleet certificate afterwards; a directory the user filled with their own CA
    and certificates is used as it is."""

    root: Path
    hosts: tuple[str, ...] = ("localhost",)  # DNS names the router's certificate (alone) is valid for
    ips: tuple[str, ...] = ("127.0.0.1",)
    valid_days: int = 30
    _ca: tuple | None = field(default=None, repr=False)

    def identity(self, name: str) -> Identity:
        return Identity(self.root / CA_CERT, self.root / f"{name}.pem", self.root / f"{name}.key")

    def has(self, name: str) -> bool:
        ident = self.identity(name)
        return ident.ca.exists() and ident.cert.exists() and ident.key.exists()

    def ensure(self, names: list[str]) -> dict[str, Identity]:
        missing = [n for n in names if not self.has(n)]
        if missing:
            if (self.root / CA_CERT).exists() and self._ca is None:
                raise SecurityError(f"{self.root}: no certificate for {', '.join(missing)}, and the fleet CA's "
                                    "key is not here to make one; issue them with your CA (docs/security.md)")
            for n in missing:
                self._issue(n)
        return {n: self.identity(n) for n in names}

    def _issue(self, name: str) -> None:
        from cryptography.hazmat.primitives import serialization

        ca_key, ca_cert = self._ca or self._new_ca()
        serves = name == ROUTER
        key, cert = _leaf(ca_key, ca_cert, name, self.hosts if serves else (), self.ips if serves else (),
                          self.valid_days, server=serves)
        write_secret(self.root / f"{name}.key", key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
        (self.root / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    def _new_ca(self):
        from cryptography.hazmat.primitives import serialization

        self.root.mkdir(parents=True, exist_ok=True)
        os.chmod(self.root, 0o700)
        self._ca = _ca("pacekeeper fleet CA", self.valid_days)
        (self.root / CA_CERT).write_bytes(self._ca[1].public_bytes(serialization.Encoding.PEM))
        return self._ca


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _validity(days: int):
    now = datetime.datetime.now(datetime.timezone.utc)
    return now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)


def _ca(cn: str, days: int):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _validity(days)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn)).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def _leaf(ca_key, ca_cert, cn: str, hosts, ips, days: int, *, server: bool):
    """The router's certificate (``server``: its names, server auth only) or a process's (no
    names, client auth only: it can prove who it is to the router, and serve nobody)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _validity(days)
    names = [x509.DNSName(h) for h in hosts] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([usage]), critical=False))
    if names:
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


# --- access control -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Grant:
    """What one process (a certificate common name, or a user name) may write."""

    puts: tuple[str, ...]  # exact keys it may put
    tokens: tuple[str, ...]  # exact liveliness keys it may declare


def fleet_grants(keys: Keys, *, agents: dict[str, list[str]], virtual: list[str], real: list[str],
                 obstacle: str | None, ground_station: str = "ground_station",
                 obstacle_process: str = "obstacle", lockstep: tuple | list = ()) -> dict[str, Grant]:
    """Each process's own keys: an agent process its vehicles' state, telemetry, clock requests
    and liveliness; the ground station the pace, obstacle, epoch, safe state, the virtual
    leader's state, the proxies and the clock replies; the obstacle simulator its sensor.
    ``lockstep``: the participants of the lockstep clock, each reporting its own ticks (a
    simulated vehicle only that); only the router, which hosts the clock, grants them."""
    grants = {name: Grant(tuple(k for v in ids for k in (keys.state(v), keys.telemetry(v), keys.clock_request(v))),
                          tuple(keys.alive(v) for v in ids)) for name, ids in agents.items()}
    gs_puts = ([keys.pace, keys.epoch, keys.safe] + [keys.state(v) for v in virtual] + [keys.proxy(v) for v in real]
               + [keys.clock_reply(v) for v in real])
    if obstacle is not None:
        gs_puts.append(keys.obstacle(obstacle))
        grants[obstacle_process] = Grant((keys.sensor(obstacle),), (keys.alive(obstacle),))
    grants[ground_station] = Grant(tuple(gs_puts), tuple([keys.alive(ground_station)] + [keys.alive(v) for v in virtual]))
    for name in lockstep:
        g = grants.get(name, Grant((), ()))
        grants[name] = Grant(g.puts + (keys.clock_done(name),), g.tokens + (keys.clock_member(name),))
    return grants


_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply"]


def router_acl(keys: Keys, grants: dict[str, Grant], *, by: str = "cert_common_names") -> dict:
    """The router's ``access_control`` section: deny by default; everyone may subscribe under the
    mission's root and receives what is routed to it; each subject may put only its grant's keys.

    Zenoh matches a rule only when the message's key is *included* in the rule's expression, so a
    wildcard put (``.../agent/*/state``) matches no exact-key grant and falls to the default deny.
    ``by`` is ``cert_common_names`` (mutual TLS) or ``usernames`` (user/password)."""
    if by not in ("cert_common_names", "usernames"):
        raise ValueError(f"subjects by {by!r}")
    everything = f"{keys.root}/**"
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "messages": _READ,
         "key_exprs": [everything]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ["put", "liveliness_token"],
         "key_exprs": [everything]},
    ]
    subjects, policies = [], []
    for i, (name, g) in enumerate(sorted(grants.items())):
        rid = f"own-{i}"
        rule_ids = ["read", "deliver"]
        if g.puts:
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": list(g.puts)})
            rule_ids.append(rid)
        if g.tokens:
            rules.append({"id": rid + "-alive", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": list(g.tokens)})
            rule_ids.append(rid + "-alive")
        subjects.append({"id": f"subject-{i}", by: [name]})
        policies.append({"rules": rule_ids, "subjects": [f"subject-{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --- configs ------------------------------------------------------------------------------------

def client_config(ident: Identity, connect: list[str]) -> dict:
    """A fleet process's Zenoh config: a client of the router over mutual TLS."""
    return {"mode": "client", "connect": {"endpoints": connect},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(ident.ca), "enable_mtls": True,
                                           "connect_certificate": str(ident.cert),
                                           "connect_private_key": str(ident.key),
                                           "verify_name_on_connect": True}}}}


def router_config(ident: Identity, listen: list[str], acl: dict) -> dict:
    """The router's Zenoh config: listens on TLS only, requires client certificates, enforces ``acl``."""
    return {"mode": "router", "listen": {"endpoints": listen},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(ident.ca), "enable_mtls": True,
                                           "listen_certificate": str(ident.cert),
                                           "listen_private_key": str(ident.key)}}},
            "access_control": acl}


def write_config(path: Path, config: dict) -> Path:
    """A config names key files, and the router's holds the fleet's ACL: owner-only."""
    return write_secret(path, (json.dumps(config, indent=2) + "\n").encode())


# --- the refusal ----------------------------------------------------------------------------------

SECURE_SCHEMES = ("tls/", "quic/")


def _endpoints(value, mode: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, dict):  # per-mode lists, as in zenoh's defaults
        value = value.get(mode) or []
    return [str(e) for e in value]


def _get(conf, key):
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # a key this zenoh does not know: treated as unset
        return None


def listen_endpoints(conf) -> list[str]:
    """What a built zenoh.Config will listen on, zenoh's per-mode defaults included."""
    return _endpoints(_get(conf, "listen/endpoints"), _get(conf, "mode") or "peer")


def insecurity(conf) -> list[str]:
    """Why a built zenoh.Config would let an outsider in (empty: it would not).

    A peer or router listens (on plain TCP on every interface, by zenoh's default); TLS
    without client certificates or a password lets anyone with the CA's public certificate in;
    multicast scouting announces the process."""
    mode = _get(conf, "mode") or "peer"
    why = []
    listen = listen_endpoints(conf)
    connect = _endpoints(_get(conf, "connect/endpoints"), mode)
    why += [f"listens without TLS on {e}" for e in listen if not e.startswith(SECURE_SCHEMES)]
    why += [f"connects without TLS to {e}" for e in connect if not e.startswith(SECURE_SCHEMES)]
    tls = _get(conf, "transport/link/tls") or {}
    if (listen or connect) and not tls.get("root_ca_certificate"):
        why.append("no root_ca_certificate to verify the other side")
    if listen:
        has_password = bool((_get(conf, "transport/auth/usrpwd") or {}).get("dictionary_file"))
        if any(e.startswith(SECURE_SCHEMES) for e in listen) and not tls.get("enable_mtls") and not has_password:
            why.append("listens with server-only TLS and no password dictionary: anyone can join")
        if not (_get(conf, "access_control") or {}).get("enabled") and mode == "router":
            why.append("a router without access control lets every client put any key")
    if (_get(conf, "scouting/multicast") or {}).get("enabled"):
        why.append("multicast scouting is on")
    if (_get(conf, "scouting/gossip") or {}).get("enabled") is not False:  # zenoh's default is on
        why.append("gossip scouting is on (zenoh's default; set scouting/gossip/enabled: false): "
                   "it spreads locators the router does not vouch for")
    if connect and tls.get("verify_name_on_connect") is False:
        why.append("verify_name_on_connect is off: any certificate of the CA could pose as the router")
    acl = _get(conf, "access_control") or {}
    if acl.get("enabled") and acl.get("default_permission", "deny") != "deny":
        why.append("the access control allows by default: every client may put any key no rule names")
    return why


INSECURE_WARNING = ("INSECURE: the fleet link runs without TLS or access control (--insecure); "
                    "anyone who can reach it can steer the fleet")
