"""The one interface a recording offers the service, and the recording that keeps nothing.

The service calls these from its worker, in the order of its work (estimate, publish,
score, record); none of them may block it. ``commit`` is the hand-over point, once per
worker cycle: a recording that hands its items to another thread or process does it
there, the others do nothing. A recording is a context manager: leaving it closes it
(the .rrd gets its footer).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from ..segment import BatchResult


class LogLevel(StrEnum):
    """The level of a line in a rig's recorded log (Rerun's ``TextLog`` levels)."""

    INFO = "INFO"
    WARN = "WARN"


@dataclass(frozen=True)
class RecordingStats:
    """What a recording says of itself in the service's status."""

    dropped: int = 0  # items handed to it and never recorded (it fell behind)
    rigs: int | None = None  # rigs it has started (None: not known)
    cpu: str | None = None  # the CPU share its process got (SCHED_IDLE, nice 10), if any


@runtime_checkable
class Recording(Protocol):
    """What the service hands a recording (see the module's docstring)."""

    def add(self, res: BatchResult) -> None:
        """A segment's samples, estimates and errors."""

    def add_metrics(
        self, rig: str, t: float, table: np.ndarray, primary: str | None, methods=None
    ) -> None:
        """The rolling ``[MSE, STD]`` table ``(methods, 2 quantities, 2)`` at sample time
        ``t`` (s), against the reference ``primary``."""

    def add_loop_figures(self, rig: str, t: float, loop: dict) -> None:
        """The rig's closed-loop figures at sample time ``t`` (s)."""

    def set_methods(self, names: list[str]) -> None:
        """The methods from now on (kept ones first, in order; new ones last)."""

    def warn(
        self, rig: str | None, t: float | None, text: str, level: LogLevel = LogLevel.WARN
    ) -> None:
        """A line in the rig's log (the service's log when ``rig`` is None)."""

    def commit(self, force: bool = False) -> None:
        """Hand over what was collected (never blocks)."""

    def stats(self) -> RecordingStats:
        """Dropped items, rigs started, CPU share."""

    def close(self) -> None:
        """Record what is left and end the recording."""

    def __enter__(self) -> Recording: ...

    def __exit__(self, *exc) -> None: ...


class RecordingContext:
    """``with recording:`` closes it on the way out (mixed into every recording)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def commit(self, force: bool = False) -> None:
        """Nothing to hand over (a recording in the worker's own thread)."""

    def stats(self) -> RecordingStats:
        return RecordingStats()


class NoRecording(RecordingContext):
    """The recording of a service run without one: every call does nothing."""

    def add(self, res) -> None:
        pass

    def add_metrics(self, rig, t, table, primary, methods=None) -> None:
        pass

    def add_loop_figures(self, rig, t, loop) -> None:
        pass

    def set_methods(self, names) -> None:
        pass

    def warn(self, rig, t, text, level=LogLevel.WARN) -> None:
        pass

    def close(self) -> None:
        pass
