"""C for the finite differences in series (``backward``, ``three_point``): rings of the
last ``lags n`` samples, velocities and times (:mod:`estimators.finite_difference`)."""

from __future__ import annotations

from .c_code import SNAP, Field, MethodCode, Steps, lit

_FRESH = """
int32_t i;
for (i = 0; i < @SPAN@; ++i) {
    s->y[i] = NAN;
    s->v[i] = NAN;
    s->t[i] = NAN;
}
s->clock = 0.0;
s->pos = 0;
"""

_BACKWARD = """
int32_t pos = s->pos;
int32_t i;
real d1, vt, at;
s->clock = s->started ? s->clock + dt : 0.0;
if (!isfinite(y)) {
    y = NAN;
}
d1 = s->clock - s->t[pos];
if (fabs(d1 - @H_SPAN@) <= @TOL@) {
    vt = (y - s->y[pos]) / @H_SPAN@;
    at = (vt - s->v[pos]) / @H_SPAN@;
} else {
    vt = (y - s->y[pos]) / d1;
    at = (vt - s->v[pos]) / d1;
}
"""

_THREE_POINT = """
int32_t pos = s->pos;
int32_t older = pos + @N@ < @SPAN@ ? pos + @N@ : pos + @N@ - @SPAN@;
int32_t i;
real d1, d2, vt, at;
s->clock = s->started ? s->clock + dt : 0.0;
if (!isfinite(y)) {
    y = NAN;
}
d1 = s->clock - s->t[older];
d2 = s->t[older] - s->t[pos];
if (fabs(d1 - @H_SPAN@) <= @TOL@ && fabs(d2 - @H_SPAN@) <= @TOL@) {
    vt = (3.0 * y - 4.0 * s->y[older] + s->y[pos]) / @TWO_H@;
    at = (3.0 * vt - 4.0 * s->v[older] + s->v[pos]) / @TWO_H@;
} else {
    real d12 = d1 + d2;
    vt = y * (1.0 / d1 + 1.0 / d12) - s->y[older] * (d12 / (d1 * d2)) +
         s->y[pos] * (d1 / (d2 * d12));
    at = vt * (1.0 / d1 + 1.0 / d12) - s->v[older] * (d12 / (d1 * d2)) +
         s->v[pos] * (d1 / (d2 * d12));
}
"""

# the newest time goes in its slot; at a wrap the times are rebased on the newest, so
# the clock stays small (its rounding does not grow with the run's length)
_STORE = """
s->y[pos] = y;
s->v[pos] = vt;
s->t[pos] = s->clock;
pos += 1;
if (pos == @SPAN@) {
    pos = 0;
    for (i = 0; i < @SPAN@; ++i) {
        s->t[i] -= s->clock;
    }
    s->clock = 0.0;
}
s->pos = pos;
out->position = y;
out->velocity = vt;
out->acceleration = at;
"""


def code(est) -> MethodCode:
    """``backward`` or ``three_point`` with the estimator's ``H = n h``."""
    lags = est._lags
    n = est.params["H_samples"]
    H = float(est.params["H"])
    span = lags * n
    three = lags == 2
    formula = (
        "v = (3 y(t) - 4 y(t-H) + y(t-2H)) / (2H), a the same on v"
        if three
        else "v = (y(t) - y(t-H)) / H, a the same on v"
    )
    warm = f"{2 * n} samples (velocity), {4 * n}" if three else f"{n} samples (velocity), {2 * n}"
    return MethodCode(
        method=est.name,
        summary=f"{formula}; on actual times the {'parabola' if three else 'chord'} "
        "through the nodes at their times",
        fields=[
            Field("y", span, doc="samples, a ring"),
            Field("v", span, doc="velocities, the same ring"),
            Field("t", span, doc="s, the samples' times on the method's clock"),
            Field("clock", doc="s, the newest sample's time"),
            Field("pos", integer=True, doc="the ring's oldest slot"),
        ],
        fresh=_FRESH,
        core=(_THREE_POINT if three else _BACKWARD) + _STORE,
        macs=6 if three else 2,
        steps=Steps.OWN_TIMES,
        notes=[f"warm-up: NaN for the first {warm} (acceleration)"],
        values={
            "SPAN": str(span),
            "N": str(n),
            "H_SPAN": lit(H),
            "TWO_H": lit(2.0 * H),
            "TOL": lit(SNAP * H),
        },
    )
