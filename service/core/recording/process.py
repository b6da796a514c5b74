"""The recorders (:class:`~.rerun_writer.RerunRecorder`, a
:class:`~.foxglove_writer.FoxgloveRecorder`, or both) in a child process, so their work
never holds the service's GIL.

The service's calls only collect items; ``commit()`` (once per worker cycle) hands them
over as one message, pickled and written to a pipe by a feeder thread, so a full pipe
never blocks the worker. What is in flight is bounded (:data:`MAX_IN_FLIGHT` bytes,
``max_cycles`` hand-overs): past it a cycle's items are dropped and counted (the
recording loses them; Zenoh does not). The child ignores SIGINT/SIGTERM (its owner
closes it); it ends the recording (footer included) when told to, when the pipe closes
and when its parent is gone. Nothing the child needs is a named resource its parent
removes on exit: a parent that stops at once leaves a child that ends quietly.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from ..segment import BatchResult
from .handover import Segment, merge, pack
from .interface import LogLevel, RecordingContext, RecordingStats
from .sinks import has_rerun_sink, with_default_sink
from .yielding import yield_cpu

POLL = 0.05  # wall s between hand-overs: each wakes the feeder thread and the child
MAX_IN_FLIGHT = 64 << 20  # bytes handed to the recording process and not yet recorded
SYNC_INTERVAL = 0.5  # s between waits for Rerun's writer to catch up (recording process)
SYNC_TIMEOUT = 10.0  # s, the longest such wait
NICE = 10  # the recording process's niceness: --recording-cpu fair, or no SCHED_IDLE
_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


class _Feeder:
    """Writes hand-overs ``(size, items)`` to the child's pipe from its own thread, in
    order; after :meth:`finish`, the end mark ``(0, None)``. A pipe the child closed
    (it ended) drops the rest, counted in ``lost``."""

    def __init__(self, conn) -> None:
        self._conn = conn
        self._queue: deque = deque()
        self._wake = threading.Condition()
        self._finishing = False
        self.lost = 0  # items not delivered: the child was gone
        self.broken = False
        self._thread = threading.Thread(target=self._run, name="derivscope-handover", daemon=True)
        self._thread.start()

    def put(self, size: int, items: list[tuple]) -> None:
        with self._wake:
            self._queue.append((size, items))
            self._wake.notify()

    def finish(self) -> None:
        """Write what is queued, then the end mark, then stop (returns at once)."""
        with self._wake:
            self._finishing = True
            self._wake.notify()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._queue and not self._finishing:
                    self._wake.wait()
                msg = self._queue.popleft() if self._queue else (0, None)
            if self.broken:
                self.lost += len(msg[1] or ())
            else:
                try:
                    self._conn.send(msg)
                except (OSError, ValueError):  # the child ended (or the pipe is closed)
                    self.broken = True
                    self.lost += len(msg[1] or ())
            if msg[1] is None:
                return


class _Child:
    """The child process and what its owner shares with it; :meth:`end` finishes the
    recording (also for an owner that never closed it: see :class:`RecorderProcess`)."""

    def __init__(self, ctx, args: tuple) -> None:
        reader, self.conn = ctx.Pipe(duplex=False)
        self.consumed = ctx.Value("q", 0, lock=False)  # bytes the child has recorded
        self.done = ctx.Value("q", 0, lock=False)  # hand-overs the child has recorded
        self.rigs = ctx.Value("i", 0, lock=False)  # rigs the recording has started
        self.cpu = ctx.Array("c", 32, lock=False)  # what the child got of the CPU
        shared = (reader, self.consumed, self.done, self.rigs, self.cpu)
        self.proc = ctx.Process(
            target=_recorder_main, args=(*shared, *args), name="derivscope-recorder"
        )
        with _signals_blocked():  # the child is born deaf to them (its owner stops it)
            self.proc.start()
        reader.close()  # the child's end: a pipe only it holds reads EOF once we are gone
        self.feeder = _Feeder(self.conn)
        self.timeout = 30.0  # s without progress after which an ending child is killed

    def end(self) -> None:
        """The end mark after what is queued; wait while the child records the rest, at
        nice :data:`NICE` instead of ``SCHED_IDLE`` (this live path has stopped; another
        on the machine still comes first, but no longer starves the ending)."""
        self.feeder.finish()
        last, since = self.consumed.value, time.monotonic()
        shared = False
        while self.proc.is_alive():
            if not shared and self.cpu.value:  # (once the child has set its own share)
                _share_cpu_again(self.proc.pid)
                shared = True
            self.proc.join(0.2)
            if self.consumed.value != last:
                last, since = self.consumed.value, time.monotonic()
            elif time.monotonic() - since > self.timeout:  # pragma: no cover - wedged
                self.proc.kill()
                self.proc.join(5)
        self.feeder.join(5)
        self.conn.close()


@contextlib.contextmanager
def _signals_blocked():
    """SIGINT and SIGTERM held back in this thread (delivered on the way out); a process
    started meanwhile inherits the mask, so a Ctrl-C while it boots cannot reach it."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - not POSIX
        yield
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()  # (started later, it would unblock them on its way)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class RecorderProcess(RecordingContext):
    """A :class:`~.rerun_writer.RerunRecorder` in a child process (see the module's
    docstring). ``sinks`` are :func:`~.rerun_writer.open_recording`'s keywords,
    ``foxglove`` :class:`~.foxglove_writer.FoxgloveSinks`' (given alone, no Rerun
    recording is made); the child's lines start with ``log_as`` (None: it says only
    its errors). Closing it, also at once after starting it, ends the recording; one its
    owner never closed is closed when it is collected or, at the latest, when the
    interpreter exits (before multiprocessing joins its children)."""

    def __init__(
        self,
        sinks: dict,
        method_names: list[str],
        log_interval: float,
        record_rate: float | None = None,
        live_window: float | None = None,
        max_cycles: int = 4096,
        cpu: str = "idle",
        log_as: str | None = "derivscope serve",
        max_in_flight: int = MAX_IN_FLIGHT,
        foxglove: dict | None = None,
    ) -> None:
        import multiprocessing as mp
        from multiprocessing import util

        if foxglove and not has_rerun_sink(sinks):
            sinks, note = None, None  # Foxglove alone: no Rerun recording, no default file
        else:
            sinks, note = with_default_sink(dict(sinks))
        self.path = Path(sinks["rrd"]) if sinks and sinks.get("rrd") else None  # the .rrd
        self.max_cycles = max_cycles
        self.max_in_flight = max_in_flight
        self._refused = 0  # items not handed over: the recording was behind
        self._sent = 0  # bytes handed over
        self._handed = 0  # hand-overs handed over
        self._pending: list[tuple] = []
        self._methods = list(method_names)
        self._last_commit = -np.inf
        args = (sinks, note, self._methods, log_interval, record_rate, live_window, cpu, log_as)
        args = (*args, foxglove)
        self._child = _Child(mp.get_context("spawn"), args)
        self._closer = util.Finalize(self, self._child.end, exitpriority=10)

    @property
    def pid(self) -> int | None:
        """The recording process's pid."""
        return self._child.proc.pid

    @property
    def cpu(self) -> str | None:
        """The recording process's CPU share as it got it (``SCHED_IDLE``, ``nice 10``;
        None until it has started)."""
        return self._child.cpu.value.decode() or None

    @property
    def rigs_recorded(self) -> int:
        """How many rigs the recording process has started so far."""
        return self._child.rigs.value

    @property
    def dropped(self) -> int:
        """Items handed to this recording and never recorded (it fell behind or ended)."""
        return self._refused + self._child.feeder.lost

    def stats(self) -> RecordingStats:
        return RecordingStats(self.dropped, self.rigs_recorded, self.cpu)

    def add(self, res: BatchResult) -> None:
        self._pending.append(("add_segment", pack(res, self._methods)))

    def add_metrics(
        self, rig: str, t: float, table: np.ndarray, primary: str | None, methods=None
    ) -> None:
        self._pending.append(("add_metrics", rig, t, table, primary, methods))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        self._pending.append(("add_loop_figures", rig, t, loop))

    def set_methods(self, names: list[str]) -> None:
        """The methods from now on: what was packed before leaves first (never merged
        with what comes after, whose layout differs)."""
        new = [n for n in names if n not in self._methods]
        if not new:
            return
        self.commit(force=True)
        self._methods = self._methods + new
        self._pending.append(("set_methods", list(names)))

    def warn(
        self, rig: str | None, t: float | None, text: str, level: LogLevel = LogLevel.WARN
    ) -> None:
        self._pending.append(("warn", rig, t, text, level))

    def commit(self, force: bool = False) -> None:
        """Hand the items collected so far to the recording process, at most every
        :data:`POLL` s (each hand-over wakes the feeder thread: doing it per message
        would make the worker share the GIL a thousand times a second). Never blocks."""
        if not self._pending:
            return
        now = time.monotonic()
        if not force and now - self._last_commit < POLL and len(self._pending) < 1024:
            return
        self._last_commit = now
        items, self._pending = merge(self._pending), []
        size = _nbytes(items)
        child = self._child
        behind = self._sent - child.consumed.value + size > self.max_in_flight
        behind = behind or self._handed - child.done.value >= self.max_cycles
        if behind or child.feeder.broken or not self._closer.still_active():
            self._refused += len(items)  # behind (its memory stays bounded), ended or closed
            return
        child.feeder.put(size, items)
        self._sent += size
        self._handed += 1

    def close(self, timeout: float = 30.0) -> None:
        """Send what is left, then let the child end the recording and wait for it (it
        is killed after ``timeout`` s without progress)."""
        if self._closer.still_active():
            self.commit(force=True)
            self._child.timeout = timeout
            self._closer()  # (once: a second close does nothing)


