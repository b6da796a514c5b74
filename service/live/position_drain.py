"""The hand-on of the position messages: Zenoh queues them in a bounded channel of its
own (in its threads, without Python), and one thread moves every message waiting there
to the service's intake at once.

A Python callback per message would take the GIL once per message: at 60 rigs, 6000
times a second, each time stopping the worker wherever it gave the GIL up (a put, a
send) until the callback is done. Drained in bursts, the messages that arrived together
cost one hand-over of the GIL (measured side by side at 60 rigs: `service/README.md`).
A message's arrival time is still taken when Python first sees it, as a callback's was.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

CHANNEL_MESSAGES = 1 << 14  # what Zenoh's channel holds (the intake bounds and sheds)


class PositionDrain:
    """Hands every sample of ``handler`` (the receiving end of a subscriber's
    :class:`zenoh.handlers.FifoChannel`) to ``take``, from its own thread, until the
    channel closes (its subscriber undeclared). ``take`` must not raise (it counts its
    own failures)."""

    def __init__(self, handler, take: Callable[[zenoh.Sample], None]) -> None:
        self._handler = handler
        self._take = take
        self._thread = threading.Thread(target=self._run, name="derivscope-positions", daemon=True)

    def start(self) -> PositionDrain:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        """Wait until the thread ends (after the subscriber is undeclared)."""
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        recv, try_recv = self._handler.recv, self._handler.try_recv
        while True:
            try:
                sample = recv()  # (waits without the GIL)
                while sample is not None:  # then all that waits, in one hold of the GIL
                    self._take(sample)
                    sample = try_recv()
            except zenoh.ZError:  # the channel is closed: the subscriber is undeclared
                return
