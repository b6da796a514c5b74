"""The service's stderr log, written by its own thread: logging never blocks the caller.

A pipe nobody reads (``derivscope serve 2>&1 | less``, paused; a supervisor that only
reads at the end) fills after 64 kB, and a ``print`` to it then blocks forever: a worker
that printed a warning would stop serving every rig. Lines go through a bounded queue
instead; when it is full a line is dropped and counted, and the next line that gets
through says how many were lost.
"""

from __future__ import annotations

import queue
import sys
import threading
from typing import TextIO

_STOP = object()


class LineLog:
    """``log(line)``: queue one line for ``stream`` (stderr by default); never blocks."""

    def __init__(self, stream: TextIO | None = None, capacity: int = 2000) -> None:
        self.stream = stream
        self.dropped = 0  # lines lost because the stream did not keep up
        self._reported = 0
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._write, name="derivscope-log", daemon=True)
        self._thread.start()

    def __call__(self, line: str) -> None:
        try:
            self._queue.put_nowait(line)
        except queue.Full:
            self.dropped += 1

    def _write(self) -> None:
        while True:
            line = self._queue.get()
            if line is _STOP:
                return
            stream = self.stream or sys.stderr
            try:
                if self.dropped > self._reported:
                    lost, self._reported = self.dropped - self._reported, self.dropped
                    stream.write(f"({lost} log lines dropped: stderr was not read)\n")
                stream.write(f"{line}\n")
                stream.flush()
            except (OSError, ValueError):  # a closed stream: nothing more to say
                return

    def close(self, timeout: float = 2.0) -> None:
        """Write what is queued, waiting at most ``timeout`` s (a stuck stream is left)."""
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            return
        self._thread.join(timeout)
