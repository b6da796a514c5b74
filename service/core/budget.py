"""What one rig may cost the service: its windows at its sampling period, counted in
samples and bytes before anything is allocated.

A rig's metrics windows hold ``metrics_window / h`` rows of every scored channel, its
smoothed reference ``smoothed_window / h`` samples, each method its own windows (in
samples, whatever ``h``): a tiny ``h`` or a huge window would otherwise cost gigabytes.
A rig whose scoring would exceed :data:`RIG_BYTES` is refused (``budget``, with the
figures); a method whose windows would exceed :data:`METHOD_BYTES` does not run on it
(named in ``unavailable_methods``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import estimators
from estimators.params import ParamKind, resolve

if TYPE_CHECKING:  # (config checks methods against the budget: no import cycle)
    from .config import ServiceConfig

RIG_BYTES = 64 << 20  # the scoring's windows of one rig, at most
METHOD_BYTES = 16 << 20  # one method's windows on one rig, at most
VARIANT_BYTES = 256 << 20  # one variant's windows on every rig it would run on, at most
FLOAT = 8  # bytes
# a window of W samples costs a method about this many W floats per channel: the
# algebraic window's history (4 W) and kernels (3 W), rings of the differences (2 W)
WINDOW_COPIES = 8


def scoring_bytes(config: ServiceConfig, h: float, methods: int) -> int:
    """The metrics windows (rolling errors of every method, quantity and reference, and
    against the smoothed reference) and the smoothed reference's fit at ``h`` (s)."""
    rows = max(1, round(config.metrics_window / h))
    channels = methods * 2 * 2 + methods * 2
    smoothed = 4 * max(1, round(config.smoothed_window / h))
    return FLOAT * (rows * channels + smoothed)


def rig_refusal(config: ServiceConfig, h: float, methods: int) -> str | None:
    """Why a rig at ``h`` (s) cannot be scored within :data:`RIG_BYTES` (None: it can)."""
    need = scoring_bytes(config, h, methods)
    if need <= RIG_BYTES:
        return None
    rows = round(config.metrics_window / h)
    return (
        f"h = {h:g} s: its {config.metrics_window:g} s metrics window would hold {rows} "
        f"samples of {methods} methods ({need / 2**20:.0f} MiB), beyond the per-rig budget "
        f"of {RIG_BYTES / 2**20:.0f} MiB: refused"
    )


def method_bytes(method: str, h: float, params: dict[str, Any]) -> int:
    """About what ``method``'s windows cost on one channel at ``h`` (s), from its
    parameters alone (nothing is built): ``WINDOW_COPIES`` floats per window sample."""
    specs = estimators.param_specs(method)
    given = {k: v for k, v in params.items() if k != "cutoff"}
    resolved = resolve(method, specs, h, given)
    samples = sum(resolved[p.name + "_samples"] for p in specs if p.kind == ParamKind.WINDOW)
    taps = len(resolved.get("weights", ()))  # fitted FIR taps
    return FLOAT * WINDOW_COPIES * (samples + taps)


def method_refusal(method: str, h: float, params: dict[str, Any]) -> str | None:
    """Why ``method`` with ``params`` cannot run within :data:`METHOD_BYTES` at ``h``."""
    try:
        need = method_bytes(method, h, params)
    except ValueError:
        return None  # (bad parameters: said by the estimator itself)
    if need <= METHOD_BYTES:
        return None
    return (
        f"its windows at h = {h:g} s would cost {need / 2**20:.0f} MiB per rig, beyond "
        f"the per-method budget of {METHOD_BYTES / 2**20:.0f} MiB"
    )


def variant_refusal(method: str, params: dict[str, Any], periods: list[float]) -> str | None:
    """Why a variant that would run on rigs at ``periods`` (s, one per rig) costs more
    than :data:`VARIANT_BYTES` in all: its cost on each rig, summed (None: it fits)."""
    try:
        need = sum(method_bytes(method, h, params) for h in periods)
    except ValueError:
        return None  # (bad parameters: said by the configuration's own check)
    if need <= VARIANT_BYTES:
        return None
    return (
        f"on the {len(periods)} rigs served its windows would cost {need / 2**20:.0f} MiB, "
        f"beyond a variant's budget of {VARIANT_BYTES / 2**20:.0f} MiB"
    )
