"""C for the model-based methods: the constant-acceleration Kalman filter (with its
covariance, or its steady-state gain: ``alpha_beta_gamma``), the high-gain observer
(:mod:`estimators.observers`), the fixed-lag Kalman smoother
(:mod:`estimators.fixed_lag`) and Han's tracking differentiator
(:mod:`estimators.tracking_differentiator`)."""

from __future__ import annotations

import numpy as np

from estimators.observers import white_jerk_q

from .c_code import NOT_FINITE, Field, MethodCode, Steps, array, lit

_NOT_FINITE = "\n" + NOT_FINITE

_X_FRESH = """
s->p = 0.0;
s->v = 0.0;
s->a = 0.0;
s->need_init = 1;
"""

# filter form: x^- = F(dt) x, x = x^- + K (y - x^-_0)
_CONSTANT_GAIN = (
    _NOT_FINITE
    + """
if (s->need_init) {
    s->p = y;
    s->v = 0.0;
    s->a = 0.0;
    s->need_init = 0;
} else {
    real g0 = @K0@, g1 = @K1@, g2 = @K2@;
    real hh, pm, vm, e;
@OTHER_STEP@
    hh = 0.5 * dt * dt;
    pm = s->p + dt * s->v + hh * s->a;
    vm = s->v + dt * s->a;
    e = y - pm;
    s->p = pm + g0 * e;
    s->v = vm + g1 * e;
    s->a = s->a + g2 * e;
}
out->position = s->p;
out->velocity = s->v;
out->acceleration = s->a;
"""
)

# the gain of the triple pole exp(-omega0 dt) on a step other than h (closed form)
_TRIPLE_POLE = """
    if (dt != @H@) {
        real pole = exp(-@OMEGA@ * dt);
        real q = -expm1(-@OMEGA@ * dt);
        g0 = 1.0 - pole * pole * pole;
        g1 = 1.5 * q * q * (1.0 + pole) / dt;
        g2 = q * q * q / (dt * dt);
    }
"""

_X_FIELDS = [Field("p"), Field("v"), Field("a")]
_NEED_INIT = Field("need_init", integer=True, doc="1: the next finite sample starts the state")


def _constant_gain(est, summary: str, omega: float, steps: Steps) -> MethodCode:
    k0, k1, k2 = (float(g) for g in est.gain)
    return MethodCode(
        method=est.name,
        summary=summary,
        fields=[*_X_FIELDS, _NEED_INIT],
        fresh=_X_FRESH,
        core=_CONSTANT_GAIN.replace("@OTHER_STEP@", _TRIPLE_POLE.strip("\n") if omega else ""),
        macs=10,
        calls="exp and expm1 on a step other than h" if omega else "",
        steps=steps,
        notes=["finite from the first sample (the state starts at [y0, 0, 0])"],
        values={"K0": lit(k0), "K1": lit(k1), "K2": lit(k2), "OMEGA": lit(omega)},
    )


def high_gain_observer(est) -> MethodCode:
    w = est.params["omega0"]
    return _constant_gain(
        est,
        f"observer of the constant-acceleration model, triple discrete pole exp(-omega0 h), "
        f"omega0 = {w:g} rad/s: x^- = F x, x = x^- + K (y - x^-_0)",
        w,
        Steps.OWN_TIMES,
    )


def _alpha_beta_gamma(est) -> MethodCode:
    return _constant_gain(
        est,
        "steady-state Kalman gain of the constant-acceleration model (alpha-beta-gamma): "
        "x^- = F x, x = x^- + K (y - x^-_0)",
        0.0,
        Steps.UNIFORM,
    )


_KALMAN_FRESH = (
    _X_FRESH
    + """
s->p00 = 0.0;
s->p01 = 0.0;
s->p02 = 0.0;
s->p11 = 0.0;
s->p12 = 0.0;
s->p22 = 0.0;
"""
)

