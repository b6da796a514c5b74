"""C for the FIR methods: the algebraic differentiator (its taps on steps of ``h``, its
window integral on the actual times otherwise: :mod:`estimators.algebraic`) and the
fitted (Wiener) FIR (:mod:`estimators.wiener`, steps of ``h`` only)."""

from __future__ import annotations

import numpy as np

from estimators.algebraic import WINDOW_ROOM

from .c_code import Field, MethodCode, Steps, array, lit

# -- the algebraic differentiator -----------------------------------------------------
_ALG_FRESH = """
int32_t i;
for (i = 0; i < @CAP@; ++i) {
    s->y[i] = 0.0;
    s->t[i] = NAN;
}
s->clock = 0.0;
s->pos = 0;
s->count = 0;
s->even = @ROOM@;
"""

# the uniform window: out_n = sum_i K[n][i] y(t - i h), newest first, in two runs of the
# ring (newest back to slot 0, then from the top)
_ALG_TAPS = """
static void taps(const NAME_state *s, int32_t newest, NAME_estimate *out)
{
    real p = 0.0, v = 0.0, a = 0.0;
    int32_t i = 0, j;
    for (j = newest; j >= 0 && i < @TAPS@; --j, ++i) {
        p += K_POSITION[i] * s->y[j];
        v += K_VELOCITY[i] * s->y[j];
        a += K_ACCELERATION[i] * s->y[j];
    }
    for (j = @CAP@ - 1; i < @TAPS@; --j, ++i) {
        p += K_POSITION[i] * s->y[j];
        v += K_VELOCITY[i] * s->y[j];
        a += K_ACCELERATION[i] * s->y[j];
    }
    out->position = p;
    out->velocity = v;
    out->acceleration = a;
}

static real horner(const real *coef, int32_t n, real x)
{
    real acc = 0.0;
    int32_t j;
    for (j = n - 1; j >= 0; --j) {
        acc = acc * x + coef[j];
    }
    return acc;
}
"""

# the window on the actual times (estimators.algebraic.window_weights and _own_times):
# sample i, tau_i back, weighs (e_i - tau_i) K_n((tau_i + e_i) / 2), e_i the next older
# sample's tau (T for the oldest); exact: plus the least change meeting the moments
_ALG_OWN = """
static void own_times(const NAME_state *s, int32_t newest, NAME_estimate *out)
{
    const real tk = s->t[newest];
    const real two_t = 2.0 / @T@;
    int32_t size = 1, j = newest, lo, i, n;
    real p = 0.0, v = 0.0, a = 0.0;
    real sums[3] = {0.0, 0.0, 0.0};
@EXACT_DECL@
    for (;;) { /* the window: the samples less than T back */
        int32_t older = j == 0 ? @CAP@ - 1 : j - 1;
        if (size == @CAP@ || isnan(s->t[older]) || !(tk - s->t[older] < @T@)) {
            break;
        }
        j = older;
        size += 1;
    }
    lo = j;
    if (!(tk - s->t[lo] >= @READY@) ||
        (size == @CAP@ && !isnan(s->t[lo]) && tk - s->t[lo] < @T@)) {
        out->position = NAN;
        out->velocity = NAN;
        out->acceleration = NAN;
        return;
    }
    j = newest;
    for (i = 0; i < size; ++i) {
        int32_t older = j == 0 ? @CAP@ - 1 : j - 1;
        real tau = tk - s->t[j];
        real end = i + 1 < size ? tk - s->t[older] : @T@;
        real mid = 0.5 * (tau + end);
        real x = 1.0 - two_t * mid;
        real weight = 1.0, scale = two_t, yi = s->y[j];
@WEIGHT@
        for (n = 0; n < 3; ++n) {
            real w = (end - tau) * scale * weight * horner(Q_COEF[n], @QDEG@, x);
            scale *= -two_t;
            sums[n] += w * yi;
@EXACT_ACCUMULATE@
        }
@EXACT_BASIS@
        j = older;
    }
@EXACT_SOLVE@
    p = sums[0];
    v = sums[1];
    a = sums[2];
    out->position = p;
    out->velocity = v;
    out->acceleration = a;
}
"""

_EXACT_DECL = """
    real basis_at[@M@], gram[@M@][@M@], aw[3][@M@], ay[@M@];
    int32_t r, c;
    for (r = 0; r < @M@; ++r) {
        ay[r] = 0.0;
        for (c = 0; c < @M@; ++c) {
            gram[r][c] = 0.0;
        }
        for (n = 0; n < 3; ++n) {
            aw[n][r] = 0.0;
        }
    }
"""

# before the kernel loop of sample i: its basis values (used by the kernel loop)
_EXACT_BASIS_BEFORE = """
        for (r = 0; r < @M@; ++r) {
            basis_at[r] = horner(BASIS[r], @M@, tau / @T@);
        }
"""

_EXACT_ACCUMULATE = """
            for (r = 0; r < @M@; ++r) {
                aw[n][r] += basis_at[r] * w;
            }
"""

