"""A channel bank gives each channel exactly what a fresh single-channel estimator gives
on that channel's samples, whatever the other channels do: channels join, restart and
leave at random moments, get no samples in some passes, arrive in blocks of any size, on
a perfect clock, a jittered one or with pauses (property-based, every registered method)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import estimators
from estimators.channels import ChannelBank

H = 1e-3  # s
# short windows, so that a few passes fill them and the warmed-up paths run too
PARAMS = {
    "backward": {"H_samples": 7},
    "three_point": {"H_samples": 5},
    "algebraic": {"T_samples": 24},
    "matern_smoother": {"window_samples": 30, "lag_samples": 6},
    "kalman_smoother": {"lag_samples": 6},
}
KEYS = ("a", "b", "c", "d")

# one pass: for each key, an action and a block length
_ACTION = st.sampled_from(["idle", "feed", "feed", "feed", "reset", "leave"])
_PASS = st.lists(st.tuples(_ACTION, st.integers(0, 50)), min_size=len(KEYS), max_size=len(KEYS))
_CLOCK = st.sampled_from(["perfect", "perfect", "jitter", "pauses", "none"])


class _Channel:
    """The reference: a fresh single-channel estimator per run of a channel."""

    def __init__(self, method: str, rng: np.random.Generator, clock: str) -> None:
        self.method, self.rng, self.clock = method, rng, clock
        self.t = float(rng.uniform(0.0, 5.0))  # s, where its samples start
        self.est = _create(method)
        self.restarts = 0  # of its runs before the current one (a reset keeps the count)

    def samples(self, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        steps = np.full(n, H)
        if self.clock == "jitter":
            steps *= 1.0 + self.rng.uniform(-0.3, 0.3, n)
        elif self.clock == "pauses" and n:
            steps[self.rng.integers(0, n)] = 25 * H  # a pause: the method restarts
        t = self.t + np.cumsum(steps)
        self.t = float(t[-1]) if n else self.t
        y = 0.02 * np.sin(2 * np.pi * 1.3 * t) + 1e-5 * self.rng.standard_normal(n)
        return y, (None if self.clock == "none" else t)


def _create(method: str) -> estimators.Estimator:
    return estimators.create(method, H, **PARAMS.get(method, {}))


def _same(got: estimators.Estimate, want: estimators.Estimate, where: str) -> None:
    for q in ("position", "velocity", "acceleration"):
        np.testing.assert_array_equal(getattr(got, q), getattr(want, q), err_msg=f"{where}: {q}")


@pytest.mark.parametrize("method", estimators.METHODS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(passes=st.lists(_PASS, min_size=1, max_size=16), clock=_CLOCK, seed=st.integers(0, 999))
def test_each_channel_is_its_own_single_channel_estimator(method, passes, clock, seed):
    rng = np.random.default_rng(seed)
    bank = ChannelBank(method, H, **PARAMS.get(method, {}))
    refs: dict[str, _Channel] = {}
    for k, p in enumerate(passes):
        blocks, wanted = {}, {}
        for key, (action, n) in zip(KEYS, p, strict=False):
            if action == "leave" and key in refs:
                bank.leave(key)
                del refs[key]
                continue
            if key not in refs:
                bank.join(key)
                refs[key] = _Channel(method, rng, clock)
            ref = refs[key]
            if action == "reset":
                bank.reset(key)
                ref.restarts += ref.est.restarts
                ref.est = _create(method)
            elif action == "feed":
                y, t = ref.samples(n)
                blocks[key] = (y, t)
                wanted[key] = ref.est.update(y, t)
        got = bank.update(blocks)
        assert set(got) == set(blocks)
        for key, want in wanted.items():
            _same(got[key], want, f"pass {k}, channel {key}")
    for key, ref in refs.items():  # each channel's restarts, counted as its own stream
        assert bank.restarts[key] == ref.restarts + ref.est.restarts, key
        if ref.est.restarts:
            assert bank.last_restart[key] == ref.est.last_restart, key


def test_a_channel_with_a_bad_time_is_named_and_nothing_changes():
    bank = ChannelBank("kalman", H)
    bank.join("rig1")
    bank.join("rig2")
    bank.update({"rig1": (np.zeros(3), np.array([1.0, 1.001, 1.002]))})
    with pytest.raises(ValueError, match="rig1"):
        bank.update({"rig2": (np.zeros(2), None), "rig1": (np.zeros(2), np.array([0.5, 0.6]))})
    # rig2 did not move either: its next block is still its first
    ref = estimators.create("kalman", H)
    got = bank.update({"rig2": (np.ones(4), None)})["rig2"]
    _same(got, ref.update(np.ones(4)), "rig2")
    with pytest.raises(ValueError, match="not in the bank"):
        bank.update({"rig3": (np.zeros(1), None)})
    with pytest.raises(ValueError, match="already"):
        bank.join("rig1")


def test_a_method_whose_state_is_not_declared_is_refused_with_its_name():
    class Hidden(estimators.Estimator):
        name = "hidden_state"
        STATE = {"_x": 0}

        def _init_state(self, channels):
            self._x = np.zeros((channels, 1))
            self._secret = np.zeros(channels)

        def _step(self, y, steps):
            return y.copy(), y.copy(), y.copy()

    estimators.register(Hidden)
    try:
        with pytest.raises(ValueError, match=r"hidden_state.*\['_secret'\]"):
            ChannelBank("hidden_state", H)
    finally:
        estimators.unregister("hidden_state")


def test_banks_fed_the_same_blocks_share_their_steps_only_where_their_clock_rules_agree():
    """One steps cache for the banks of four methods, two of which restart at any step
    other than h (wiener_fir, kalman_smoother): each still gives its own estimates."""
    rng = np.random.default_rng(3)
    methods = ("kalman", "backward", "wiener_fir", "kalman_smoother")
    banks = {m: ChannelBank(m, H, **PARAMS.get(m, {})) for m in methods}
    refs = {(m, k): _create(m) for m in methods for k in KEYS}
    for bank in banks.values():
        for k in KEYS:
            bank.join(k)
    clocks = {
        k: _Channel("kalman", rng, c)
        for k, c in zip(KEYS, ("perfect", "jitter", "pauses", "perfect"), strict=True)
    }
    for _ in range(12):
        blocks = {k: clocks[k].samples(int(rng.integers(1, 30))) for k in KEYS}
        cache: dict = {}
        for m, bank in banks.items():
            got = bank.update(blocks, cache)
            for k, (y, t) in blocks.items():
                _same(got[k], refs[m, k].update(y, t), f"{m} {k}")
    assert len(cache) == 2 * len(KEYS)  # (two sets of clock rules per channel)