# the Kalman recursion with F written out, the symmetric covariance in six scalars
_KALMAN = (
    _NOT_FINITE
    + """
if (s->need_init) {
    s->p = y;
    s->v = 0.0;
    s->a = 0.0;
    s->p00 = @P0_00@;
    s->p01 = 0.0;
    s->p02 = 0.0;
    s->p11 = @P0_11@;
    s->p12 = 0.0;
    s->p22 = @P0_22@;
    s->need_init = 0;
} else {
    real q00, q01, q02, q11, q12, q22, hc, m0, m1, a0, a1, a2, b1, b2;
    real m00, m01, m02, m11, m12, m22, sv, k0, k1, k2, e;
    if (dt == @H@) {
        q00 = @Q00@;
        q01 = @Q01@;
        q02 = @Q02@;
        q11 = @Q11@;
        q12 = @Q12@;
        q22 = @Q22@;
    } else {
        real d2 = dt * dt, d3 = d2 * dt;
        q00 = @QD@ * (d3 * d2 / 20.0);
        q01 = @QD@ * (d2 * d2 / 8.0);
        q02 = @QD@ * (d3 / 6.0);
        q11 = @QD@ * (d3 / 3.0);
        q12 = @QD@ * (d2 / 2.0);
        q22 = @QD@ * dt;
    }
    hc = 0.5 * dt * dt;
    m0 = s->p + dt * s->v + hc * s->a;
    m1 = s->v + dt * s->a;
    a0 = s->p00 + dt * s->p01 + hc * s->p02;
    a1 = s->p01 + dt * s->p11 + hc * s->p12;
    a2 = s->p02 + dt * s->p12 + hc * s->p22;
    b1 = s->p11 + dt * s->p12;
    b2 = s->p12 + dt * s->p22;
    m00 = a0 + dt * a1 + hc * a2 + q00;
    m01 = a1 + dt * a2 + q01;
    m02 = a2 + q02;
    m11 = b1 + dt * b2 + q11;
    m12 = b2 + q12;
    m22 = s->p22 + q22;
    sv = m00 + @R@;
    k0 = m00 / sv;
    k1 = m01 / sv;
    k2 = m02 / sv;
    e = y - m0;
    s->p = m0 + k0 * e;
    s->v = m1 + k1 * e;
    s->a = s->a + k2 * e;
    s->p00 = m00 - k0 * m00;
    s->p01 = m01 - k0 * m01;
    s->p02 = m02 - k0 * m02;
    s->p11 = m11 - k1 * m01;
    s->p12 = m12 - k1 * m02;
    s->p22 = m22 - k2 * m02;
}
out->position = s->p;
out->velocity = s->v;
out->acceleration = s->a;
"""
)


def kalman(est) -> MethodCode:
    p = est.params
    if p["form"] == "alpha_beta_gamma":
        return _alpha_beta_gamma(est)
    Q = white_jerk_q(est.h, p["q"])
    values = {
        "P0_00": lit(p["r"]),
        "P0_11": lit(1.0),
        "P0_22": lit(100.0),
        "QD": lit(p["q"]),
        "R": lit(p["r"]),
    }
    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        values[f"Q{i}{j}"] = lit(Q[i, j])
    return MethodCode(
        method=est.name,
        summary="Kalman filter of the constant-acceleration model, white jerk q, "
        "measurement variance r, P0 = diag(r, 1, 100): x^- = F x, P^- = F P F^T + Q, "
        "K = P^- C^T / (C P^- C^T + r), x = x^- + K (y - x^-_0)",
        fields=[*_X_FIELDS]
        + [Field(n) for n in ("p00", "p01", "p02", "p11", "p12", "p22")]
        + [_NEED_INIT],
        fresh=_KALMAN_FRESH,
        core=_KALMAN,
        macs=36,
        calls="3 divisions (counted)",
        steps=Steps.OWN_TIMES,
        notes=["finite from the first sample (the state starts at [y0, 0, 0])"],
        values=values,
    )


_SMOOTHER_FRESH = """
int32_t i;
for (i = 0; i < 3 * @SLOTS@; ++i) {
    s->buf[i] = 0.0;
}
s->head = 0;
s->count = 0;
"""

