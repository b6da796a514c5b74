"""Which member of a service group owns which rig: rendezvous hashing over the members
whose liveliness tokens are present.

Every member of group ``G`` declares the token ``derivscope/service/G/member/<name>``
and watches the others'. A rig ``r`` belongs to the member ``m`` with the largest score
``blake2b(m, r)`` (highest random weight): every member computes the same owner from the
same member set without talking, and a change of the set moves only the rigs of the
member that came or went (about 1/N of them).
"""

from __future__ import annotations

import hashlib
import threading

from plant.wire import PREFIX

DEFAULT_GROUP = "derivscope"


def member_key(group: str, name: str) -> str:
    """The liveliness token of member ``name`` (also the root of its status key)."""
    return f"{PREFIX}/service/{group}/member/{name}"


def members_keys(group: str) -> str:
    return f"{PREFIX}/service/{group}/member/*"


def member_from_key(group: str, key: str) -> str | None:
    prefix = f"{PREFIX}/service/{group}/member/"
    key = str(key)
    if not key.startswith(prefix):
        return None
    name = key[len(prefix) :]
    return name if name and "/" not in name else None


def score(member: str, rig: str) -> int:
    """The rendezvous weight of ``rig`` at ``member``: 64 bits of BLAKE2b, the same on
    every machine and Python (``hash()`` is salted per process)."""
    digest = hashlib.blake2b(f"{member}\0{rig}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(members: frozenset[str] | set[str], rig: str) -> str | None:
    """The member that owns ``rig`` (ties, impossible in practice, go to the larger name)."""
    if not members:
        return None
    return max(members, key=lambda m: (score(m, rig), m))


class Membership:
    """This member's view of its group, read by Zenoh's callback threads on every
    sample (``owns``: one dict lookup once a rig was seen) and changed by liveliness.

    The member set and the ownership cache are replaced, never mutated, so a reader
    sees either the old view or the new one, whole; changes take a lock (rare)."""

    def __init__(self, group: str, name: str) -> None:
        self.group = group
        self.name = name
        self.members: frozenset[str] = frozenset({name})
        self._owned: dict[str, bool] = {}
        self._lock = threading.Lock()

    def owns(self, rig: str) -> bool:
        """True when this member owns ``rig`` under the current member set."""
        owned = self._owned
        mine = owned.get(rig)
        if mine is None:
            mine = owner(self.members, rig) == self.name
            if len(owned) < 65536:  # a flood of made-up rig names cannot grow it
                owned[rig] = mine
        return mine

    def set_members(self, members: set[str] | frozenset[str]) -> tuple[frozenset, frozenset]:
        """Replace the member set (this member is always in it); the old and new sets."""
        with self._lock:
            return self._replace(frozenset(members))

    def change(self, member: str, present: bool) -> tuple[frozenset, frozenset]:
        """One token appeared (``present``) or went away; the old and new sets."""
        with self._lock:
            current = self.members | {member} if present else self.members - {member}
            return self._replace(current)

    def _replace(self, members: frozenset[str]) -> tuple[frozenset, frozenset]:
        old, new = self.members, members | {self.name}
        if new != old:
            self.members = new
            self._owned = {}
        return old, new