_EXACT_BASIS = """
        for (r = 0; r < @M@; ++r) {
            ay[r] += basis_at[r] * yi;
            for (c = 0; c < @M@; ++c) {
                gram[r][c] += basis_at[r] * basis_at[c];
            }
        }
"""

# lambda_n = G^-1 (moments_n - A w_n), out_n += sum_r lambda_n[r] (A y)_r
_EXACT_SOLVE = """
    if (size < @M@) {
        out->position = NAN;
        out->velocity = NAN;
        out->acceleration = NAN;
        return;
    }
    for (n = 0; n < 3; ++n) {
        real g[@M@][@M@], lam[@M@];
        for (r = 0; r < @M@; ++r) {
            lam[r] = MOMENTS[n][r] - aw[n][r];
            for (c = 0; c < @M@; ++c) {
                g[r][c] = gram[r][c];
            }
        }
        solve_small(g, lam);
        for (r = 0; r < @M@; ++r) {
            sums[n] += lam[r] * ay[r];
        }
    }
"""

_SOLVE_SMALL = """
/* g x = r by Gaussian elimination with partial pivoting (g, r overwritten; x in r) */
static void solve_small(real g[@M@][@M@], real *r)
{
    int32_t k, i, j, piv;
    for (k = 0; k < @M@; ++k) {
        piv = k;
        for (i = k + 1; i < @M@; ++i) {
            if (fabs(g[i][k]) > fabs(g[piv][k])) {
                piv = i;
            }
        }
        if (piv != k) {
            real tmp;
            for (j = 0; j < @M@; ++j) {
                tmp = g[k][j];
                g[k][j] = g[piv][j];
                g[piv][j] = tmp;
            }
            tmp = r[k];
            r[k] = r[piv];
            r[piv] = tmp;
        }
        for (i = k + 1; i < @M@; ++i) {
            real f = g[i][k] / g[k][k];
            for (j = k; j < @M@; ++j) {
                g[i][j] -= f * g[k][j];
            }
            r[i] -= f * r[k];
        }
    }
    for (k = @M@ - 1; k >= 0; --k) {
        real acc = r[k];
        for (j = k + 1; j < @M@; ++j) {
            acc -= g[k][j] * r[j];
        }
        r[k] = acc / g[k][k];
    }
}
"""

# the library's choice per sample: the taps while the last TAPS - 1 steps and this one
# are h, the window on the times otherwise; NaN for the first TAPS - 1 samples
_ALG_CORE = """
int32_t newest = s->pos, i;
int uneven = s->started && dt != @H@;
int32_t even_before = s->even;
if (!isfinite(y)) {
    y = NAN;
}
s->clock = s->started ? s->clock + dt : 0.0;
s->y[newest] = y;
s->t[newest] = s->clock;
s->pos = newest + 1 == @CAP@ ? 0 : newest + 1;
if (uneven) {
    s->even = 0;
} else if (s->even < @ROOM@) {
    s->even += 1;
}
if (!uneven && even_before >= @TAPS@ - 1) {
    if (s->count < @TAPS@ - 1) {
        out->position = NAN;
        out->velocity = NAN;
        out->acceleration = NAN;
    } else {
        taps(s, newest, out);
    }
} else {
    own_times(s, newest, out);
}
if (s->count < @TAPS@) {
    s->count += 1;
}
if (s->pos == 0) { /* rebase the times on the newest: the clock stays small */
    for (i = 0; i < @CAP@; ++i) {
        s->t[i] -= s->clock;
    }
    s->clock = 0.0;
}
"""


