"""A group member proves it is alive by answering, not by a token alone.

Any peer can declare a liveliness token under ``derivscope/service/<group>/member/``;
were every token a member, fifty ghost tokens would take every rig away from the real
members and no one would estimate them. A token counts for ownership only once its
member has answered its status query (``.../member/<name>/status``) with its own name;
until then it is asked again, at growing intervals, while its token stays. A token that
goes takes its member out at once (a member killed is replaced within a lease).
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable

import orjson
import zenoh

from ..core import messages

ANSWER_TIMEOUT = 1.0  # s a member has to answer one status query
FIRST_RETRY = 0.25  # s before a token that did not answer is asked again ...
LAST_RETRY = 5.0  # ... doubling up to this
MAX_TOKENS = 1024  # unanswered tokens followed at once; more are counted, not asked


class MemberCheck:
    """Verifies the members whose tokens appear: ``admit(name)`` is called (on its own
    thread) once a member answered as itself, ``expel(name)`` when the token of an
    admitted member goes. ``unverified`` counts the tokens that never answered."""

    def __init__(
        self,
        session: zenoh.Session,
        group: str,
        admit: Callable[[str], None],
        expel: Callable[[str], None],
        log: Callable[[str], None],
    ) -> None:
        self.session = session
        self.group = group
        self._admit, self._expel, self.log = admit, expel, log
        self._lock = threading.Condition()
        self._tokens: set[str] = set()  # members whose token is present
        self._admitted: set[str] = set()
        self._due: list[tuple[float, float, str]] = []  # (when, next retry, name)
        self.unverified = 0  # tokens seen that had not answered when first asked
        self.ignored = 0  # tokens beyond MAX_TOKENS
        self._said: set[str] = set()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="member-check", daemon=True)
        self._thread.start()

    # -- Zenoh's callback threads: hand on, never block -----------------------------
    def token(self, name: str, present: bool) -> None:
        """A member's token came (``present``) or went."""
        with self._lock:
            if not present:
                self._tokens.discard(name)
                if name in self._admitted:
                    self._admitted.discard(name)
                    expel = True
                else:
                    expel = False
            else:
                expel = False
                if name in self._tokens:
                    return
                if len(self._tokens) >= MAX_TOKENS:
                    self.ignored += 1
                    return
                self._tokens.add(name)
                heapq.heappush(self._due, (time.monotonic(), FIRST_RETRY, name))
                self._lock.notify()
        if expel:
            self._expel(name)

    def admitted_now(self, names: set[str]) -> None:
        """Members that answered before we joined (already counted by the caller)."""
        with self._lock:
            self._tokens |= names
            self._admitted |= names

    @property
    def pending(self) -> int:
        """Tokens present whose member has not answered yet."""
        with self._lock:
            return len(self._tokens - self._admitted)

    # -- its own thread ----------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._stop and (not self._due or self._due[0][0] > time.monotonic()):
                    wait = self._due[0][0] - time.monotonic() if self._due else None
                    self._lock.wait(wait)
                if self._stop:
                    return
                _, retry, name = heapq.heappop(self._due)
                if name not in self._tokens or name in self._admitted:
                    continue
            try:
                ok = self._answers(name)
            except Exception as exc:  # noqa: BLE001 - a failed query is "no answer"
                ok = False
                self.log(f"group {self.group}: asking member {name} failed: {exc}")
            with self._lock:
                if name not in self._tokens:
                    continue
                if ok:
                    self._admitted.add(name)
                else:
                    if retry == FIRST_RETRY and name not in self._said:
                        self.unverified += 1
                        if len(self._said) < 20:
                            self._said.add(name)
                            self.log(
                                f"group {self.group}: member token {name!r} has no status "
                                "behind it: not a member until it answers"
                            )
                    nxt = min(LAST_RETRY, 2 * retry)
                    heapq.heappush(self._due, (time.monotonic() + retry, nxt, name))
                    continue
            self._admit(name)

    def _answers(self, name: str) -> bool:
        """Whether ``name``'s status queryable answers as ``name`` of this group."""
        key = messages.status_key(name, self.group)
        for reply in self.session.get(key, timeout=ANSWER_TIMEOUT):
            if reply.ok is None:
                continue
            try:
                st = orjson.loads(reply.ok.payload.to_bytes())
            except orjson.JSONDecodeError:
                continue
            if (
                isinstance(st, dict)
                and st.get("schema") == messages.STATUS_SCHEMA
                and st.get("name") == name
                and st.get("group") == self.group
            ):
                return True
        return False

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify()
        self._thread.join(timeout=2 * ANSWER_TIMEOUT)
