"""Rendezvous ownership of rigs in a service group: every member computes the same
owner, the rigs spread over the members, a change moves only the rigs it must."""

from __future__ import annotations

from collections import Counter

from service.core import ownership

RIGS = [f"rig{i}" for i in range(300)]


def test_the_owner_is_one_of_the_members_and_the_same_for_every_member():
    members = {"a", "b", "c"}
    views = [ownership.Membership("g", m) for m in sorted(members)]
    for v in views:
        v.set_members(members)
    for rig in RIGS:
        owner = ownership.owner(members, rig)
        assert owner in members
        assert [v.owns(rig) for v in views] == [v.name == owner for v in views]


def test_the_score_is_stable_across_processes():
    # BLAKE2b, not Python's salted hash(): a fixed value every run and machine
    assert ownership.score("a", "rig0") == int.from_bytes(
        __import__("hashlib").blake2b(b"a\0rig0", digest_size=8).digest(), "big"
    )
    assert ownership.owner({"a"}, "rig0") == "a" and ownership.owner(set(), "rig0") is None


def test_rigs_spread_over_the_members():
    members = {f"m{i}" for i in range(3)}
    share = Counter(ownership.owner(members, r) for r in RIGS)
    assert set(share) == members
    assert all(60 <= n <= 140 for n in share.values()), share  # 100 each expected


def test_a_member_leaving_moves_only_its_rigs_and_a_member_joining_takes_only_its_share():
    before = {"a", "b", "c"}
    after_leave = {"a", "b"}
    for rig in RIGS:
        old, new = ownership.owner(before, rig), ownership.owner(after_leave, rig)
        if old != "c":
            assert new == old  # nothing else moves
    after_join = before | {"d"}
    moved = [r for r in RIGS if ownership.owner(after_join, r) != ownership.owner(before, r)]
    assert moved and all(ownership.owner(after_join, r) == "d" for r in moved)
    assert 40 <= len(moved) <= 110  # about a quarter of 300


def test_membership_changes_replace_the_view_whole():
    m = ownership.Membership("g", "a")
    assert m.owns("rig0") and m.members == {"a"}  # alone, it owns everything
    old, new = m.change("b", True)
    assert old == {"a"} and new == {"a", "b"}
    owned = {r for r in RIGS if m.owns(r)}
    assert owned == {r for r in RIGS if ownership.owner({"a", "b"}, r) == "a"}
    assert m.change("b", True) == (new, new)  # no change: the same view
    m.change("a", False)  # its own token is never removed from its view
    assert "a" in m.members
    m.change("b", False)
    assert all(m.owns(r) for r in RIGS)


def test_member_keys():
    key = ownership.member_key("lab", "svc-1")
    assert key == "derivscope/service/lab/member/svc-1"
    assert ownership.member_from_key("lab", key) == "svc-1"
    assert ownership.member_from_key("lab", key + "/status") is None
    assert ownership.member_from_key("other", key) is None
