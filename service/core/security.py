"""A secured deployment in one step: a throwaway-grade CA, a certificate per identity and
a Zenoh config per identity, with mutual TLS and access control keyed on the
certificates' names (``derivscope security init``).

The model (enforced by every member, on every message that crosses into or out of it;
everything not allowed is denied):

* a **rig** ``R`` may publish only ``derivscope/rig/R/position``, declare only its own
  ``.../R/alive`` token and ``.../R/info`` queryable (and answer on it); it is told of
  the members' subscriptions to positions and asked what it is;
* a **member** may do anything on ``derivscope/**`` (the members of a group trust one
  another: tokens, status and variants queryables, estimates, metrics, handovers);
* a **viewer** may only subscribe (estimates, metrics, positions) and query (status,
  rig info, liveliness): it cannot publish, declare a token or answer a query, so it can
  neither forge estimates nor pose as a member, nor add variants.

Members are Zenoh peers that listen (mutual TLS). Rigs are peers that do not listen and
connect to the first member (or the router given), gossip off: they may start before it.
Viewers are Zenoh clients of it: it routes to them what the access control lets them
see, so what one viewer puts reaches another only through the member's rules.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

PREFIX = "derivscope"
VALID_DAYS = 365  # the certificates' life: a lab's, not a production PKI's
FIRST_PORT = 7447  # the first member listens here, the next ones on the next ports


@dataclass(frozen=True)
class Identities:
    rigs: tuple[str, ...]
    members: tuple[str, ...]
    viewers: tuple[str, ...] = ()
    needs_member: bool = True  # False: identities to add to a deployment that has them

    def __post_init__(self) -> None:
        names = [*self.rigs, *self.members, *self.viewers]
        if self.needs_member and not self.members:
            raise ValueError("a deployment needs at least one member (--members NAME ...)")
        if not names:
            raise ValueError("name at least one identity (--rigs, --members, --viewers)")
        for n in names:
            if not n or not all(c.isalnum() or c in "_.-" for c in n) or len(n) > 64:
                raise ValueError(f"identity {n!r}: 1-64 characters of A-Za-z0-9_.-")
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"identities must be distinct: {', '.join(sorted(dup))} twice")


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _pem_key(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _certificate(cn: str, key, ca_key, ca_name: x509.Name | None) -> x509.Certificate:
    now = dt.datetime.now(dt.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_name or _name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=ca_name is None, path_length=None), critical=True)
    )
    if ca_name is not None:  # an identity: dialled as localhost, client and server both
        alt = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        b = b.add_extension(x509.ExtendedKeyUsage(usage), critical=False)
    return b.sign(ca_key, hashes.SHA256())


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {
        "id": rid,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": keys,
    }


def access_control(ids: Identities) -> dict:
    """The ``access_control`` block every member runs (see the module's docstring)."""
    rules, subjects, policies = [], [], []
    rig_keys = f"{PREFIX}/rig/*"
    for r in ids.rigs:
        own = f"{PREFIX}/rig/{r}"
        rules += [
            _rule(f"{r}-in", ["ingress"], ["put"], [f"{own}/position"]),
            _rule(f"{r}-token", ["ingress"], ["liveliness_token"], [f"{own}/alive"]),
            _rule(f"{r}-info", ["ingress"], ["declare_queryable", "reply"], [f"{own}/info"]),
            _rule(f"{r}-asked", ["egress"], ["query"], [f"{own}/info"]),
            _rule(
                f"{r}-told",
                ["egress"],
                ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                [f"{rig_keys}/position", f"{rig_keys}/alive"],
            ),
        ]
        subjects.append({"id": f"rig {r}", "cert_common_names": [r]})
        policies.append(
            {
                "rules": [f"{r}-in", f"{r}-token", f"{r}-info", f"{r}-asked", f"{r}-told"],
                "subjects": [f"rig {r}"],
            }
        )
    everything = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ]
    rules.append(_rule("members", ["ingress", "egress"], everything, [f"{PREFIX}/**"]))
    subjects.append({"id": "members", "cert_common_names": list(ids.members)})
    policies.append({"rules": ["members"], "subjects": ["members"]})
    if ids.viewers:
        watched = [f"{rig_keys}/estimates", f"{rig_keys}/metrics", f"{rig_keys}/position"]
        # the members' tokens and status queryables: not their variants queryables
        service = [f"{PREFIX}/service/*/member/*", f"{PREFIX}/service/*/member/*/status"]
        rules += [
            _rule(
                "viewer-asks",
                ["ingress"],
                [
                    "declare_subscriber",
                    "query",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                ],
                [*watched, *service, f"{rig_keys}/info", f"{rig_keys}/alive"],
            ),
            _rule(
                "viewer-gets",
                ["egress"],
                ["put", "reply", "declare_queryable", "liveliness_token"],
                [*watched, *service, f"{rig_keys}/info", f"{rig_keys}/alive"],
            ),
        ]
        subjects.append({"id": "viewers", "cert_common_names": list(ids.viewers)})
        policies.append({"rules": ["viewer-asks", "viewer-gets"], "subjects": ["viewers"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _tls(d: Path, name: str, listens: bool) -> dict:
    tls = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True}
    side = "listen" if listens else "connect"
    tls[f"{side}_private_key"] = str(d / f"{name}.key")
    tls[f"{side}_certificate"] = str(d / f"{name}.pem")
    if listens:  # a member also dials the first member: with the same identity
        tls["connect_private_key"] = str(d / f"{name}.key")
        tls["connect_certificate"] = str(d / f"{name}.pem")
    return {"link": {"tls": tls}}


MANIFEST = "deployment.json"  # who the deployment holds and where its members listen


def init(
    directory: str | Path, ids: Identities, connect: str | None = None, port: int = FIRST_PORT
) -> list[Path]:
    """Write the CA (``ca.pem``, ``ca.key``), each identity's ``<name>.pem`` and
    ``<name>.key`` and its Zenoh config ``<name>.json5``, and the deployment's manifest
    (:data:`MANIFEST`); returns the configs written. Members listen on
    ``tls/127.0.0.1:<port + i>``; the others connect to ``connect`` (default: the first
    member)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _certificate("derivscope lab CA", ca_key, ca_key, None)
    (d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    (d / "ca.key").write_bytes(_pem_key(ca_key))
    (d / "ca.key").chmod(0o600)
    _issue(d, (*ids.rigs, *ids.members, *ids.viewers), ca_key, ca.subject)
    _save_manifest(d, ids, connect, port)
    return list(_write_configs(d, ids, connect, port).values())


def add(directory: str | Path, new: Identities) -> list[Path]:
    """Add identities to the deployment in ``directory`` (made by :func:`init`), signed
    by its CA: their certificates and configs, and every member's config again (its
    access control names them; a running member reads it when it restarts). Returns
    the new identities' configs, then the members'."""
    d = Path(directory)
    try:
        manifest = json.loads((d / MANIFEST).read_text())
        ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
        ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{d} is not a deployment written by security init: {exc}") from None
    ids = Identities(
        (*manifest["rigs"], *new.rigs),
        (*manifest["members"], *new.members),
        (*manifest["viewers"], *new.viewers),
    )
    _issue(d, (*new.rigs, *new.members, *new.viewers), ca_key, ca.subject)
    _save_manifest(d, ids, manifest["connect"], manifest["port"])
    written = _write_configs(d, ids, manifest["connect"], manifest["port"])
    added = [written[n] for n in (*new.rigs, *new.members, *new.viewers)]
    return added + [written[m] for m in ids.members if m not in new.members]


def _issue(d: Path, names, ca_key, ca_name: x509.Name) -> None:
    """A key and a certificate signed by the CA for each of ``names``."""
    for who in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _certificate(who, key, ca_key, ca_name)
        (d / f"{who}.key").write_bytes(_pem_key(key))
        (d / f"{who}.key").chmod(0o600)
        (d / f"{who}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _save_manifest(d: Path, ids: Identities, connect: str | None, port: int) -> None:
    manifest = {
        "rigs": list(ids.rigs),
        "members": list(ids.members),
        "viewers": list(ids.viewers),
        "connect": connect,
        "port": port,
    }
    (d / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


def _write_configs(d: Path, ids: Identities, connect: str | None, port: int) -> dict[str, Path]:
    """Every identity's Zenoh config, by name (the members' hold the access control)."""
    first = connect or f"tls/localhost:{port}"
    acl = access_control(ids)
    scouting = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    written = {}
    for i, m in enumerate(ids.members):
        conf = {
            "mode": "peer",
            "listen": {"endpoints": [f"tls/127.0.0.1:{port + i}"]},
            "connect": {"endpoints": [] if i == 0 and connect is None else [first]},
            "scouting": scouting,
            "transport": _tls(d, m, listens=True),
            "access_control": acl,
        }
        written[m] = _write(d / f"{m}.json5", conf)
    for who in (*ids.rigs, *ids.viewers):
        conf = {
            # a rig may start before its member (a peer connects when the member is up);
            # a viewer is a client: the member routes to it what it may see, and nothing
            # but its member reaches it
            "mode": "peer" if who in ids.rigs else "client",
            "listen": {"endpoints": []},
            "connect": {"endpoints": [first]},
            "scouting": scouting,
            "transport": _tls(d, who, listens=False),
        }
        written[who] = _write(d / f"{who}.json5", conf)
    return written


def _write(path: Path, conf: dict) -> Path:
    path.write_text(json.dumps(conf, indent=2) + "\n")  # (JSON is JSON5)
    return path
