"""`derivscope view`: open a recording or a live stream with the dashboard.

* native viewer: ``rerun FILE.rrd DASHBOARD.rbl`` or ``rerun --connect URL``;
* web viewer (``--web``): ``rerun --serve-web`` bound to 127.0.0.1 (``--bind`` to change),
  the recording pushed into it over gRPC, the address printed for a browser.

The ``rerun`` launcher in a venv starts the real binary as a child, so every viewer is
started in its own process group and stopped as a group.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import rerun.chunk as rc

from . import blueprint, recording_files
from . import entities as ent
from .ports import free_port


def rerun_executable() -> str:
    """The ``rerun`` CLI next to this interpreter (the venv's), else the one on PATH."""
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    found = shutil.which("rerun")
    if not found:
        raise ValueError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def rigs_in_all(paths: list[Path]) -> list[str]:
    """The rig ids of several recordings (a service group's member files), in order."""
    rigs: list[str] = []
    for p in paths:
        rigs += [r for r in rigs_in(p) if r not in rigs]
    return rigs


def rigs_in(path: str | Path) -> list[str]:
    """The rig ids a recording holds data for (from its entity paths)."""
    return [rig for rig, _ in _rig_entities(path)]


def loop_rigs_in(paths: list[Path]) -> list[str]:
    """The rigs of recordings that carry a position loop (``rig/<rig>/loop/...``)."""
    out: list[str] = []
    for p in paths:
        out += [rig for rig, loop in _rig_entities(p) if loop and rig not in out]
    return out


def _rig_entities(path: str | Path) -> list[tuple[str, bool]]:
    """``(rig, has a loop)`` for each rig a recording holds data for, in order."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such recording")
    try:
        paths = rc.RrdReader(str(path)).store().schema().entity_paths()
    except Exception as exc:  # the reader raises its own error types
        raise ValueError(f"{path}: not a readable Rerun recording ({exc})") from None
    rigs: dict[str, bool] = {}
    for p in paths:
        parts = str(p).strip("/").split("/")
        if len(parts) >= 2 and parts[0] == "rig":
            loop = len(parts) >= 4 and parts[2] == "loop" and parts[3] in ent.LOOP_SIGNALS
            rigs[parts[1]] = rigs.get(parts[1], False) or loop
    return list(rigs.items())


def has_display() -> bool:
    return sys.platform != "linux" or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


def _wait_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ValueError(f"the viewer exited at start (code {proc.returncode})")
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return
        time.sleep(0.1)
    raise ValueError(f"the viewer did not open {host}:{port} within {timeout:g} s")


def stop_group(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """TERM, then KILL, the viewer's whole process group."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


@dataclass
class WebViewer:
    """A running ``rerun --serve-web``: its process and the address for a browser."""

    proc: subprocess.Popen
    url: str  # the page to open
    grpc_url: str  # rerun+http://.../proxy the recording goes to


def web_url(host: str, web_port: int, source_url: str, renderer: str = "webgl") -> str:
    """The page address that opens ``source_url`` (a ``rerun+http`` URL) in the web viewer.

    ``renderer=webgl``: no WebGPU adapter on headless/software-GL machines."""
    q = urllib.parse.urlencode({"url": source_url, "renderer": renderer, "persist": "0"})
    return f"http://{host}:{web_port}/?{q}"


@contextlib.contextmanager
def serve_web(
    recording: str | Path | list[Path] | None = None,
    url: str | None = None,
    bind: str = "127.0.0.1",
    grpc_port: int | None = None,
    web_port: int | None = None,
    live_window: float | None = None,
    timeout: float = 60.0,
) -> Iterator[WebViewer]:
    """Host the web viewer; with ``recording`` (one file, or a group's member files: one
    recording id), push it and the dashboard into it."""
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    web_port = web_port or free_port(host)
    if url is None:
        grpc_port = grpc_port or free_port(host)
        cmd = [
            rerun_executable(),
            "--serve-web",
            "--bind",
            bind,
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
        ]
        source = f"rerun+http://{host}:{grpc_port}/proxy"
    else:
        cmd = [
            rerun_executable(),
            "--serve-web",
            "--bind",
            bind,
            "--web-viewer-port",
            str(web_port),
            url,
        ]
        source = url
    proc = subprocess.Popen(
        cmd,
        start_new_session=True,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        _wait_port(host, web_port, timeout, proc)
        if recording is not None:
            _wait_port(host, grpc_port, timeout, proc)
            files = recording if isinstance(recording, list) else [Path(recording)]
            rigs = rigs_in_all(files)
            stores = rc.RrdReader(str(files[0])).recordings()
            rid = stores[0].recording_id if stores else None  # join the file's own recording
            rec = rr.RecordingStream("derivscope", recording_id=rid, send_properties=False)
            rec.connect_grpc(source, default_blueprint=blueprint.build(rigs, live_window))
            for f in files:
                rec.log_file_from_path(f)
            rec.flush(timeout_sec=timeout)
            rec.disconnect()
        yield WebViewer(proc, web_url(host, web_port, source), source)
    finally:
        stop_group(proc)


_STOP = None  # the caller's signal-safe stop flag (``is_set``/``wait``), see ``main``


def _run_until_stopped(proc: subprocess.Popen) -> int:
    """Until the viewer exits or SIGINT/SIGTERM: the flag the CLI installed before any
    heavy import (a handler that only sets a flag: never ``Event.set()`` in a handler)."""
    stop = _STOP
    if stop is None:  # used as a library: a flag of our own
        flag = {"set": False}
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: flag.__setitem__("set", True))
        while proc.poll() is None and not flag["set"]:
            time.sleep(0.2)
        stop_group(proc)
        return 0
    try:
        while proc.poll() is None and not stop.wait(0.2):
            pass
    finally:
        stop_group(proc)
    return 0


def open_native(recording: list[Path] | None, url: str | None, live_window: float | None) -> int:
    """The native viewer on recordings (with the dashboard) or a serving service."""
    if not has_display():
        raise ValueError(
            "no display available for the native viewer; use `derivscope view --web "
            f"{' '.join(map(str, recording or [])) or url or ''}` and open the printed "
            "address in a browser"
        )
    args = [rerun_executable()]
    with tempfile.TemporaryDirectory() as tmp:
        if recording is not None:
            rbl = blueprint.save(Path(tmp) / "derivscope.rbl", rigs_in_all(recording), live_window)
            args += [*map(str, recording), str(rbl)]
        else:
            args += ["--connect", url]
        proc = subprocess.Popen(args, start_new_session=True)
        return _run_until_stopped(proc)


def _rerun_quiet(*cmd: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a `rerun` CLI command as its own process group (its launcher starts a child)."""
    proc = subprocess.Popen(
        [rerun_executable(), *cmd],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


RRD_MAGIC = b"RRF2"  # how every .rrd file this Rerun writes begins


def readable(path: str | Path, say=lambda m: print(m, file=sys.stderr)) -> Path:
    """``path`` if it verifies, else a repaired copy beside it.

    A recording whose writer was killed (kill -9 of the whole service) has no footer:
    `rerun rrd verify` refuses it, but everything it holds up to the last flush (about a
    second before the kill) can be read and rewritten by `rerun rrd merge`; the copy is
    ``<name>.repaired.rrd`` and is made once.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such recording")
    with path.open("rb") as f:
        head = f.read(len(RRD_MAGIC))
    if head != RRD_MAGIC:  # not a recording at all: nothing to repair
        raise ValueError(f"{path}: not a Rerun recording (it does not start with {RRD_MAGIC!r})")
    if _rerun_quiet("rrd", "verify", str(path)).returncode == 0:
        return path
    fixed = path.with_name(path.stem + ".repaired.rrd")
    if not fixed.is_file() or fixed.stat().st_mtime < path.stat().st_mtime:
        done = _rerun_quiet("rrd", "merge", "--continue-on-error", str(path), "-o", str(fixed))
        if done.returncode != 0 or _rerun_quiet("rrd", "verify", str(fixed)).returncode:
            raise ValueError(f"{path}: damaged and could not be repaired ({done.stderr[-300:]})")
    say(f"{path} did not verify (its writer was killed?): opening the repaired copy {fixed}")
    return fixed


def _save_foxglove_layout(args, files: list[Path] | None) -> int:
    """``view --foxglove-layout FILE.json``: the layout for the recordings' rigs (or
    ``--rigs``) and ``--methods``; a path that cannot be written is a ValueError."""
    from . import foxglove_layout

    rigs = args.rigs or (rigs_in_all(files) if files else ["rig0"])
    loops = loop_rigs_in(files) if files else []
    try:
        path = foxglove_layout.save(args.foxglove_layout, rigs, args.methods, loops)
    except OSError as exc:
        raise ValueError(
            f"--foxglove-layout {args.foxglove_layout}: {exc.strerror or exc}"
        ) from None
    print(f"Foxglove layout for {', '.join(rigs)} ({', '.join(args.methods)}) written to {path}")
    return 0


def main(args) -> int:
    """Entry of `derivscope view` (arguments parsed in service/commands/view.py;
    ``args.stop`` is its signal-safe stop flag)."""
    global _STOP
    _STOP = getattr(args, "stop", None)
    targets = list(args.target or [])
    urls = [t for t in targets if "://" in t]
    if urls and len(targets) > 1:
        raise ValueError("give either recordings (FILE.rrd ...) or one URL")
    files = None
    if targets and not urls:  # a group recording run.rrd opens its member files
        files = [readable(f) for f in recording_files.resolve(targets)]
        if len(files) > 1:
            print(f"opening {len(files)} files as one recording: {' '.join(map(str, files))}")
    if getattr(args, "foxglove_layout", None):
        return _save_foxglove_layout(args, files)
    if args.save_blueprint:
        rigs = rigs_in_all(files) if files else (args.rigs or ["rig0"])
        path = blueprint.save(args.save_blueprint, rigs, args.live_window)
        print(f"blueprint for {', '.join(rigs)} written to {path}")
        return 0
    target = urls[0] if urls else None
    if args.web:
        with serve_web(
            recording=files,
            url=target,
            bind=args.bind,
            web_port=args.web_port,
            live_window=args.live_window,
        ) as web:
            print(f"web viewer: open {web.url} in a browser (Ctrl-C to stop)", flush=True)
            if args.bind not in ("127.0.0.1", "localhost", "::1"):
                print(f"note: bound to {args.bind}: reachable from the network", flush=True)
            return _run_until_stopped(web.proc)
    if not target and not files:
        raise ValueError("give a recording (FILE.rrd), a rerun+http URL, or --web")
    if target:
        return open_native(None, target, args.live_window or blueprint.LIVE_WINDOW)
    return open_native(files, None, args.live_window)
