"""Many independent streams through one method: a bank of channels that join, restart
and leave while it runs.

A :class:`ChannelBank` holds one method at one ``h`` for any number of channels (a lab's
rigs, say), each with its own history and its own sample times. :meth:`ChannelBank.update`
takes whatever new samples some of the channels have and runs them in as few calls of
the method's kernel as their steps allow: channels whose new samples have the same steps
(the usual case: rigs on a good clock, one message each) go through one call on a
``(n, channels)`` block. Each channel's estimates are bit for bit what a fresh
single-channel estimator fed that channel's samples alone gives, whatever the other
channels do, because every method's kernel treats its channels independently and keeps
all of a channel's state (including its clock) on a channel axis (:attr:`Estimator.STATE`).
"""

from __future__ import annotations

import copy
from collections.abc import Hashable, Mapping

import numpy as np

from .base import Estimate, Estimator, _breaks
from .history import History
from .registry import create

#: one channel's new samples: positions (m, shape ``(n,)``) and their times (s; None:
#: each ``h`` after the one before)
Block = tuple[np.ndarray, np.ndarray | None]


def take_channels(est: Estimator, idx: np.ndarray) -> Estimator:
    """An estimator like ``est`` holding only the state of its channels ``idx`` (copies)."""
    part = copy.copy(est)
    for name, axis in est.STATE.items():
        value = getattr(est, name)
        if isinstance(value, History):
            setattr(part, name, value.take(idx))
        else:
            setattr(part, name, np.take(value, idx, axis=axis))
    part._channels = len(idx)
    part.restarts, part.last_restart = 0, None
    return part


def put_channels(est: Estimator, idx: np.ndarray, part: Estimator) -> None:
    """Write ``part``'s state (from :func:`take_channels`) back into ``est``'s channels ``idx``."""
    for name, axis in est.STATE.items():
        value, new = getattr(est, name), getattr(part, name)
        if isinstance(value, History):
            value.put(idx, new)
        else:
            where = [slice(None)] * value.ndim
            where[axis] = idx
            value[tuple(where)] = new


def fresh_channels(est: Estimator, count: int) -> Estimator:
    """An estimator like ``est`` with ``count`` channels at a fresh start."""
    part = copy.copy(est)
    part._init_state(count)
    part._channels = count
    part.restarts, part.last_restart = 0, None
    return part


def append_channels(est: Estimator, part: Estimator) -> None:
    """Append ``part``'s channels after ``est``'s."""
    for name, axis in est.STATE.items():
        value, new = getattr(est, name), getattr(part, name)
        if isinstance(value, History):
            setattr(est, name, value.concat(new))
        else:
            setattr(est, name, np.concatenate((value, new), axis=axis))
    est._channels = (est._channels or 0) + part._channels


def _undeclared_state(est: Estimator) -> list[str]:
    """The attributes ``est``'s ``_init_state`` sets that its ``STATE`` does not name
    (state the bank could not gather for a subset of channels)."""
    probe = copy.copy(est)
    before = dict(vars(probe))
    probe._init_state(1)
    set_now = [k for k, v in vars(probe).items() if k not in before or v is not before[k]]
    return sorted(k for k in set_now if k not in est.STATE)


def _channel_of(plan: tuple) -> int:
    return plan[0]