# a ring of the lag + 1 latest smoothed states; every one moves with the innovation
_SMOOTHER = """
int32_t nh, i, j, reach;
if (!isfinite(y)) {
    s->count = 0;
    out->position = NAN;
    out->velocity = NAN;
    out->acceleration = NAN;
    return;
}
(void)dt;
if (s->count == 0) {
    nh = 0;
    s->buf[0] = y;
    s->buf[1] = 0.0;
    s->buf[2] = 0.0;
} else {
    const real *x = s->buf + 3 * s->head;
    real pm = x[0] + @H@ * x[1] + @HH@ * x[2], vm = x[1] + @H@ * x[2], am = x[2];
    real e = y - pm;
    nh = s->head + 1 == @SLOTS@ ? 0 : s->head + 1;
    s->buf[3 * nh] = pm;
    s->buf[3 * nh + 1] = vm;
    s->buf[3 * nh + 2] = am;
    reach = s->count < @LAG@ ? s->count : @LAG@;
    for (i = 0, j = nh; i <= reach; ++i, j = j == 0 ? @SLOTS@ - 1 : j - 1) {
        s->buf[3 * j] += G[i][0] * e;
        s->buf[3 * j + 1] += G[i][1] * e;
        s->buf[3 * j + 2] += G[i][2] * e;
    }
}
s->head = nh;
if (s->count < @SLOTS@) {
    s->count += 1;
}
if (s->count == @SLOTS@) {
    j = nh - @LAG@ < 0 ? nh - @LAG@ + @SLOTS@ : nh - @LAG@;
    out->position = s->buf[3 * j];
    out->velocity = s->buf[3 * j + 1];
    out->acceleration = s->buf[3 * j + 2];
} else {
    out->position = NAN;
    out->velocity = NAN;
    out->acceleration = NAN;
}
"""


def kalman_smoother(est) -> MethodCode:
    G = est.gains
    lag = G.shape[0] - 1
    slots = lag + 1
    return MethodCode(
        method=est.name,
        summary="fixed-lag Kalman smoother of the constant-acceleration model (steady-state "
        "gains): x(k-i|k) = x(k-i|k-1) + P_i C^T nu_k / S, i = 0..L; the output is x(k-L|k)",
        fields=[
            Field("buf", 3 * slots, doc="the lag + 1 latest states [p, v, a], a ring"),
            Field("head", integer=True, doc="the newest state's slot"),
            Field("count", integer=True, doc="states since the start (up to lag + 1)"),
        ],
        fresh=_SMOOTHER_FRESH,
        core=_SMOOTHER,
        macs=3 + 3 * slots,
        steps=Steps.UNIFORM,
        constants=f"/* row i: P_i C^T / S */\nstatic const real G[{slots}][3] = "
        + _rows(G)
        + ";\n",
        delay=est.delay,
        notes=[f"warm-up: NaN for the first {lag} samples"],
        values={
            "H": lit(est.h),
            "HH": lit(0.5 * est.h * est.h),
            "SLOTS": str(slots),
            "LAG": str(lag),
        },
    )


def _rows(a: np.ndarray) -> str:
    rows = [array(r).replace("\n", "\n    ") for r in np.atleast_2d(a)]
    return "{\n    " + ",\n    ".join(rows) + "\n}"


_TD_FRESH = """
s->x1 = 0.0;
s->x2 = 0.0;
s->u = 0.0;
s->need_init = 1;
"""

_FHAN = """
static real sign_of(real x)
{
    return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : 0.0);
}

/* Han's time-optimal control of the double integrator, discrete form */
static real fhan(real x1, real x2)
{
    const real d = @R@ * @H0@ * @H0@;
    real a0 = @H0@ * x2;
    real yy = x1 + a0;
    real a1 = sqrt(d * (d + 8.0 * fabs(yy)));
    real a2 = a0 + sign_of(yy) * (a1 - d) / 2.0;
    real sy = (sign_of(yy + d) - sign_of(yy - d)) / 2.0;
    real a = (a0 + yy - a2) * sy + a2;
    real sa = (sign_of(a + d) - sign_of(a - d)) / 2.0;
    return -@R@ * (a / d - sign_of(a)) * sa - @R@ * sign_of(a);
}
"""

_TD = (
    _NOT_FINITE
    + """
if (s->need_init) {
    s->x1 = y;
    s->x2 = 0.0;
    s->need_init = 0;
} else {
    s->x1 = s->x1 + dt * s->x2;
    s->x2 = s->x2 + dt * s->u;
}
s->u = fhan(s->x1 - y, s->x2);
out->position = s->x1;
out->velocity = s->x2;
out->acceleration = s->u;
"""
)


def tracking_differentiator(est) -> MethodCode:
    r, h0 = est.params["r"], est.params["h0"]
    return MethodCode(
        method=est.name,
        summary="Han's tracking differentiator: x1 += dt x2, x2 += dt u, "
        "u = fhan(x1 - y, x2, r, h0)",
        fields=[Field("x1"), Field("x2"), Field("u"), _NEED_INIT],
        fresh=_TD_FRESH,
        core=_TD,
        helpers=_FHAN,
        macs=16,
        calls="1 sqrt",
        steps=Steps.OWN_TIMES,
        notes=["finite from the first sample (x1 starts at y0)"],
        values={"R": lit(r), "H0": lit(float(h0))},
    )
