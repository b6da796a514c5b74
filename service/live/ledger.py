"""The rejection ledger: refused input counted by kind and by rig name, and the warnings
said about it, in the log and in the rig's recorded log, both capped.

Bounded whatever the input: names beyond :data:`MAX_NAMES` share one counter, at most
:data:`WARN_CAP` warnings per (name, kind) and :data:`WARN_CAP_TOTAL` in all are said
(the rest only counted), and every name is printed escaped (:func:`shown`).
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from plant import wire

from ..core.kinds import RejectKind
from ..core.messages import REJECT_KINDS
from ..core.recording.interface import Recording

if TYPE_CHECKING:
    from .rig import Rig

WARN_CAP = 20  # warnings printed per (rig, kind) before they are only counted ...
WARN_CAP_TOTAL = 2000  # ... and in all: new names cannot dodge the cap
MAX_NAMES = 256  # names not served whose rejections are kept apart; the rest are summed
OTHER_NAMES = "(other names)"  # the counter the names beyond MAX_NAMES share
_COUNTED = frozenset(REJECT_KINDS)


def shown(rig: str | None) -> str:
    """A rig name as printed: valid names as they are, anything else escaped (no NUL,
    no right-to-left override reaches a terminal or a log)."""
    if rig is None:
        return "?"
    if wire.RIG_ID.match(rig):
        return rig
    text = ascii(rig)
    if len(text) <= wire.SHOWN_CHARS:
        return text
    return f"{text[: wire.SHOWN_CHARS]}... ({len(rig)} characters)"


class Ledger:
    """Counters of refused input (``rejected``: by kind; ``by_rig``: by kind per name,
    for names whose messages were refused before or without a pipeline) and the
    warnings said. ``counts`` is the service's: a refused message is handled too."""

    def __init__(
        self,
        rigs: Mapping[str, Rig],
        counts: Counter,
        log: Callable[[str], None],
        recording: Recording,
    ) -> None:
        self.rigs = rigs
        self.counts = counts
        self.log = log
        self.recording = recording
        self.rejected: Counter = Counter()
        self.by_rig: dict[str, Counter] = {}
        self._warned: Counter = Counter()
        self._callback_errors = 0  # written by Zenoh's threads
        self._lock = threading.Lock()

    def refuse(self, rig: str | None, kind: RejectKind | str, text: str, n: int = 1) -> None:
        """``n`` messages of ``rig`` handled and refused as ``kind``: counted, said."""
        self.counts["messages_in"] += n
        self.reject(rig, kind, text, n)

    def reject(self, rig: str | None, kind: RejectKind | str, text: str, n: int = 1) -> None:
        """Count ``n`` of ``kind`` against ``rig`` (its name's own counter) and say it."""
        self.rejected[kind] += n
        self.of(rig)[kind] += n
        self.warn(rig, kind, text)

    def note(self, rig: str, kind: RejectKind | str, text: str) -> None:
        """A served rig's warning or rejection (its pipeline counts it per rig): counted
        by kind if it is a rejection kind, and said."""
        if kind in _COUNTED:
            self.rejected[kind] += 1
        self.warn(rig, kind, text)

    def of(self, rig: str | None) -> Counter:
        """The rejection counters of a name: its own for served rigs and the first
        :data:`MAX_NAMES` others, one shared :data:`OTHER_NAMES` entry beyond."""
        name = rig if rig is not None and wire.RIG_ID.match(rig) else "?"
        counters = self.by_rig.get(name)
        if counters is None:
            if name not in self.rigs and len(self.by_rig) >= MAX_NAMES:
                name = OTHER_NAMES
            counters = self.by_rig.setdefault(name, Counter())
        return counters

    def warn(self, rig: str | None, kind: RejectKind | str, text: str) -> None:
        """Say a warning in the log and the rig's recorded log, within the caps."""
        total = self._warned["(all)"] = self._warned["(all)"] + 1
        if total > WARN_CAP_TOTAL:
            if total == WARN_CAP_TOTAL + 1:
                self.log(f"[service] {WARN_CAP_TOTAL} warnings printed: further ones only counted")
            return
        served = self.rigs.get(rig) if rig is not None else None
        key = (rig if served is not None else shown(rig)[:80], kind)
        n = self._warned[key] = self._warned[key] + 1
        if n <= WARN_CAP:
            suffix = " (further ones only counted)" if n == WARN_CAP else ""
            self.log(f"[{shown(rig)}] {kind}: {text}{suffix}")
            if served is not None:
                self.recording.warn(rig, served.pipe.last_t, f"{kind}: {text}")
            else:
                self.recording.warn(None, None, f"{kind}: {text}")

    def callback_failed(self) -> None:
        """A Zenoh callback raised (Zenoh would swallow it): counted (any thread)."""
        with self._lock:
            self._callback_errors += 1

    def callback_errors(self) -> int:
        with self._lock:
            return self._callback_errors
