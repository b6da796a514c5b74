"""Argument types that check a value's range once, at parse time (argparse then exits 2
naming the option): ``type=positive(float)``, ``type=at_least(0, int)``, ..."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _checked(kind: Callable, ok: Callable[[float], bool], what: str) -> Callable[[str], float]:
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"{text} is out of range: {what}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def positive(kind: Callable = float) -> Callable[[str], float]:
    """A finite value > 0."""
    return _checked(kind, lambda v: v > 0, "must be > 0")


def at_least(low: float, kind: Callable = float) -> Callable[[str], float]:
    """A finite value >= ``low``."""
    return _checked(kind, lambda v: v >= low, f"must be >= {low:g}")


def between(low: float, high: float, kind: Callable = float) -> Callable[[str], float]:
    """A finite value in ``[low, high]``."""
    return _checked(kind, lambda v: low <= v <= high, f"must be in {low:g} .. {high:g}")
