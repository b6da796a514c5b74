"""The secured deployment `derivscope security init` writes, with real processes on
loopback: a member, a rig and two viewers, mutual TLS and access control keyed on the
certificates. Forged estimates and ghost member tokens from a viewer never reach anyone,
a viewer cannot add variants, and an identity outside the access control, or a rig
publishing under another rig's name, is refused and says so on its side."""

from __future__ import annotations

import json
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509 import load_pem_x509_certificate

from service.core import messages, security, zenoh_session

from .procs import derivscope_cmd, derivscope_main, running, wait_until
from .test_security import _stderr_until


def _session(conf, timeout: float = 30.0):
    """A client session of ``conf`` (a client cannot open before its member listens)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh_session.open_session(zenoh_session.make_config(None, None, conf))
        except ValueError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _intruder(d, port: int):
    """A certificate of this CA for a name the access control does not list."""
    ca_key = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
    ca = load_pem_x509_certificate((d / "ca.pem").read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    cert = security._certificate("intruder", key, ca_key, ca.subject)
    (d / "intruder.key").write_bytes(security._pem_key(key))
    (d / "intruder.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    conf = json.loads((d / "v1.json5").read_text())
    conf["transport"] = security._tls(d, "intruder", listens=False)
    (d / "intruder.json5").write_text(json.dumps(conf))
    return d / "intruder.json5"


def _heard(proc, text: str, timeout: float, t0: float) -> tuple[str, float]:
    """The child's stderr until ``text`` (or ``timeout`` s), and the s from ``t0`` (its
    start) until then."""
    err = _stderr_until(proc, text, timeout)
    return err, time.monotonic() - t0


def test_the_secured_deployment_keeps_liars_out(tmp_path, port):
    d = tmp_path / "lab"
    # (the two `security` commands run in this process: they write files, nothing more)
    out = derivscope_main(
        *("security", "init", str(d), "--rigs", "rig0", "--members", "svc"),
        *("--viewers", "v1", "--port", str(port)),
    )
    assert out.returncode == 0, out.stderr
    # a second viewer and a second rig, added later: signed by the same CA
    out = derivscope_main("security", "add", str(d), "--viewers", "v2", "--rigs", "rig1")
    assert out.returncode == 0, out.stderr
    assert {p.name for p in d.glob("*.json5")} == {
        "rig0.json5",
        "rig1.json5",
        "svc.json5",
        "v1.json5",
        "v2.json5",
    }
    serve = derivscope_cmd(
        *("serve", "--zenoh-config", str(d / "svc.json5"), "--name", "svc"),
        *("--status-interval", "0", "--rrd", str(tmp_path / "svc.rrd")),
    )
    rig = derivscope_cmd("rig", "--zenoh-config", str(d / "rig0.json5"), "--duration", "0")
    with running(serve) as svc, running(rig):
        v1, v2 = _session(d / "v1.json5"), _session(d / "v2.json5")
        got = {"real": 0, "forged": 0}
        got_v2 = {"real": 0, "forged": 0}

        def counter(got: dict):
            def on_estimates(sample) -> None:
                m = json.loads(sample.payload.to_bytes())
                got["forged" if m.get("service") == "forger" else "real"] += 1

            return on_estimates

        sub = v1.declare_subscriber(messages.estimates_key("*"), counter(got))
        sub_v2 = v2.declare_subscriber(messages.estimates_key("*"), counter(got_v2))
        try:
            assert wait_until(lambda: got["real"] > 50 and got_v2["real"] > 50, 30), got
            forged = {"schema": messages.ESTIMATES_SCHEMA, "rig": "rig0", "service": "forger"}
            for _ in range(20):
                v2.put(messages.estimates_key("rig0"), json.dumps({**forged, "seq": 0}))
            ghost = v2.liveliness().declare_token("derivscope/service/derivscope/member/ghost")
            intruder = derivscope_cmd(
                *("rig", "--zenoh-config", str(_intruder(d, port)), "--rig-id", "rig0"),
                *("--wait", "1", "--duration", "0"),
            )
            # rig0's identity publishing as rig1: matched, refused by the members, and
            # told so by the silence of the services
            impostor = derivscope_cmd(
                *("rig", "--zenoh-config", str(d / "rig0.json5"), "--first-rig", "1"),
                *("--wait", "5", "--duration", "0"),
            )
            # (the two refused rigs started together, each heard out from its start)
            with (
                running(intruder, stderr=subprocess.PIPE) as bad,
                running(impostor, stderr=subprocess.PIPE) as bad_impostor,
                ThreadPoolExecutor(2) as pool,
            ):
                t0 = time.monotonic()
                heard = pool.submit(_heard, bad, "no service receives the samples", 20, t0)
                heard_impostor = pool.submit(_heard, bad_impostor, "no service serves rig1", 30, t0)
                # (the viewer's variants request, asked while the refused rigs wait)
                asked = list(
                    v2.get(
                        messages.variants_key("svc", "derivscope"),
                        payload=json.dumps({"op": "add", "name": "x", "method": "backward"}),
                        timeout=2.0,
                    )
                )
                err, said = heard.result()
                err_impostor, said_impostor = heard_impostor.result()
            time.sleep(1.0)
            st = None
            for reply in v1.get(messages.status_key("svc", "derivscope"), timeout=5.0):
                if reply.ok is not None:
                    st = json.loads(reply.ok.payload.to_bytes())
            ghost.undeclare()
        finally:
            sub.undeclare()
            sub_v2.undeclare()
            v1.close()
            v2.close()
        svc.terminate()
        svc.communicate(timeout=30)
    # (v2 sees its own forgeries: a session delivers its puts to its own subscribers)
    assert got["forged"] == 0 and got["real"] > 50 and got_v2["real"] > 50
    assert not [a for a in asked if a.ok is not None]  # a viewer gets no variants answer
    assert st["members"] == ["svc"] and st["unverified_members"]["seen"] == 0
    assert list(st["rigs"]) == ["rig0"] and st["rigs"]["rig0"]["rejected"] == {}
    assert st["methods"] == ["backward", "three_point", "algebraic", "sliding_mode"]
    assert "no service receives the samples" in err and said < 10, err
    assert "access control refuses" in err_impostor and said_impostor < 15, err_impostor
