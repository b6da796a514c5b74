"""Zenoh configuration shared by every command: loopback only, no multicast scouting.

Default topology: the service listens on ``tcp/127.0.0.1:7447``; rigs and other tools
connect to it. Nothing is exposed beyond loopback unless the user asks for it with
``--listen``, ``--connect`` or ``--zenoh-config``.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from viewer.ports import free_port  # noqa: F401 - one free-port helper for all

DEFAULT_PORT = 7447
SERVICE_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"


LOOPBACK_ANY = "tcp/127.0.0.1:0"


def _admin_private(conf: zenoh.Config) -> None:
    """No admin space for remote peers (``@/**`` queries), whatever Zenoh's default."""
    if conf.get_json("adminspace/enabled") != "true":
        conf.insert_json5("adminspace/enabled", "false")
        conf.insert_json5("adminspace/permissions/read", "false")


def make_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
    fallback_listen: Sequence[str] | None = None,
) -> zenoh.Config:
    """A peer config: ``listen``/``connect`` endpoints (loopback ephemeral if none),
    multicast scouting off. A ``config_file`` (JSON5) is loaded first; explicit
    endpoints then override it, and what the file leaves unset stays safe: listening on
    ``fallback_listen`` (loopback) and no multicast scouting, not Zenoh's own defaults
    (every interface, multicast on)."""
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ValueError(f"--zenoh-config {path}: no such file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ValueError(f"--zenoh-config {path}: {exc}") from None
        defaults = zenoh.Config()
        if not listen and conf.get_json("listen/endpoints") == defaults.get_json(
            "listen/endpoints"
        ):
            listen = list(fallback_listen or [LOOPBACK_ANY])
        if conf.get_json("scouting/multicast/enabled") == "null":
            conf.insert_json5("scouting/multicast/enabled", "false")
        _admin_private(conf)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("scouting/multicast/enabled", "false")
        _admin_private(conf)
        if not listen:
            listen = [LOOPBACK_ANY]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


# How long a message waits for room in a full transmit queue before Zenoh drops it,
# uncounted (its default: 1 ms). A burst meets a full queue when the link cannot take it
# at once (a fresh link's socket, a sending thread that waits for a core): of 20 bursts
# of 29 messages of 33 kB in a row, the first lost 27 with 1 ms in 5 runs of 6, with or
# without two CPU hogs beside, and none was lost with 20 ms. A link that stays congested
# costs one such wait: Zenoh then drops what comes for it at once until its queue
# drains (300 puts to a stopped subscriber in 2 ms after the first; 8 s of 1000 puts a
# second to one that takes 200 blocked the publisher 0.19 s in all with 1 ms and with
# 20 ms, one 20 ms wait the longest; with 200 ms it blocked 0.33 s, one put 200 ms).
HISTORY_WAIT_BEFORE_DROP_US = 200_000  # a rig's or router's history replies: thousands
LIVE_WAIT_BEFORE_DROP_US = 20_000  # a service's estimates: a pass that caught up


def timestamped(conf: zenoh.Config) -> None:
    """The session stamps what it publishes with its hybrid logical clock (Zenoh's
    ``timestamping``): a history is fetched by age, and a sample's age is known."""
    conf.insert_json5("timestamping/enabled", "true")


WAIT_BEFORE_DROP = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"


def holds_bursts(conf: zenoh.Config, wait_us: int = HISTORY_WAIT_BEFORE_DROP_US) -> None:
    """A message that finds its transmit queue full waits ``wait_us`` us for room
    before Zenoh drops it, unless ``conf`` (a ``--zenoh-config`` file) set a wait of its
    own."""
    if conf.get_json(WAIT_BEFORE_DROP) == zenoh.Config().get_json(WAIT_BEFORE_DROP):
        conf.insert_json5(WAIT_BEFORE_DROP, str(wait_us))


def serving(conf: zenoh.Config) -> zenoh.Config:
    """``conf`` as a service member's session needs it: timestamped (its estimates'
    history is fetched by age) and holding a caught-up pass's burst for
    :data:`LIVE_WAIT_BEFORE_DROP_US` us (a slow subscriber costs its publications that
    wait once per congestion, not the history's 200 ms)."""
    timestamped(conf)
    holds_bursts(conf, LIVE_WAIT_BEFORE_DROP_US)
    return conf


def add_arguments(p: argparse.ArgumentParser, listen: list[str], connect: list[str]) -> None:
    """The Zenoh options every command shares, with this command's defaults (which a
    ``--zenoh-config`` file replaces; explicit ``--listen``/``--connect`` override it)."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--listen",
        nargs="*",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoints to listen on (default: {' '.join(listen) or 'tcp/127.0.0.1:0'})",
    )
    g.add_argument(
        "--connect",
        nargs="*",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoints to connect to (default: {' '.join(connect) or 'none'})",
    )
    g.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config")
    p.set_defaults(zenoh_listen_default=listen, zenoh_connect_default=connect)


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The session config of a command: its file if given, else its loopback defaults."""
    if args.zenoh_config:
        return make_config(
            args.listen, args.connect, args.zenoh_config, args.zenoh_listen_default or None
        )
    listen = args.listen if args.listen is not None else args.zenoh_listen_default
    connect = args.connect if args.connect is not None else args.zenoh_connect_default
    return make_config(listen, connect, None)


def endpoints_text(args: argparse.Namespace) -> str:
    """What a command listens on and connects to, for its start-up line."""
    if args.zenoh_config:
        conf = config_from_args(args)
        scouting = conf.get_json("scouting/multicast/enabled")
        return (
            f"{args.zenoh_config}: listen {conf.get_json('listen/endpoints')}, connect "
            f"{conf.get_json('connect/endpoints')}, multicast scouting "
            f"{'on' if scouting == 'true' else 'off'}"
        )
    listen = args.listen if args.listen is not None else args.zenoh_listen_default
    connect = args.connect if args.connect is not None else args.zenoh_connect_default
    return f"listen {' '.join(listen) or 'tcp/127.0.0.1:0'}, connect {' '.join(connect) or '-'}"


CONNECT_CHECK = 3.0  # s: a session that should connect and reached nobody says so


def open_session(conf: zenoh.Config, say: Callable[[str], None] | None = None) -> zenoh.Session:
    """Open a session, turning Zenoh's error into a ValueError the CLI reports.

    Zenoh refuses a TLS or credential mismatch silently (the peer simply never appears);
    with ``say``, a session with connect endpoints that has reached no peer after
    :data:`CONNECT_CHECK` s says so, with the likely causes (checked in the background).
    """
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot open a Zenoh session: {exc}") from None
    endpoints = json.loads(conf.get_json("connect/endpoints") or "[]")
    if say is not None and isinstance(endpoints, list) and endpoints:
        threading.Thread(
            target=_check_connected, args=(session, endpoints, say), daemon=True
        ).start()
    return session


def _check_connected(session: zenoh.Session, endpoints: list[str], say) -> None:
    deadline = time.monotonic() + CONNECT_CHECK
    while time.monotonic() < deadline:
        try:
            if list(session.info.peers_zid()) or list(session.info.routers_zid()):
                return
        except Exception:  # noqa: BLE001 - the session was closed meanwhile
            return
        time.sleep(0.1)
    tls = any(e.startswith(("tls/", "quic/")) for e in endpoints)
    hints = (
        "is the peer listening there with the same scheme (tls/ vs tcp/)? with TLS: does "
        "this side trust its CA (root_ca_certificate), and for mutual TLS have a "
        "certificate of its own? with user/password: are the credentials right?"
        if tls
        else "is a service listening there, and does it expect TLS (tls/) or "
        "credentials (transport/auth/usrpwd)? Zenoh refuses those silently"
    )
    say(f"connected to no peer after {CONNECT_CHECK:g} s at {', '.join(endpoints)}: {hints}")


SETTLE = 0.3  # s after connecting: the peers' declarations are known here by then


def wait_connected(session: zenoh.Session, timeout: float) -> bool:
    """Until a new session reaches a peer or router (at most ``timeout`` s), and a moment
    more: a query or liveliness query sent before the others' declarations arrived here
    goes nowhere. True when connected."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            time.sleep(min(SETTLE, max(0.0, deadline - time.monotonic())))
            return True
        time.sleep(0.02)
    return False


def present_members(session: zenoh.Session, group: str, timeout: float = 1.0) -> set[str]:
    """The names of ``group``'s members whose liveliness tokens are present now (one
    liveliness query: the routers hold every token, so it does not race declarations)."""
    from .ownership import member_from_key, members_keys

    names = set()
    for reply in session.liveliness().get(members_keys(group), timeout=timeout):
        if reply.ok is not None:
            name = member_from_key(group, reply.ok.key_expr)
            if name is not None:
                names.add(name)
    return names


def ask_members(
    session: zenoh.Session,
    group: str,
    every_key: str,
    member_key: Callable[[str], str],
    who: str,
    timeout: float,
    payload: bytes | None = None,
) -> list[dict]:
    """Every member's answer on ``every_key`` (a pattern that matches each member's
    queryable), then each member present by its token that did not answer asked again on
    ``member_key(name)``, until ``timeout`` s in all. ``who``: the answer's field that
    names the member. A fresh session's first query may reach only the queryables whose
    routes it knows already; the retries make "every member" mean every member present."""
    deadline = time.monotonic() + timeout
    expected = present_members(session, group, min(1.0, timeout / 4))
    answers: dict[str, dict] = {}

    def take(got: list[dict]) -> None:
        for answer in got:
            answers[str(answer.get(who))] = answer

    # all the time to the one query: it ends when every member it has a route to has
    # answered (a slow one is waited for; one it missed is asked below)
    take(ask_every_member(session, every_key, deadline - time.monotonic(), payload))
    while (missing := sorted(expected - set(answers))) and time.monotonic() < deadline:
        got = []
        for name in missing:
            left = deadline - time.monotonic()
            if left <= 0:  # (the timeout is for the whole: one that was slow used it)
                break
            got += ask_every_member(session, member_key(name), left, payload)
        take(got)
        if not got:  # (no route to it yet either: a moment, then again)
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
    return [answers[k] for k in sorted(answers)]


def ask_every_member(
    session: zenoh.Session, key: str, timeout: float, payload: bytes | None = None
) -> list[dict]:
    """The JSON object each queryable on ``key`` answered within ``timeout`` s: every
    one of them (``QueryTarget.ALL``, no consolidation, so each member of a group
    answers for itself); an unreadable reply is named on stderr and skipped."""
    import sys

    kwargs = {"payload": payload} if payload is not None else {}
    replies = session.get(
        key,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
        **kwargs,
    )
    out = []
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            answer = json.loads(reply.ok.payload.to_bytes())
        except ValueError as exc:
            print(f"derivscope: unreadable reply from {reply.ok.key_expr}: {exc}", file=sys.stderr)
            continue
        if isinstance(answer, dict):
            out.append(answer)
    return out
