"""TLS, mutual TLS and user/password, end to end with real processes on loopback: the
secured exchange works; plain TCP, a missing CA, a missing client certificate and wrong
credentials are refused, and the refused side says so within seconds."""

from __future__ import annotations

import contextlib
import datetime as dt
import ipaddress
import os
import select
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from service.core.zenoh_session import make_config

from .procs import derivscope_cmd, running, wait_until
from .test_service_e2e import _listening_addresses


def _key_pem(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _cert(subject: str, key, issuer_key, issuer_name=None, ca=False):
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)])
    now = dt.datetime.now(dt.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(issuer_name or name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if not ca:
        b = b.add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        ).add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
    return b.sign(issuer_key, hashes.SHA256())


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """A throwaway CA, a service certificate and a rig certificate (PEM files)."""
    d = tmp_path_factory.mktemp("certs")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _cert("derivscope test CA", ca_key, ca_key, ca=True)
    (d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for who in ("service", "rig"):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(who, key, ca_key, issuer_name=ca.subject)
        (d / f"{who}.key").write_bytes(_key_pem(key))
        (d / f"{who}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (d / "users.txt").write_text("rig:rigpw\nsvc:svcpw\n")
    return d


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _service_conf(d: Path, tmp: Path, port: int, mode: str) -> Path:
    if mode == "usrpwd":
        return _write(
            tmp / "svc.json5",
            f'{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},\n'
            f'  transport: {{ auth: {{ usrpwd: {{ user: "svc", password: "svcpw",\n'
            f'    dictionary_file: "{d / "users.txt"}" }} }} }} }}\n',
        )
    mtls = f', root_ca_certificate: "{d / "ca.pem"}", enable_mtls: true' if mode == "mtls" else ""
    return _write(
        tmp / "svc.json5",
        f'{{ mode: "peer", listen: {{ endpoints: ["tls/127.0.0.1:{port}"] }},\n'
        f'  transport: {{ link: {{ tls: {{ listen_private_key: "{d / "service.key"}",\n'
        f'    listen_certificate: "{d / "service.pem"}"{mtls} }} }} }} }}\n',
    )


def _rig_conf(d: Path, tmp: Path, port: int, name: str, **kw) -> Path:
    """A rig's config: ``scheme``, ``ca``, ``cert`` (mutual TLS), ``user``/``password``."""
    scheme = kw.get("scheme", "tls")
    host = "localhost" if scheme == "tls" else "127.0.0.1"
    tls = []
    if kw.get("ca"):
        tls.append(f'root_ca_certificate: "{d / "ca.pem"}"')
    if kw.get("cert"):
        tls += [
            f'connect_private_key: "{d / "rig.key"}"',
            f'connect_certificate: "{d / "rig.pem"}"',
            "enable_mtls: true",
        ]
    transport = []
    if tls:
        transport.append(f"link: {{ tls: {{ {', '.join(tls)} }} }}")
    if "user" in kw:
        transport.append(
            f'auth: {{ usrpwd: {{ user: "{kw["user"]}", password: "{kw["password"]}" }} }}'
        )
    return _write(
        tmp / f"{name}.json5",
        f'{{ mode: "peer", connect: {{ endpoints: ["{scheme}/{host}:{port}"] }},\n'
        f"  transport: {{ {', '.join(transport)} }} }}\n",
    )


def _stderr_until(proc, text: str, timeout: float) -> str:
    """Read the child's stderr until ``text`` appears (or ``timeout`` s). Raw reads of the
    pipe: lines that came together are all seen (a buffered readline after select would
    keep the later ones in its buffer, where select does not see them)."""
    fd, want = proc.stderr.fileno(), text.encode()
    out, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline and want not in out:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                break
            out += chunk
    return out.decode(errors="replace")


def _serve(conf: Path, rrd: Path):
    return running(
        derivscope_cmd(
            "serve", "--zenoh-config", str(conf), "--rrd", str(rrd), "--status-interval", "0"
        )
    )


def _answers(conf: Path, timeout: float) -> bool:
    """Whether the service answers a status query through ``conf`` (the good rig's
    config) within ``timeout`` s: the rigs start at a service that is up, so a refused
    rig was refused by its security, not by a service still starting."""
    session = zenoh.open(make_config(None, None, conf))
    try:
        status = "derivscope/service/*/member/*/status"
        return wait_until(lambda: any(r.ok for r in session.get(status, timeout=1.0)), timeout)
    finally:
        session.close()


def _good_rig(conf: Path):
    cmd = derivscope_cmd("rig", "--zenoh-config", str(conf), "--duration", "0.5", "--wait", "30")
    return running(cmd)


def _refused_rig(conf: Path):
    return running(derivscope_cmd("rig", "--zenoh-config", str(conf), "--duration", "0"))


def _said_refused(rig, t0: float) -> str:
    """The refused rig's stderr once it said it reached no peer, within 10 s of ``t0``
    (its start: read after another rig's, the time taken is if anything longer)."""
    err = _stderr_until(rig, "connected to no peer", timeout=20)
    took = time.monotonic() - t0
    assert "connected to no peer" in err, err
    assert took < 10
    return err


@pytest.mark.parametrize("mode", ["tls", "mtls", "usrpwd"])
def test_secured_exchange_works_and_the_refused_side_says_why(mode, certs, tmp_path, port):
    svc_conf = _service_conf(certs, tmp_path, port, mode)
    ok = {"tls": {"ca": True}, "mtls": {"ca": True, "cert": True}}.get(
        mode, {"scheme": "tcp", "user": "rig", "password": "rigpw"}
    )
    bad = {
        "tls": [{"scheme": "tcp"}, {}],  # plain TCP against TLS; TLS without the CA
        "mtls": [{"ca": True}],  # no client certificate
        "usrpwd": [{"scheme": "tcp", "user": "rig", "password": "nope"}, {"scheme": "tcp"}],
    }[mode]
    confs = [_rig_conf(certs, tmp_path, port, f"bad{i}", **kw) for i, kw in enumerate(bad)]
    good_conf = _rig_conf(certs, tmp_path, port, "good", **ok)
    # the good rig and the refused ones at once, once the service listens: each refused rig
    # waits out its own connect check, and the service serves the good rig while they knock
    with _serve(svc_conf, tmp_path / "svc.rrd") as svc, contextlib.ExitStack() as rigs:
        assert wait_until(lambda: _listening_addresses(port), 60), "the service never listened"
        assert _answers(good_conf, 60), "the service did not answer"
        t0 = time.monotonic()
        refused = [rigs.enter_context(_refused_rig(c)) for c in confs]
        good = rigs.enter_context(_good_rig(good_conf))
        for kw, rig in zip(bad, refused, strict=True):
            err = _said_refused(rig, t0)
            if kw.get("scheme") == "tcp" and mode == "tls":
                assert "tls/ vs tcp/" in err or "expect TLS" in err
        _, err = good.communicate(timeout=60)
        assert good.returncode == 0, err
        assert "published 500 samples" in err and "unseen" not in err  # the service got it
        assert svc.poll() is None  # refused peers do not disturb the service
