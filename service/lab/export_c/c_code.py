"""The pieces every exported method shares: the C type, literals, the state struct, the
common step wrappers and the text of the header and the source.

A method family (:mod:`.differences`, :mod:`.fir`, :mod:`.sliding`, :mod:`.observers`)
describes its method as a :class:`MethodCode`: the state's fields, the code that makes a
fresh state, and ``core``, the body of one step on the snapped step ``dt`` (s). This
module wraps that into ``NAME_init``, ``NAME_reset``, ``NAME_step`` and ``NAME_step_dt``.

Code is written with placeholder words replaced for each export: ``real`` is the
method's scalar type (``NAME_real``), ``NAME_`` its prefix, ``@KEY@`` a value; in float
the math functions become their ``f`` forms and every floating literal gets an ``f``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

#: a step's first lines for a method that starts afresh at a sample that is not a number
#: (the library restarts it there): every output NaN, the state to be set up again
NOT_FINITE = """if (!isfinite(y)) {
    out->position = NAN;
    out->velocity = NAN;
    out->acceleration = NAN;
    s->need_init = 1;
    return;
}
"""

SNAP = 1e-6  # relative to h: a step this close to h is h (estimators.base.SNAP)
PAUSE_STEPS = 10.0  # a longer step restarts the method (estimators.base.PAUSE_STEPS)


class CType(StrEnum):
    """The scalar type of every state variable and coefficient."""

    DOUBLE = "double"
    FLOAT = "float"

    @property
    def bytes(self) -> int:
        return 8 if self is CType.DOUBLE else 4

    @property
    def tolerance(self) -> float:
        """The largest difference from the library, relative to each output's range."""
        return 1e-12 if self is CType.DOUBLE else 1e-4


class Steps(StrEnum):
    """What ``NAME_step_dt`` does with a step other than ``h``."""

    OWN_TIMES = "own_times"  # the method steps on the actual step, as the library does
    UNIFORM = "uniform"  # the method holds at h only: any other step restarts it


def lit(x: float) -> str:
    """A C floating literal that reads back as ``x`` (double; float rounds it)."""
    x = float(x)
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "-INFINITY"
    text = repr(x)
    return text if any(c in text for c in ".en") else text + ".0"


def array(values) -> str:
    """``{a, b, ...}`` of literals, eight a line."""
    vals = [lit(v) for v in np.ravel(values)]
    rows = [", ".join(vals[i : i + 4]) for i in range(0, len(vals), 4)]
    return "{\n    " + ",\n    ".join(rows) + "\n}"


@dataclass(frozen=True)
class Field:
    """One member of the state struct: ``real`` or ``int32_t``, a scalar or an array."""

    name: str
    count: int = 0  # 0: a scalar
    integer: bool = False
    doc: str = ""

    def declaration(self) -> str:
        kind = "int32_t" if self.integer else "real"
        dims = f"[{self.count}]" if self.count else ""
        doc = f" /* {self.doc} */" if self.doc else ""
        return f"    {kind} {self.name}{dims};{doc}"

    @property
    def elements(self) -> int:
        return max(self.count, 1)


@dataclass
class MethodCode:
    """What a method family hands the writer for one method."""

    method: str
    summary: str  # one line: the method and the equation it implements
    fields: list[Field]
    fresh: str  # C statements: the state of a fresh start (``s`` the state)
    core: str  # C statements: one step of ``y`` on the snapped step ``dt``, into ``out``
    macs: int  # multiplications and divisions per sample on steps of h, warmed up
    steps: Steps
    constants: str = ""  # C definitions before the functions (static const tables)
    helpers: str = ""  # static C functions the core calls
    calls: str = ""  # math-library calls per sample beside the MACs (e.g. "2 pow")
    delay: float = 0.0  # s: the estimate at sample k is of the time k h - delay
    notes: list[str] = field(default_factory=list)  # header lines: warm-up, limits
    values: dict[str, str] = field(default_factory=dict)  # @KEY@ -> text


COMMON_FIELDS = [
    Field("started", integer=True, doc="0 until the first sample after init or reset"),
    Field("restarts", integer=True, doc="restarts at a pause (step_dt), counted since init"),
]


