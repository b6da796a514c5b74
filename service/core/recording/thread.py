"""A :class:`~.rerun_writer.RerunRecorder` on its own thread, behind a bounded inbox.

The recording of `demo`, where the service, the rig and the recording share one
process: it starts at once (the recording process's child needs seconds to import
Rerun and the estimators before it records, which a short demo would wait for), and
the worker only appends to the inbox. ``serve`` records in
:class:`~.process.RecorderProcess`, off the worker's GIL.
"""

from __future__ import annotations

import sys
import threading
from collections import deque

import numpy as np

from ..segment import BatchResult
from .interface import LogLevel, RecordingContext, RecordingStats
from .rerun_writer import RerunRecorder

POLL = 0.05  # wall s between the recording thread's turns


class RecorderThread(RecordingContext):
    """The service calls ``add``/``add_metrics``/``warn`` (each only appends to the
    inbox); the thread does the packing, the buffering and the Rerun calls. When the
    inbox is full, the item is dropped and counted in ``dropped`` (the recording loses
    it; Zenoh does not)."""

    def __init__(self, recorder: RerunRecorder, max_items: int = 20_000) -> None:
        self.recorder = recorder
        self.max_items = max_items
        self.dropped = 0
        self.errors = 0
        self._inbox: deque = deque()
        self._wake = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="derivscope-recorder", daemon=True)
        self._thread.start()

    @property
    def rigs(self) -> list[str]:
        return self.recorder.rigs

    @property
    def rigs_recorded(self) -> int:
        return len(self.recorder.rigs)

    def stats(self) -> RecordingStats:
        return RecordingStats(self.dropped, self.rigs_recorded)

    def _put(self, item: tuple) -> None:
        with self._wake:
            if len(self._inbox) >= self.max_items:
                self.dropped += 1
                return
            self._inbox.append(item)
            if len(self._inbox) == self.max_items // 2:  # else it wakes on its own timer
                self._wake.notify()

    def add(self, res: BatchResult) -> None:
        self._put(("add", res))

    def add_metrics(
        self, rig: str, t: float, table: np.ndarray, primary: str | None, methods=None
    ) -> None:
        self._put(("add_metrics", rig, t, table, primary, methods))

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        self._put(("add_loop_figures", rig, t, loop))

    def set_methods(self, names: list[str]) -> None:
        self._put(("set_methods", list(names)))

    def warn(
        self, rig: str | None, t: float | None, text: str, level: LogLevel = LogLevel.WARN
    ) -> None:
        self._put(("warn", rig, t, text, level))

    def _run(self) -> None:
        while True:
            with self._wake:
                if not self._closing:  # wake every POLL s, not per item: the service's
                    self._wake.wait(POLL)  # worker is never made to hand over the GIL
                items = list(self._inbox)
                self._inbox.clear()
                closing = self._closing
            for name, *args in items:
                try:
                    getattr(self.recorder, name)(*args)
                except Exception as exc:  # noqa: BLE001 - the recorder must keep going
                    self.errors += 1
                    if self.errors <= 5:
                        print(f"derivscope: recording error: {exc!r}", file=sys.stderr)
            if closing and not self._inbox:
                return

    def close(self, timeout: float = 20.0) -> None:
        """Record what is queued, then close the recording (the .rrd gets its footer).
        A thread still busy after ``timeout`` s keeps the recording (closing it beside
        the thread would race it); that is said on stderr."""
        with self._wake:
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():  # pragma: no cover - a wedged recording
            print("derivscope: the recording thread did not finish: left open", file=sys.stderr)
            return
        self.recorder.close()