def algebraic(est) -> MethodCode:
    """The Jacobi-family algebraic differentiator: its taps and its window on the times."""
    p = est.params
    n_taps = p["T_samples"]
    room = WINDOW_ROOM * n_taps
    cap = room + 1  # the newest sample and the room behind it
    exact = p["kernel"] == "exact"
    m = est._basis.shape[0]
    weight = []
    if est.point.alpha != 0.0:
        weight.append(f"        weight *= pow(1.0 - x, {lit(est.point.alpha)});")
    if est.point.beta != 0.0:
        weight.append(f"        weight *= pow(1.0 + x, {lit(est.point.beta)});")
    q_deg = est._q_coef.shape[1]
    k = est.kernels
    constants = (
        f"static const real K_POSITION[{n_taps}] = {array(k[0])};\n"
        f"static const real K_VELOCITY[{n_taps}] = {array(k[1])};\n"
        f"static const real K_ACCELERATION[{n_taps}] = {array(k[2])};\n"
        f"/* Q_n(x) of the kernels, x = 1 - 2 tau / T (monomial coefficients) */\n"
        f"static const real Q_COEF[3][{q_deg}] = {_rows(est._q_coef)};\n"
    )
    if exact:
        constants += (
            f"static const real BASIS[{m}][{m}] = {_rows(est._basis)};\n"
            f"static const real MOMENTS[3][{m}] = {_rows(est._moments)};\n"
        )
    own = _ALG_OWN
    own = own.replace("@EXACT_DECL@", _EXACT_DECL.strip("\n") if exact else "")
    own = own.replace(
        "@WEIGHT@", "\n".join(weight) + (_EXACT_BASIS_BEFORE.rstrip("\n") if exact else "")
    )
    own = own.replace("@EXACT_ACCUMULATE@", _EXACT_ACCUMULATE.strip("\n") if exact else "")
    own = own.replace("@EXACT_BASIS@", _EXACT_BASIS.strip("\n") if exact else "")
    own = own.replace("@EXACT_SOLVE@", _EXACT_SOLVE.strip("\n") if exact else "")
    helpers = _ALG_TAPS + (_SOLVE_SMALL if exact else "") + own
    pt = est.point
    return MethodCode(
        method=est.name,
        summary=(
            f"P~(T) [y, y', y''] = int_0^T Q(tau) y(t - tau) dtau (Jacobi alpha = {pt.alpha:g}, "
            f"beta = {pt.beta:g}, N = {pt.N}, theta = {pt.theta:g}), "
            f"{p['kernel']} taps: out_n = sum_i K_n[i] y(t - i h)"
        ),
        fields=[
            Field("y", cap, doc="samples, a ring"),
            Field("t", cap, doc="s, their times on the method's clock"),
            Field("clock", doc="s, the newest sample's time"),
            Field("pos", integer=True, doc="the ring's next slot"),
            Field("count", integer=True, doc="samples since the start (up to TAPS)"),
            Field("even", integer=True, doc="steps of h in a row up to the newest"),
        ],
        fresh=_ALG_FRESH,
        core=_ALG_CORE,
        macs=3 * n_taps,
        steps=Steps.OWN_TIMES,
        constants=constants,
        helpers=helpers,
        delay=est.delay,
        notes=[
            f"warm-up: NaN for the first {n_taps - 1} samples",
            f"taps: {n_taps} per output; off steps of h the window is weighed on the "
            f"samples' times (up to {cap} samples: O(window) work per sample"
            + (", plus a moment correction" if exact else "")
            + ")",
        ],
        values={
            "CAP": str(cap),
            "ROOM": str(room),
            "TAPS": str(n_taps),
            "T": lit(float(p["T"])),
            "READY": lit(float(p["T"]) - 1.5 * est.h),
            "QDEG": str(q_deg),
            "M": str(m),
        },
    )


def _rows(a: np.ndarray) -> str:
    rows = [array(r).replace("\n", "\n    ") for r in np.atleast_2d(a)]
    return "{\n    " + ",\n    ".join(rows) + "\n}"


# -- the fitted (Wiener) FIR -----------------------------------------------------------
_WIENER_FRESH = """
int32_t i;
for (i = 0; i < @TAPS@; ++i) {
    s->y[i] = NAN;
}
s->pos = 0;
s->count = 0;
"""

_WIENER_CORE = """
int32_t newest = s->pos, i = 0, j;
real d = 0.0, lagged = NAN;
(void)dt;
if (!isfinite(y)) {
    y = NAN;
}
s->y[newest] = y;
s->pos = newest + 1 == @TAPS@ ? 0 : newest + 1;
for (j = newest; j >= 0; --j, ++i) {
    d += W[i] * s->y[j];
    if (i == @LAG@) {
        lagged = s->y[j];
    }
}
for (j = @TAPS@ - 1; i < @TAPS@; --j, ++i) {
    d += W[i] * s->y[j];
    if (i == @LAG@) {
        lagged = s->y[j];
    }
}
if (s->count < @TAPS@ - 1) {
    s->count += 1;
    d = NAN;
}
out->position = isnan(d) ? NAN : lagged;
out->@QUANTITY@ = d;
out->@OTHER@ = NAN;
"""


def wiener_fir(est) -> MethodCode:
    """Fitted taps ``w`` (already divided by ``h^n``) and the lagged position."""
    p = est.params
    w = est.kernels[1]
    taps = len(w)
    quantity = p["quantity"]
    other = "acceleration" if quantity == "velocity" else "velocity"
    order = 1 if quantity == "velocity" else 2
    return MethodCode(
        method=est.name,
        summary=f"{quantity}(t - D h) = (1 / h^{order}) sum_i w_i y(t - i h), D = "
        f"{p['lag_samples']}; the position is y(t - D h)",
        fields=[
            Field("y", taps, doc="samples, a ring"),
            Field("pos", integer=True, doc="the ring's next slot"),
            Field("count", integer=True, doc="samples since the start (up to TAPS - 1)"),
        ],
        fresh=_WIENER_FRESH,
        core=_WIENER_CORE,
        macs=taps,
        steps=Steps.UNIFORM,
        constants=f"/* w_i / h^{order} */\nstatic const real W[{taps}] = {array(w)};\n",
        delay=est.delay,
        notes=[
            f"warm-up: NaN for the first {taps - 1} samples; the {other} is not estimated "
            "(always NaN: its flag stays set)",
        ],
        values={
            "TAPS": str(taps),
            "LAG": str(p["lag_samples"]),
            "QUANTITY": quantity,
            "OTHER": other,
        },
    )