def _nbytes(items: list[tuple]) -> int:
    """The payload of a hand-over: its arrays' bytes (plus a little per item)."""

    def size(a) -> int:
        if isinstance(a, Segment):
            return a.block.nbytes
        return a.nbytes if isinstance(a, np.ndarray) else 0

    return sum(64 + sum(size(a) for a in it) for it in items)


def _yield_cpu(share: str = "idle") -> str:
    """Put this process below the live path on the CPU; returns what it got.

    Each of its threads is set, those the imports started too (Rerun's runtime; threads
    started later inherit it): ``idle``, ``SCHED_IDLE`` where the OS has it, else nice
    :data:`NICE`; ``fair``, nice :data:`NICE`.

    Nice alone is not enough on Linux's EEVDF scheduler (6.6 and later): a running
    nice-10 task keeps its core for up to its time slice (1.4 ms on 2 cores) before a
    woken live-path thread gets it, and every hand-over starts such a burst of Rerun
    work; an idle-policy task is preempted at once. The cost: with no CPU to spare the
    recording gets almost none, falls behind and the hand-overs past
    :data:`MAX_IN_FLIGHT` are dropped and counted (``recording.dropped``)."""
    threads = _thread_ids("self")  # (none: not Linux, the process as a whole below)
    if share == "idle" and threads and hasattr(os, "SCHED_IDLE"):
        try:
            for tid in threads:
                with contextlib.suppress(ProcessLookupError):  # (a thread that just ended)
                    os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:  # not allowed: nice, below
            pass
    for tid in threads:  # (Linux: nice is per thread)
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, NICE)
    if not threads:
        with contextlib.suppress(OSError):
            os.nice(NICE)
    return f"nice {NICE}"


