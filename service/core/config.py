"""Service configuration: which estimators to run with which parameters, and limits.

Given by ``--methods``/``--param`` or a TOML file (``--config``), validated at start.
TOML layout::

    [service]
    name = "derivscope"        # this member's name in its group (unique in the group)
    group = "derivscope"       # services of one group share the rigs (one owner each)
    metrics_window = 5.0       # s, rolling MSE/STD window
    steady_start = 5.0         # s, steady-state metrics from this sample time
    metrics_rate = 10.0        # Hz of sample time, derivscope/rig/<rig>/metrics
    log_interval = 0.1         # s of sample time between Rerun batches (default: 0.1 with
                               # a live viewer, 2 for a file alone: bigger chunks, smaller)
    max_payload = 1048576      # bytes
    max_rigs = 64
    stale_after = 3.0          # s of silence before a rig is "stale" ...
    offline_after = 10.0       # ... and before it is "offline"
    queue_messages = 8192      # bound of the intake queue, messages ...
    queue_bytes = 67108864     # ... and bytes: past either, messages are shed (overload)
    record_rate = 0            # Hz of sample time recorded to Rerun (0: every sample)
    max_gather = 0.16          # s: a busy worker's longest pass interval (0: never gather)
    smoothed_window = 0.02     # s: the zero-phase fit of the smoothed reference (delay W/2)
    history = 2.0              # s of estimates and metrics kept on Zenoh for late listeners

    (no [methods] table: the study's four at the study's settings)
    [methods.backward]         # a method with its parameters ...
    H_samples = 100
    [methods.sm_implicit]      # ... or a named variant of one
    method = "sliding_mode"
    discretization = "implicit"
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

VALIDATION_H = 1e-3  # s: parameters are checked at start against this sampling period
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


@dataclass(frozen=True)
class MethodConfig:
    """One estimator the service runs: its display/key name, registry method and params."""

    name: str
    method: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ServiceConfig:
    name: str = "derivscope"
    group: str = "derivscope"
    methods: tuple[MethodConfig, ...] = ()
    metrics_window: float = 5.0
    steady_start: float = 5.0
    metrics_rate: float = 10.0
    log_interval: float | None = None  # None: 0.1 s with a live sink, 2 s for a file alone
    max_payload: int = 1 << 20
    max_rigs: int = 64
    stale_after: float = 3.0
    offline_after: float = 10.0
    queue_messages: int = 8192
    queue_bytes: int = 64 << 20
    record_rate: float = 0.0
    max_gather: float = 0.16
    smoothed_window: float = 0.02  # s (service.core.smoothed)
    history: float = 2.0  # s of each rig's estimates and metrics kept for late listeners

    def __post_init__(self) -> None:
        if not self.methods:
            import estimators  # here, not at the top: the CLI reads defaults without it

            object.__setattr__(
                self, "methods", tuple(MethodConfig(m, m) for m in estimators.study_methods())
            )
        validate(self)


def _positive(name: str, v: Any, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {v!r}")


LIVE_LOG_INTERVAL = 0.1  # s of sample time: a live viewer sees new data this often
FILE_LOG_INTERVAL = 2.0  # s: a file alone gets bigger chunks (cheaper and smaller)
# s: a file alone gets its figures (rolling metrics, table, bars) a chunk per entity this
# often, not one per update (a chunk costs its schema: 1-2 kB, a bar chart's 2.4 kB)
FILE_FIGURES_INTERVAL = 10.0


def log_interval(cfg: ServiceConfig, live: bool) -> float:
    """The Rerun batch interval: the configured one, else by the kind of sink."""
    if cfg.log_interval is not None:
        return cfg.log_interval
    return LIVE_LOG_INTERVAL if live else FILE_LOG_INTERVAL


def figures_interval(live: bool) -> float:
    """s of sample time a Rerun recording holds its figures before it sends them: with
    every flush when a viewer watches live, every :data:`FILE_FIGURES_INTERVAL` for a
    file alone."""
    return 0.0 if live else FILE_FIGURES_INTERVAL


def validate(cfg: ServiceConfig) -> None:
    """Raise ValueError for the first setting that cannot work."""
    if not _NAME.match(cfg.name):
        raise ValueError(f"service name must match {_NAME.pattern}, got {cfg.name!r}")
    if not _NAME.match(cfg.group):
        raise ValueError(f"group name must match {_NAME.pattern}, got {cfg.group!r}")
    _positive("metrics_window", cfg.metrics_window, 1e-3, 3600)
    _positive("steady_start", cfg.steady_start, 0, 1e9)
    _positive("smoothed_window", cfg.smoothed_window, 1e-4, 10)
    _positive("metrics_rate", cfg.metrics_rate, 0.01, 1000)
    if cfg.log_interval is not None:
        _positive("log_interval", cfg.log_interval, 1e-3, 10)
    _positive("max_payload", cfg.max_payload, 256, 1 << 30)
    _positive("max_rigs", cfg.max_rigs, 1, 100_000)
    _positive("stale_after", cfg.stale_after, 0.01, 3600)
    _positive("offline_after", cfg.offline_after, cfg.stale_after, 86400)
    _positive("queue_messages", cfg.queue_messages, 1, 10_000_000)
    _positive("queue_bytes", cfg.queue_bytes, 1024, 1 << 34)
    _positive("record_rate", cfg.record_rate, 0, 1e6)
    _positive("max_gather", cfg.max_gather, 0, 10)
    _positive("history", cfg.history, 0, 3600)
    import estimators

    from .budget import method_refusal

    seen = set()
    for m in cfg.methods:
        if not _NAME.match(m.name):
            raise ValueError(f"method name must match {_NAME.pattern}, got {m.name!r}")
        if m.name in seen:
            raise ValueError(f"method {m.name!r} is configured twice")
        seen.add(m.name)
        over = method_refusal(m.method, VALIDATION_H, m.params)
        if over is not None:  # (checked before anything is built)
            raise ValueError(f"method {m.name!r}: {over}")
        try:
            estimators.create(m.method, VALIDATION_H, **m.params)
        except ValueError as exc:
            raise ValueError(f"method {m.name!r}: {exc}") from None


def parse_value(text: str) -> Any:
    """A ``--param`` value: TOML literal when it parses (``10``, ``"implicit"``, ``[1,2,3]``),
    else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_params(assignments: list[str], where: str = "") -> dict[str, Any]:
    """``["PARAM=VALUE", ...]`` after a method name -> ``{PARAM: value}`` (values as
    ``--param``'s); ValueError naming the first that is not one."""
    params = {}
    for a in assignments:
        key, sep, value = a.partition("=")
        if not sep or not key:
            raise ValueError(f"{where}expected PARAM=VALUE after the method, got {a!r}")
        params[key] = parse_value(value)
    return params