def state_bytes(fields: list[Field], ctype: CType) -> int:
    """``sizeof`` the state: the reals first, then the int32s, tail-padded to the real's
    alignment (the natural alignment of the usual ABIs)."""
    reals = sum(f.elements for f in fields if not f.integer)
    ints = sum(f.elements for f in fields if f.integer)
    size = reals * ctype.bytes + ints * 4
    align = ctype.bytes if reals else 4
    return -(-size // align) * align


_MATH = re.compile(r"\b(fabs|pow|sqrt|exp|expm1|cbrt)\(")
_COMMENT = re.compile(r"(/\*.*?\*/)", re.S)
_FLOAT_LITERAL = re.compile(r"(?<![\w.])(\d+\.\d*(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+)(?![\w.])")


def specialise(code: str, name: str, ctype: CType, values: dict[str, str]) -> str:
    """``code`` with the placeholders filled for ``name`` and ``ctype``."""
    for key, value in values.items():
        code = code.replace(f"@{key}@", value)
    if "@" in code:
        raise AssertionError(f"unfilled placeholder in: {code[code.index('@') - 40 :][:80]}")
    code = re.sub(r"\breal\b", f"{name}_real", code)
    code = re.sub(r"\bNAME_", f"{name}_", code)
    if ctype is CType.FLOAT:
        code = _MATH.sub(lambda m: m.group(1) + "f(", code)
        parts = _COMMENT.split(code)  # code, comment, code, ...: literals in code only
        for i in range(0, len(parts), 2):
            parts[i] = _FLOAT_LITERAL.sub(lambda m: m.group(1) + "f", parts[i])
        code = "".join(parts)
    return code


def _struct(fields: list[Field]) -> str:
    ordered = [f for f in fields if not f.integer] + [f for f in fields if f.integer]
    return "\n".join(f.declaration() for f in ordered)


def header_text(
    name: str, ctype: CType, code: MethodCode, h: float, described: list[str], nbytes: int
) -> str:
    """The header: what the method is (``described``: comment lines) and the API."""
    guard = f"{name.upper()}_H"
    comment = "\n".join(f" * {line}".rstrip() for line in described)
    values = {"TYPE": ctype.value, "H": lit(h), "BYTES": str(nbytes)}
    body = specialise(
        """#include <stdint.h>

typedef @TYPE@ real;

#define NAME_H_SECONDS @H@ /* s: the sampling period the method was exported at */
#define NAME_STATE_BYTES @BYTES@ /* sizeof(NAME_state) on the usual ABIs */
/* the flags a step returns: the outputs that are not estimates yet (NaN) */
#define NAME_NO_POSITION 1
#define NAME_NO_VELOCITY 2
#define NAME_NO_ACCELERATION 4

/* The whole state of one instance (no globals: instances are independent). */
typedef struct {
@STRUCT@
} NAME_state;

/* One sample's estimates: m, m/s, m/s^2 (NaN where not an estimate yet). */
typedef struct {
    real position;
    real velocity;
    real acceleration;
} NAME_estimate;

/* A fresh instance: call once before the first step (zeroes the restart count). */
void NAME_init(NAME_state *s);
/* Forget all history: the next sample starts the method afresh. */
void NAME_reset(NAME_state *s);
/* One position sample y (m), taken h after the previous one. Returns the flags
   NAME_NO_* of the outputs that are NaN (0 once warmed up). */
int NAME_step(NAME_state *s, real y, NAME_estimate *out);
/* One position sample y (m), taken dt seconds after the previous one (ignored for the
   first sample). @STEP_DT_DOC@ */
int NAME_step_dt(NAME_state *s, real y, real dt, NAME_estimate *out);
""",
        name,
        ctype,
        values
        | {
            "STRUCT": _struct(code.fields + COMMON_FIELDS),
            "STEP_DT_DOC": _step_dt_doc(code.steps, h),
        },
    )
    return f"/*\n{comment}\n */\n#ifndef {guard}\n#define {guard}\n\n{body}\n#endif /* {guard} */\n"


def _step_dt_doc(steps: Steps, h: float) -> str:
    pause = f"{PAUSE_STEPS * h:g}"
    snap = "A step within 1e-6 h of h is h."
    if steps is Steps.OWN_TIMES:
        return (
            f"The method steps on dt. {snap} A step longer than {pause} s (a pause), not "
            "finite or not > 0 restarts it at this sample (counted in s->restarts)."
        )
    return (
        f"The method holds at h only: {snap} Any other step restarts it at this sample "
        "(counted in s->restarts), as a pause does."
    )


def source_text(name: str, ctype: CType, code: MethodCode, h: float) -> str:
    """The source: the method's constants, its step, and the common wrappers."""
    values = dict(code.values)
    values |= {
        "H": lit(h),
        "SNAP_H": lit(SNAP * h),
        "MAX_STEP": lit(PAUSE_STEPS * h),
        "NAME": name,
        # the relative Newton step that ends an implicit scheme's iteration: the
        # library's in double, a few epsilons in float (1e-15 is below its resolution)
        "NEWTON_TOL": lit(1e-15 if ctype is CType.DOUBLE else 1e-6),
    }
    uniform = code.steps is Steps.UNIFORM
    restart = "!(dt > 0.0) || dt > @MAX_STEP@" + (" || dt != @H@" if uniform else "")
    text = (
        """#include <math.h>

#include "@NAME@.h"

"""
        + code.constants
        + """
static void fresh(NAME_state *s)
{
"""
        + _indent(code.fresh)
        + """
    s->started = 0;
}

void NAME_reset(NAME_state *s)
{
    fresh(s);
}

void NAME_init(NAME_state *s)
{
    s->restarts = 0;
    fresh(s);
}
"""
        + code.helpers
        + """
/* One step of y after the (snapped) step dt; s->started is 0 at a fresh start. */
static void core(NAME_state *s, real y, real dt, NAME_estimate *out)
{
"""
        + _indent(code.core)
        + """
    s->started = 1;
}

static int flags(const NAME_estimate *out)
{
    return (isnan(out->position) ? NAME_NO_POSITION : 0) |
           (isnan(out->velocity) ? NAME_NO_VELOCITY : 0) |
           (isnan(out->acceleration) ? NAME_NO_ACCELERATION : 0);
}

int NAME_step(NAME_state *s, real y, NAME_estimate *out)
{
    core(s, y, @H@, out);
    return flags(out);
}

int NAME_step_dt(NAME_state *s, real y, real dt, NAME_estimate *out)
{
    if (s->started) {
        if (fabs(dt - @H@) <= @SNAP_H@) {
            dt = @H@;
        }
        if (@RESTART@) {
            fresh(s);
            s->restarts += 1;
        }
    }
    core(s, y, dt, out);
    return flags(out);
}
"""
    )
    text = text.replace("@RESTART@", restart)
    return specialise(text, name, ctype, values)


def _indent(code: str) -> str:
    lines = code.strip("\n").splitlines()
    return "\n".join(("    " + line) if line.strip() else "" for line in lines)
