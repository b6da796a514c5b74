"""`derivscope export c`: a registry method, with its parameters, as dependency-free C99.

:func:`export` builds the library's estimator (so its parameters are checked and its
coefficients computed exactly as the library computes them) and hands it to the code of
its family: :mod:`.differences`, :mod:`.fir`, :mod:`.sliding`, :mod:`.observers` (in
float, :data:`FLOAT_FORMS`: the sliding modes on the position's error). The variants that
cannot meet float's 1e-4 of the range are refused in float by name and why
(:data:`FLOAT_REFUSED`).
:mod:`.files` writes the header, the source, the golden vectors (:mod:`.golden`) and the
check program that compares the C with them.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import estimators
from estimators.params import ParamKind, shortened

from . import differences, fir, observers, sliding
from .c_code import COMMON_FIELDS, CType, MethodCode, Steps, header_text, source_text, state_bytes

__all__ = [
    "FLOAT_REFUSED",
    "CType",
    "Exported",
    "FloatRefusal",
    "Refused",
    "Steps",
    "exportable_methods",
    "export",
    "float_refusal",
    "refusal",
    "resolved",
]

#: registry method -> its C code from a built estimator
FAMILIES: dict[str, Callable[[Any], MethodCode]] = {
    "backward": differences.code,
    "three_point": differences.code,
    "algebraic": fir.algebraic,
    "sliding_mode": sliding.sliding_mode,
    "kalman": observers.kalman,
    "tracking_differentiator": observers.tracking_differentiator,
    "high_gain_observer": observers.high_gain_observer,
    "filtering_differentiator": sliding.filtering_differentiator,
    "kalman_smoother": observers.kalman_smoother,
    "wiener_fir": fir.wiener_fir,
}

#: registry method -> its C code in float where that is another arrangement of the same
#: arithmetic (on the error of the position, which float resolves; the position of 4 cm
#: it is the difference of, float resolves to 3.7e-9 m)
FLOAT_FORMS: dict[str, Callable[[Any], MethodCode]] = {
    "sliding_mode": functools.partial(sliding.sliding_mode, errors=True),
    "filtering_differentiator": functools.partial(sliding.filtering_differentiator, errors=True),
}

#: registry methods that are not exported, and why
REFUSED = {
    "matern_smoother": (
        "a bank of `levels` fixed-lag smoothers weighed by their innovations' likelihood "
        "over a sliding evidence window (exp and log per level and sample, a state of "
        "levels x (window + 3 lag) values): not exported; kalman_smoother is its "
        "one-model form"
    ),
}


@dataclass(frozen=True)
class FloatRefusal:
    """A variant not offered in float: the method, the parameters that select it (each
    with the values it is refused at) and why, with the figure measured on the bench's
    20 s (``max_rel_diff`` of the float C against the library)."""

    method: str
    where: dict[str, tuple[Any, ...]]
    reason: str

    @property
    def label(self) -> str:
        """``method (param value, ...)``: the variant as the messages name it."""
        sel = ", ".join(f"{k} {' or '.join(map(str, v))}" for k, v in self.where.items())
        return f"{self.method} ({sel})"

    def matches(self, method: str, params: dict[str, Any]) -> bool:
        """Whether ``method`` with its resolved ``params`` is this variant."""
        return method == self.method and all(params[k] in v for k, v in self.where.items())


_CHAOTIC = (
    "its discrete trajectory is sensitive to the last bit: the library's own operations "
    "rearranged in double (on the position's error) differ from it by {double} of the range "
    "over 20 s, float by {float}"
)

#: the variants ``--type float`` refuses (each measured on `derivscope bench export`'s
#: 20 s of the rig; the others meet 1e-4 of the range in float): the command, the bench
#: and the docs (service/README.md, checked by tests/test_export_c.py) read this table
FLOAT_REFUSED = (
    FloatRefusal(
        "sliding_mode",
        {"discretization": ("implicit",)},
        _CHAOTIC.format(double="1.6e-2", float="2.5e-2"),
    ),
    FloatRefusal(
        "filtering_differentiator",
        {"discretization": ("implicit",)},
        _CHAOTIC.format(double="1.3e-2", float="1.7e-2"),
    ),
    FloatRefusal(
        "filtering_differentiator",
        {"discretization": ("taylor",), "n_f": (2, 3)},
        "from n_f = 2 its Taylor terms weigh the position itself (4 cm) by h^2/2 into the "
        "innermost integral state s_0 (at most 3e-7 on the rig), and in float the "
        "chattering of its sign goes elsewhere: 9.1e-3 of the range over 20 s at n_f = 2, "
        "1.9e-2 at n_f = 3 (n_f <= 1, or explicit_euler at any n_f, in float)",
    ),
    FloatRefusal(
        "kalman",
        {"form": ("kalman",)},
        "its covariance starts at P0 = diag(r, 1, 100) (r = 3e-11 m^2 by default: a spread "
        "of 1e13, float holds 1e7): in the transient after each start its gains differ "
        "from double's by up to 1.6e-3, the acceleration by 9.0e-4 of its range over 20 s "
        "(form=alpha_beta_gamma, the steady gain, in float)",
    ),
)


class Refused(ValueError):
    """A variant :func:`export` does not write in the type asked for."""


_C_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,47}$")
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for "
    "goto if inline int long register restrict return short signed sizeof static struct "
    "switch typedef union unsigned void volatile while".split()
)


def exportable_methods() -> list[str]:
    """Registry methods :func:`export` writes as C, in registry order."""
    return [m for m in estimators.METHODS if m in FAMILIES]


def refusal(method: str) -> str | None:
    """Why ``method`` cannot be exported (None: it can); ValueError if it is unknown."""
    estimators.method_class(method)  # names the known ones
    if method in FAMILIES:
        return None
    return REFUSED.get(method, "no C exporter for this method")


def resolved(method: str, h: float, params: dict[str, Any] | None = None) -> dict[str, Any]:
    """``method``'s parameters at ``h`` as the library resolves ``params`` (defaults
    filled); ValueError as :func:`estimators.create`."""
    return dict(estimators.create(method, h, **(params or {})).params)


def float_refusal(method: str, params: dict[str, Any]) -> FloatRefusal | None:
    """The entry of :data:`FLOAT_REFUSED` for ``method`` with its resolved ``params``
    (None: it is offered in float)."""
    return next((r for r in FLOAT_REFUSED if r.matches(method, params)), None)


def check_name(name: str) -> str:
    """``name`` if it can prefix C identifiers (and files); ValueError otherwise."""
    if not _C_NAME.match(name) or name in C_KEYWORDS:
        raise ValueError(
            f"--name {name!r} must be a C identifier (letters, digits, _; not starting with a "
            "digit; at most 48 characters; not a keyword)"
        )
    return name


@dataclass(frozen=True)
class Exported:
    """One method as C: the text of its header and source, and what they hold."""

    name: str  # the C prefix and the files' stem
    method: str  # the registry name
    params: dict[str, Any]  # the estimator's resolved parameters (``h`` included)
    given: dict[str, Any]  # the parameters as given (what builds the estimator again)
    ctype: CType
    header: str
    source: str
    state_bytes: int
    macs_per_sample: int
    steps: Steps
    delay: float  # s
    tuned: str | None  # what it was tuned on (None: not tuned)

    @property
    def h(self) -> float:
        return self.params["h"]

    def estimator(self) -> estimators.Estimator:
        """A fresh library estimator with the same parameters."""
        return estimators.create(self.method, self.h, **self.given)


def export(
    method: str,
    h: float,
    params: dict[str, Any] | None = None,
    name: str | None = None,
    ctype: CType | str = CType.DOUBLE,
    tuned: str | None = None,
) -> Exported:
    """``method`` with ``params`` at the step ``h`` (s) as C named ``name`` (default the
    method's); ``tuned`` says what the parameters were tuned on. ValueError for an unknown
    method or parameter, a bad value, or a method that cannot be exported (:class:`Refused`
    for a variant of :data:`FLOAT_REFUSED` in float)."""
    why = refusal(method)
    if why is not None:
        raise ValueError(f"method {method!r} cannot be exported to C: {why}")
    ctype = CType(ctype)
    name = check_name(name or method)
    est = estimators.create(method, h, **(params or {}))
    why = float_refusal(method, est.params) if ctype is CType.FLOAT else None
    if why is not None:
        raise Refused(
            f"{why.label} cannot be exported in float: {why.reason}; export --type double"
        )
    family = FLOAT_FORMS.get(method) if ctype is CType.FLOAT else None
    code = (family or FAMILIES[method])(est)
    fields = code.fields + COMMON_FIELDS
    nbytes = state_bytes(fields, ctype)
    described = describe(name, est, code, ctype, nbytes, tuned)
    return Exported(
        name=name,
        method=method,
        params=dict(est.params),
        given=dict(params or {}),
        ctype=ctype,
        header=header_text(name, ctype, code, est.h, described, nbytes),
        source=source_text(name, ctype, code, est.h),
        state_bytes=nbytes,
        macs_per_sample=code.macs,
        steps=code.steps,
        delay=code.delay,
        tuned=tuned,
    )


def parameter_text(est: estimators.Estimator) -> list[str]:
    """``name = value unit`` for each parameter, in SI units (a window in s and samples;
    long coefficient lists shortened: they are in the source)."""
    specs = {p.name: p for p in est.PARAMS}
    shown = shortened(est.params)
    out = []
    for key, spec in specs.items():
        if spec.kind == ParamKind.WINDOW:
            n = est.params[f"{key}_samples"]
            out.append(f"{key} = {est.params[key]:.6g} s ({n} samples)")
            continue
        value = shown[key]
        if key == "cutoff" and not value:
            continue
        text = f"{value:.10g}" if isinstance(value, float) else str(value)
        unit = f" {spec.unit}" if spec.unit and spec.unit != "1" else ""
        out.append(f"{key} = {text}{unit}")
    return out


def describe(
    name: str,
    est: estimators.Estimator,
    code: MethodCode,
    ctype: CType,
    nbytes: int,
    tuned: str | None,
) -> list[str]:
    """The header's comment: the method, its parameters, h, delay, size, cost, tuning."""
    h = est.h
    calls = f" (plus {code.calls})" if code.calls else ""
    steps = (
        "NAME_step_dt steps on the actual step dt (s) as the library does with sample times"
        if code.steps is Steps.OWN_TIMES
        else "NAME_step_dt: the method holds at h only; any other step restarts it, as "
        "in the library"
    ).replace("NAME_", f"{name}_")
    lines = [
        f"{name}: the derivscope method `{est.name}` as dependency-free C99 (math.h only)",
        "written by `derivscope export c`; it reproduces the library's estimates (the",
        f"golden check {name}_check.c against {name}_vectors*.txt says by how much).",
        "",
        f"method: {code.summary}",
        "parameters (SI): " + ("; ".join(parameter_text(est)) or "none"),
        f"h = {h:g} s (sampling period); type: {ctype.value}",
    ]
    if code.delay:
        lines.append(f"delay: {code.delay:g} s (the estimate at sample k is of t_k - delay)")
    else:
        lines.append("delay: none (each estimate is of its own sample's time)")
    lines += [
        f"state: {nbytes} bytes (sizeof({name}_state)); "
        f"multiply-adds per sample: {code.macs}{calls}",
        f"tuned: {tuned}" if tuned else "tuned: no (the parameters as given)",
        *code.notes,
        steps,
        "",
        "use: " + f"{name}_state s; {name}_estimate e; {name}_init(&s);",
        f"     for each sample y: flags = {name}_step(&s, y, &e);",
        f"     (or, dt s after the last: flags = {name}_step_dt(&s, y, dt, &e);)",
        "compile without -ffast-math (NaN marks the warm-up; the library's rounding is kept);",
        "on targets with fused multiply-add add -ffp-contract=off to match to the last bits.",
    ]
    return lines
