"""A stop flag set by SIGINT or SIGTERM, safe to set from a signal handler."""

from __future__ import annotations

import os
import select
import signal


class StopSignal:
    """Set by SIGINT or SIGTERM, waited on without locks.

    The handler only sets a flag and writes a byte to a pipe (``threading.Event.set()``
    in a handler can deadlock with a thread waiting on that Event); ``wait`` selects on
    the pipe. Duck-compatible with the ``is_set``/``wait`` of ``threading.Event``.
    """

    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._set = False

    def install(self) -> StopSignal:
        signal.signal(signal.SIGINT, self._handler)
        signal.signal(signal.SIGTERM, self._handler)
        return self

    def _handler(self, signum, frame) -> None:  # noqa: ARG002
        self._set = True
        try:
            os.write(self._w, b"x")
        except OSError:  # the pipe is full: it is set anyway
            pass

    def set(self) -> None:
        self._handler(None, None)

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        """Block until set (or ``timeout`` s); returns whether it is set."""
        if not self._set:
            select.select([self._r], [], [], timeout)
        return self._set


_INSTALLED: StopSignal | None = None


def stop_signal() -> StopSignal:
    """The process's one :class:`StopSignal`, installed on first use (the CLI installs it
    before a command imports anything heavy, so a signal during start-up is not lost:
    the command sees it set and ends at once, cleanly)."""
    global _INSTALLED
    if _INSTALLED is None:
        _INSTALLED = StopSignal().install()
    return _INSTALLED