class ChannelBank:
    """One method at one ``h`` (s) over channels named by any hashable key.

    ``join(key)`` adds a channel at a fresh start, ``reset(key)`` starts it afresh (a
    gap, a new run), ``leave(key)`` drops it; ``update({key: (y, t), ...})`` steps the
    channels that have new samples (the others wait) and returns their estimates.
    ``restarts[key]`` and ``last_restart[key]`` count each channel's restarts at a pause
    (or a step its method cannot take), as :class:`Estimator` does for its stream.
    """

    def __init__(self, method: str, h: float, **params) -> None:
        self._est = create(method, h, **params)
        undeclared = _undeclared_state(self._est)
        if undeclared:
            raise ValueError(
                f"method {method!r} keeps state its STATE does not declare: {undeclared}"
            )
        self._est._init_state(0)
        self._est._channels = 0
        self.keys: list[Hashable] = []
        self._index: dict[Hashable, int] = {}
        self._last: list[float | None] = []  # s, each channel's last sample (None: fresh)
        self.restarts: dict[Hashable, int] = {}
        self.last_restart: dict[Hashable, float | None] = {}

    @property
    def estimator(self) -> Estimator:
        """The method as configured (its ``params``, ``delay``, ``h``); not to be stepped."""
        return self._est

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._index

    def join(self, key: Hashable) -> None:
        """A new channel ``key``, at a fresh start."""
        if key in self._index:
            raise ValueError(f"channel {key!r} is already in the bank")
        append_channels(self._est, fresh_channels(self._est, 1))
        self._index[key] = len(self.keys)
        self.keys.append(key)
        self._last.append(None)
        self.restarts[key] = 0
        self.last_restart[key] = None

    def reset(self, key: Hashable) -> None:
        """Channel ``key`` starts afresh on its next sample (its restart count stays)."""
        j = self._index[key]
        put_channels(self._est, np.array([j]), fresh_channels(self._est, 1))
        self._last[j] = None

    def leave(self, key: Hashable) -> None:
        """Drop channel ``key`` and its state."""
        j = self._index.pop(key)
        keep = np.array([i for i in range(len(self.keys)) if i != j], dtype=np.int64)
        part = take_channels(self._est, keep)
        for name in self._est.STATE:
            setattr(self._est, name, getattr(part, name))
        self._est._channels = len(keep)
        del self.keys[j], self._last[j]
        del self.restarts[key], self.last_restart[key]
        self._index = {k: i for i, k in enumerate(self.keys)}

    def update(
        self, blocks: Mapping[Hashable, Block], steps_cache: dict | None = None
    ) -> dict[Hashable, Estimate]:
        """Step each channel of ``blocks`` on its new samples; their estimates by key.

        Every block is checked (shape, times after the channel's last) before any state
        changes: a ValueError names the channel and changes nothing. ``steps_cache``
        (a dict kept for one set of blocks) lets the banks of other methods fed the same
        blocks reuse the steps computed here, where their clock rules are the same."""
        est = self._est
        rules = (est.h, est.max_step, est.uniform_steps)
        index, lasts = self._index, self._last
        cache = {} if steps_cache is None else steps_cache
        plans = []  # (channel, key, y, t, (steps, breaks, last, pattern))
        groups: dict[bytes, list] = {}  # the plain plans by their steps
        others = []  # the empty and the restarting ones
        for key, (y, t) in blocks.items():
            j = index.get(key)
            if j is None:
                raise ValueError(f"channel {key!r} is not in the bank (join it first)")
            col = y if type(y) is np.ndarray and y.dtype == np.float64 else np.asarray(y, float)
            if col.ndim != 1:
                raise ValueError(f"channel {key!r}: y must have shape (n,), got {col.shape}")
            which = (id(y), id(t), lasts[j], rules)
            known = cache.get(which)
            if known is None:
                try:
                    steps, breaks, last = est._steps_after(col.shape[0], t, lasts[j])
                except ValueError as exc:
                    raise ValueError(f"channel {key!r}: {exc}") from None
                known = cache[which] = (steps, breaks, last, steps.tobytes())
            plan = (j, key, col, t, known)
            plans.append(plan)
            if known[1] or not col.shape[0]:
                others.append(plan)
            else:
                group = groups.get(known[3])
                if group is None:
                    groups[known[3]] = [plan]
                else:
                    group.append(plan)
        if len(plans) == 1 and not others:
            return self._one(plans[0])  # (one rig's block: no grouping)
        for plan in plans:  # (every block is good: the state may change now)
            lasts[plan[0]] = plan[4][2]
        out: dict[Hashable, Estimate] = {}
        for j, key, col, t, known in others:
            if not col.shape[0]:
                empty = np.empty(0)
                out[key] = Estimate(empty, empty.copy(), empty.copy())
            else:
                out[key] = self._restarting(key, j, col, t, known[0])
        channels = len(self.keys)
        for group in groups.values():
            group.sort(key=_channel_of)  # (in channel order: all of them, in place)
            idx = np.array([p[0] for p in group], dtype=np.int64)
            y2 = np.stack([p[2] for p in group], axis=1)
            steps = group[0][4][0]
            if len(idx) == channels and idx[-1] == channels - 1:
                p, v, a = est._step(y2, steps)  # every channel, in order: in place
            else:
                part = take_channels(est, idx)
                p, v, a = part._step(y2, steps)
                put_channels(est, idx, part)
            # each channel's row contiguous (what an encoder writes without a copy)
            p, v, a = (np.ascontiguousarray(x.T) for x in (p, v, a))
            for i, plan in enumerate(group):
                out[plan[1]] = Estimate(p[i], v[i], a[i])
        return out

    def _one(self, plan: tuple) -> dict[Hashable, Estimate]:
        """One channel's block, stepped without a pause in it."""
        j, key, col, _, (steps, _, last, _) = plan
        self._last[j] = last
        y2 = np.ascontiguousarray(col[:, None])
        if len(self.keys) == 1:
            p, v, a = self._est._step(y2, steps)
        else:
            idx = np.array([j])
            part = take_channels(self._est, idx)
            p, v, a = part._step(y2, steps)
            put_channels(self._est, idx, part)
        return {key: Estimate(p[:, 0], v[:, 0], a[:, 0])}

    def _restarting(self, key, j, col, t, steps) -> Estimate:
        """Channel ``j`` alone, restarted where its steps say (its count kept)."""
        idx = np.array([j])
        part = take_channels(self._est, idx)
        steps = steps.copy()  # (restarting marks them; another bank may share them)
        p, v, a = part._step_restarting(col[:, None].copy(), steps, _breaks(steps, part), t)
        put_channels(self._est, idx, part)
        self.restarts[key] += part.restarts
        self.last_restart[key] = part.last_restart
        return Estimate(p[:, 0], v[:, 0], a[:, 0])
