"""The recording process's yield points: a fanned-out item reaches every recorder with a
yield between two (none before the first or after the last), also past one that raises;
the Foxglove recorder yields between the slices of a hand-over's samples, not after the
last."""

from __future__ import annotations

import pytest

from service.core.recording.fanout import Fanout


class _Recorder:
    def __init__(self, name: str, calls: list, fail: bool = False) -> None:
        self.name, self.calls, self.fail = name, calls, fail

    def add_metrics(self, *args) -> None:
        self.calls.append((self.name, args))
        if self.fail:
            raise ValueError(f"{self.name} failed")


def test_an_item_goes_to_every_recorder_with_a_yield_between_two():
    calls: list = []
    recs = [_Recorder(n, calls) for n in ("rerun", "foxglove", "third")]
    fan = Fanout(recs, pace=lambda: calls.append("yield"))
    fan.add_metrics("rig0", 1.5)
    assert calls == [
        ("rerun", ("rig0", 1.5)),
        "yield",
        ("foxglove", ("rig0", 1.5)),
        "yield",
        ("third", ("rig0", 1.5)),
    ]


def test_a_recorder_that_raises_keeps_the_item_and_the_yields_from_none():
    calls: list = []
    recs = [_Recorder("rerun", calls, fail=True), _Recorder("foxglove", calls)]
    fan = Fanout(recs, pace=lambda: calls.append("yield"))
    with pytest.raises(ValueError, match="rerun failed"):
        fan.add_metrics("rig0", 2.0)
    assert calls == [("rerun", ("rig0", 2.0)), "yield", ("foxglove", ("rig0", 2.0))]


def test_one_recorder_is_not_paced():
    calls: list = []
    Fanout([_Recorder("rerun", calls)], pace=lambda: calls.append("yield")).add_metrics("r", 0.0)
    assert calls == [("rerun", ("r", 0.0))]