def with_params(cfg: ServiceConfig, assignments: list[str]) -> ServiceConfig:
    """Apply ``METHOD.PARAM=VALUE`` assignments on top of ``cfg``."""
    methods = {m.name: m for m in cfg.methods}
    for a in assignments:
        key, sep, value = a.partition("=")
        name, dot, param = key.partition(".")
        if not sep or not dot or not param:
            raise ValueError(f"--param wants METHOD.PARAM=VALUE, got {a!r}")
        if name not in methods:
            raise ValueError(f"--param {a!r}: method {name!r} is not configured")
        m = methods[name]
        methods[name] = replace(m, params={**m.params, param: parse_value(value)})
    return replace(cfg, methods=tuple(methods.values()))


def load(
    path: str | Path | None = None,
    methods: list[str] | None = None,
    params: list[str] | None = None,
    **overrides: Any,
) -> ServiceConfig:
    """Config from a TOML file (optional), ``--methods`` selection, then ``--param``s."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"--config {p}: no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"--config {p}: not valid TOML ({exc})") from None
    unknown = set(data) - {"service", "methods"}
    if unknown:
        raise ValueError(f"config: unknown table(s) {sorted(unknown)}; allowed: service, methods")
    svc = dict(data.get("service", {}))
    allowed = {f for f in ServiceConfig.__dataclass_fields__ if f != "methods"}
    bad = set(svc) - allowed
    if bad:
        raise ValueError(
            f"config [service]: unknown key(s) {sorted(bad)}; allowed: {sorted(allowed)}"
        )
    mconf = []
    for name, table in data.get("methods", {}).items():
        if not isinstance(table, dict):
            raise ValueError(f"config [methods.{name}] must be a table")
        table = dict(table)
        mconf.append(MethodConfig(name, table.pop("method", name), table))
    if methods:
        import estimators

        by_name = {m.name: m for m in mconf}
        names = []
        for n in methods:  # "all" / "study" expand to registry methods, names stay
            for k in [n] if n in by_name else estimators.expand([n]):
                if k not in names:
                    names.append(k)
        mconf = [by_name.get(n, MethodConfig(n, n)) for n in names]
    svc.update({k: v for k, v in overrides.items() if v is not None})
    cfg = ServiceConfig(methods=tuple(mconf), **svc)
    return with_params(cfg, params or []) if params else cfg
