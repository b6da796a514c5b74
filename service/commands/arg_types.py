"""Argument types that check a value's range once, at parse time (argparse then exits 2
naming the option): ``type=positive(float)``, ``type=at_least(0, int)``, ...

Where a range is already written down (a :class:`~service.core.config.ServiceConfig`
setting, a rig file's key), the type asks that code, so each range is kept in one place.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

MAX_RIGS = 1000  # rigs one `derivscope rig` (or demo) may simulate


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


def port() -> Callable[[str], int]:
    """A TCP port to listen on, 1 .. 65535."""
    return between(1, 65535, int)


def service_setting(name: str, kind: Callable = float) -> Callable[[str], object]:
    """A value of the :class:`~service.core.config.ServiceConfig` field ``name``, checked
    by the configuration's own validation (the range a TOML file's value gets too)."""

    def parse(text: str):
        from ..core.config import ServiceConfig

        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        try:
            ServiceConfig(**{name: value})
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    parse.__name__ = kind.__name__
    return parse


def rig_setting(section: str | None, key: str) -> Callable[[str], float | int]:
    """A rig file's ``[section] key`` (``section`` None: a top-level key) given on the
    command line, checked as the file's value is: same unit, same range."""

    def parse(text: str):
        from plant import rig_file

        integer = key in rig_file.INTEGER_KEYS
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        try:
            return rig_file.checked(section, key, value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def control_period(text: str) -> float | str:
    """``--control-h``: the control period in s, or ``same`` (the controller runs at the
    sampling period ``h``: the coupled experiment)."""
    if text.strip().lower() == "same":
        return "same"
    try:
        float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds or 'same', got {text!r}") from None
    return rig_setting(None, "control_h")(text)


def rig_count_or_file(text: str) -> str:
    """One word of ``--rigs N|FILE ...``: a number of rigs (1 .. :data:`MAX_RIGS`) or a
    rig description file (kept as given)."""
    if text.lstrip("-").isdigit() and not 1 <= int(text) <= MAX_RIGS:
        raise argparse.ArgumentTypeError(f"{text} is out of range: must be in 1 .. {MAX_RIGS}")
    return text


def http_address(text: str) -> str:
    """``[HOST:]PORT`` of an HTTP endpoint (``serve --prometheus``), kept as given."""
    from ..live.prometheus import parse_address

    try:
        parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--prometheus: ")) from None
    return text


def listen_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` a server listens on (host 127.0.0.1 unless given; port 0: any)."""
    host, _, number = text.rpartition(":")
    try:
        port = int(number)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in [0, 65535], got {port}")
    return host.strip("[]") or "127.0.0.1", port


def window_or_auto(text: str) -> float | str:
    """``auto`` or a smoothed reference's window in s (the range the service takes)."""
    if text == "auto":
        return text
    return service_setting("smoothed_window")(text)


class Retired(argparse.Action):
    """An option that was renamed or removed: using it is a usage error (exit 2) whose
    message says what to write instead."""

    def __init__(self, option_strings, dest, message: str, **kwargs) -> None:
        kwargs.update(nargs="*", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.message = message

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # noqa: ARG002
        parser.error(f"{option_string}: {self.message}")


def retire(parser: argparse.ArgumentParser, option: str, message: str) -> None:
    """Refuse ``option`` with ``message`` (e.g. ``"renamed, use --rerun-server"``)."""
    parser.add_argument(option, action=Retired, dest=f"retired_{option}", message=message)