def _thread_ids(pid: int | str) -> list[int]:
    """The threads of process ``pid`` (``"self"``: this one); [] where ``/proc`` does not
    list them (not Linux, or the process is gone)."""
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _share_cpu_again(pid: int) -> None:
    """Every thread of process ``pid`` to the normal policy at nice :data:`NICE` (threads
    it starts later inherit it): at ``SCHED_IDLE`` an ending recording waits for every
    other task of a busy machine, and is killed once it made no progress for its
    timeout. Where the OS does not allow it (an unprivileged user with no
    ``RLIMIT_NICE`` may not leave ``SCHED_IDLE``), the child ends at its own share."""
    for tid in _thread_ids(pid):
        with contextlib.suppress(OSError):  # (a thread that just ended; not allowed)
            os.setpriority(os.PRIO_PROCESS, tid, NICE)  # (what SCHED_OTHER will run at)
            if hasattr(os, "SCHED_OTHER"):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def _recorder_main(
    conn,
    consumed,
    done,
    rigs_recorded,
    got_cpu,
    sinks: dict,
    note: str | None,
    methods: list[str],
    log_interval: float,
    record_rate: float | None,
    live_window: float | None,
    cpu: str,
    log_as: str | None,
    foxglove: dict | None = None,
) -> None:  # pragma: no cover - runs in the child process (tested end to end)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its owner decides when it stops
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    from ..line_log import LineLog
    from .fanout import open_recorders

    got_cpu.value = _yield_cpu(cpu).encode()  # the recording waits; the live path not
    log = LineLog()  # a pipe nobody reads must not stop the recording
    say = (lambda m: log(f"{log_as}: {m}")) if log_as else (lambda m: None)
    shout = lambda m: log(f"{log_as or 'derivscope'}: {m}")  # noqa: E731
    if note:
        say(note)
    settings = (methods, log_interval, record_rate, live_window)
    try:
        recorder, sync = open_recorders(sinks, foxglove, settings, say, yield_cpu)
    except Exception as exc:  # noqa: BLE001 - a sink that cannot open: said, not raised
        shout(f"the recording could not start: {exc}")
        log.close()
        return
    try:
        _record(conn, recorder, sync, (consumed, done, rigs_recorded), shout)
    finally:
        recorder.close()
        log.close()


def _record(conn, recorder, sync, counters, shout) -> None:  # pragma: no cover
    """Apply each hand-over to ``recorder`` until the end mark, the pipe's end or the
    parent's death, yielding the CPU after each item (see :mod:`.yielding`);
    ``counters`` (bytes, hand-overs, rigs) tell the parent how far."""
    consumed, done, rigs_recorded = counters
    parent = os.getppid()
    errors = 0
    next_sync = time.monotonic() + SYNC_INTERVAL
    while True:
        try:
            if not conn.poll(1.0):
                if os.getppid() != parent:  # the parent died: keep what we have
                    return
                continue
            size, items = conn.recv()
        except (EOFError, OSError):  # the parent closed the pipe or is gone
            return
        if items is None:
            return
        for name, *args in items:
            try:
                getattr(recorder, name)(*args)
            except Exception as exc:  # noqa: BLE001 - the recording must keep going
                errors += 1
                if errors <= 5:
                    shout(f"recording error: {exc!r}")
            yield_cpu()  # a live-path thread woken meanwhile runs now
        now = time.monotonic()
        if now >= next_sync:  # wait for Rerun's writer: a writer behind the batcher would
            next_sync = now + SYNC_INTERVAL  # queue chunks without bound in this process
            with contextlib.suppress(Exception):
                sync(SYNC_TIMEOUT)
        consumed.value += size
        done.value += 1
        rigs_recorded.value = len(recorder.rigs)
