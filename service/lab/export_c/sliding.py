"""C for the sliding-mode differentiators: Levant's (``sliding_mode``,
:mod:`estimators.sliding_mode`) and Levant-Livne's filtering differentiator
(``filtering_differentiator``, :mod:`estimators.filtering_differentiator`), each in its
three discretisations, on the actual step."""

from __future__ import annotations

import numpy as np

from .c_code import NOT_FINITE, Field, MethodCode, Steps, array, lit


def _fresh(names: list[str]) -> str:
    return "\n".join(f"s->{n} = 0.0;" for n in names) + "\ns->need_init = 1;\n"


# explicit schemes (mode 0 Euler, 1 Taylor): the derivative F(z, f) of the last sample is
# applied with the step to this one; the output is that prediction
_SM_EXPLICIT = (
    """
real e, phi, sg;
"""
    + NOT_FINITE
    + """if (s->need_init) {
    s->z0 = @Y0@;
    s->z1 = 0.0;
    s->z2 = 0.0;
    s->need_init = 0;
} else {
    s->z0 = s->z0 + dt * s->d0;
@TAYLOR@
@SHIFT@
    s->z1 = s->z1 + dt * s->d1;
    s->z2 = s->z2 + dt * s->d2;
}
@LAST@
out->position = @Z0@;
out->velocity = s->z1;
out->acceleration = s->z2;
e = @E@;
phi = pow(fabs(e), 1.0 / 3.0);
sg = e > 0.0 ? 1.0 : (e < 0.0 ? -1.0 : 0.0);
s->d0 = -@A2@ * phi * phi * sg + s->z1;
s->d1 = -@A1@ * phi * sg + s->z2;
s->d2 = -@A0@ * sg;
"""
)

# implicit Euler with the set-valued sign: one scalar cubic per step (Newton)
_SM_IMPLICIT = (
    """
real h2, h3, w, x, sg;
"""
    + NOT_FINITE
    + """if (s->need_init) {
    s->z0 = @Y0@;
    s->z1 = 0.0;
    s->z2 = 0.0;
    s->need_init = 0;
@LAST@
    out->position = @Z0@;
    out->velocity = s->z1;
    out->acceleration = s->z2;
    return;
}
h2 = dt * dt;
h3 = dt * dt * dt;
w = @W0@ + dt * s->z1 + h2 * s->z2@MINUS_Y@;
if (fabs(w) <= h3 * @A0@) {
    x = 0.0;
    sg = w / (h3 * @A0@);
} else {
    real r = fabs(w) / h3; /* xi^3 + a2 xi^2 + a1 xi + a0 = r, x = h xi */
    real xi = pow(r, 1.0 / 3.0);
    int it;
    for (it = 0; it < 100; ++it) {
        real g = ((xi + @A2@) * xi + @A1@) * xi + @A0@ - r;
        real dg = (3.0 * xi + 2.0 * @A2@) * xi + @A1@;
        real step = g / dg;
        xi -= step;
        if (step <= @NEWTON_TOL@ * xi) {
            break;
        }
    }
    x = dt * xi;
    sg = w > 0.0 ? 1.0 : -1.0;
}
s->z2 = s->z2 - dt * @A0@ * sg;
s->z1 = s->z1 - dt * @A1@ * x * sg + dt * s->z2;
s->z0 = @W0@ - dt * @A2@ * x * x * sg + dt * s->z1;
@LAST@
out->position = @Z0@;
out->velocity = s->z1;
out->acceleration = s->z2;
"""
)


def _fill(code: str, parts: dict[str, str]) -> str:
    """``code`` with each ``@KEY@`` of ``parts`` replaced (a line left empty dropped)."""
    for key, text in parts.items():
        code = code.replace(f"@{key}@", text)
    return "\n".join(line for line in code.split("\n") if line.strip() or not line)


#: the error form's placeholders: ``z0`` holds ``z0 - y`` of the last sample, ``yl`` that
#: sample (``y - yl`` is exact in float on a sampled signal: the encoder's steps)
_SM_ERROR = {
    "Y0": "0.0",
    "SHIFT": "    s->z0 = s->z0 - (y - s->yl);",
    "LAST": "s->yl = y;",
    "Z0": "y + s->z0",
    "E": "s->z0",
    "W0": "(s->z0 - (y - s->yl))",
    "MINUS_Y": "",
}
#: the library's form: ``z0`` the position estimate
_SM_POSITION = {
    "Y0": "y",
    "SHIFT": "",
    "LAST": "",
    "Z0": "s->z0",
    "E": "s->z0 - y",
    "W0": "s->z0",
    "MINUS_Y": " - y",
}


def sliding_mode(est, errors: bool = False) -> MethodCode:
    """Levant's second-order differentiator with ``a0 = l0 L``, ``a1 = l1 sqrt(l2)
    L^(2/3)``, ``a2 = l2 L^(1/3)``; ``errors``: on the error ``z0 - y`` (float's form)."""
    mode = est._mode
    implicit = mode == 2
    core = _SM_IMPLICIT if implicit else _SM_EXPLICIT
    core = core.replace("@TAYLOR@", "    s->z0 += 0.5 * (dt * dt) * s->z2;" if mode == 1 else "")
    core = _fill(core, _SM_ERROR if errors else _SM_POSITION)
    d = est.params["discretization"]
    names = ["z0", "z1", "z2"] + ([] if implicit else ["d0", "d1", "d2"])
    names += ["yl"] if errors else []
    notes = ["finite from the first sample (the state starts at [y0, 0, 0])"]
    if errors:
        notes.append(
            "z0 holds z0 - y of the last sample (yl): float resolves that error, not the "
            "position of 4 cm it is the difference of"
        )
    return MethodCode(
        method=est.name,
        summary="z0' = -a2 |e|^(2/3) sign(e) + z1, z1' = -a1 |e|^(1/3) sign(e) + z2, "
        f"z2' = -a0 sign(e), e = z0 - y; {d}",
        fields=[Field(n) for n in names]
        + [Field("need_init", integer=True, doc="1: the next finite sample starts the state")],
        fresh=_fresh(names),
        core=core,
        macs=(11 if mode == 1 else 9) if not implicit else 18,
        calls="1 pow" if not implicit else "1 pow and a few Newton steps off the linear zone",
        steps=Steps.OWN_TIMES,
        notes=notes,
        values={"A0": lit(est._a0), "A1": lit(est._a1), "A2": lit(est._a2)},
    )


_FD_FRESH = """
int32_t j;
for (j = 0; j < @M1@; ++j) {
    s->s[j] = 0.0;
    s->ds[j] = 0.0;
}
s->need_init = 1;
"""

_FD_EXPLICIT = (
    """
real sigma, a, sg;
int32_t j;
"""
    + NOT_FINITE
    + """if (s->need_init) {
    for (j = 0; j < @M1@; ++j) {
        s->s[j] = 0.0;
    }
    s->s[@NF@] = @Y0@;
    s->need_init = 0;
} else {
    for (j = 0; j < @M1@; ++j) {
        real inc = dt * s->ds[j];
@TAYLOR@
        s->s[j] += inc;
    }
@SHIFT@
}
@LAST@
out->position = @POSITION@;
out->velocity = s->s[@NF@ + 1];
out->acceleration = s->s[@NF@ + 2];
sigma = @SIGMA@;
a = fabs(sigma);
sg = sigma > 0.0 ? 1.0 : (sigma < 0.0 ? -1.0 : 0.0);
for (j = 0; j < @M1@; ++j) {
    s->ds[j] = -GAIN[j] * pow(a, EXPO[j]) * sg;
    if (j < @M@) {
        s->ds[j] += s->s[j + 1];
    }
@MINUS_Y@
}
"""
)

_FD_TAYLOR = """
        {
            real hp = dt;
            int32_t l;
            for (l = 2; l < @M1@ - j; ++l) {
                hp *= dt;
                inc += hp / FACT[l] * @HIGHER@;
            }
        }
"""

_FD_IMPLICIT = (
    """
real hp[@M@ + 2], w, cm, x, sg, nxt;
int32_t j;
"""
    + NOT_FINITE
    + """if (s->need_init) {
    for (j = 0; j < @M1@; ++j) {
        s->s[j] = 0.0;
    }
    s->s[@NF@] = @Y0@;
    s->need_init = 0;
@LAST@
    out->position = @POSITION@;
    out->velocity = s->s[@NF@ + 1];
    out->acceleration = s->s[@NF@ + 2];
    return;
}
hp[0] = 1.0;
for (j = 1; j < @M@ + 2; ++j) {
    hp[j] = hp[j - 1] * dt;
}
@SHIFT@
w = @W0@;
for (j = 0; j < @M1@; ++j) {
    w += hp[j] * s->s[j];
}
cm = hp[@M@ + 1] * GAIN[@M@];
if (fabs(w) <= cm) {
    x = 0.0;
    sg = w / cm;
} else {
    real r = fabs(w) / hp[@M@ + 1];
    real xi = pow(r, 1.0 / @M1@.0);
    int it;
    for (it = 0; it < 100; ++it) {
        real p = ipow(xi, @M@ + 1) - r;
        real dp = @M1@.0 * ipow(xi, @M@);
        real step;
        for (j = 0; j < @M1@; ++j) {
            p += GAIN[j] * ipow(xi, @M@ - j);
            if (j < @M@) {
                dp += GAIN[j] * (real)(@M@ - j) * ipow(xi, @M@ - j - 1);
            }
        }
        step = p / dp;
        xi -= step;
        if (step <= @NEWTON_TOL@ * xi) {
            break;
        }
    }
    x = dt * xi;
    sg = w > 0.0 ? 1.0 : -1.0;
}
nxt = 0.0;
for (j = @M@; j >= 0; --j) {
    real v = s->s[j] + dt * (-GAIN[j] * ipow(x, @M@ - j) * sg + nxt);
@MINUS_DT_Y@
    s->s[j] = v;
    nxt = v;
}
@LAST@
out->position = @POSITION@;
out->velocity = s->s[@NF@ + 1];
out->acceleration = s->s[@NF@ + 2];
"""
)

_IPOW = """
/* x^k, k >= 0, by squaring (as the library's compiled integer power) */
static real ipow(real x, int32_t k)
{
    real r = 1.0;
    while (k > 0) {
        if (k & 1) {
            r *= x;
        }
        x *= x;
        k >>= 1;
    }
    return r;
}
"""


#: the error form's placeholders: ``s_(n_f)`` holds its difference from the last sample
#: (``yl``), as :data:`_SM_ERROR`
_FD_ERROR = {
    "Y0": "0.0",
    "SHIFT": "    s->s[@NF@] -= y - s->yl;",
    "LAST": "s->yl = y;",
    "POSITION": "y + s->s[@NF@]",
    "HIGHER": "(j + l == @NF@ ? s->yl + s->s[j + l] : s->s[j + l])",
    "MINUS_Y": "",
    "W0": "0.0",
    "MINUS_DT_Y": "",
}
#: the library's form: ``s_(n_f)`` the position estimate
_FD_POSITION = {
    "Y0": "y",
    "SHIFT": "",
    "LAST": "",
    "POSITION": "s->s[@NF@]",
    "HIGHER": "s->s[j + l]",
    "MINUS_Y": "    if (j == @NF@ - 1) {\n        s->ds[j] -= y;\n    }",
    "W0": "-hp[@NF@] * y",
    "MINUS_DT_Y": "    if (j == @NF@ - 1) {\n        v -= dt * y;\n    }",
}


def filtering_differentiator(est, errors: bool = False) -> MethodCode:
    """Order ``m = 2 + n_f`` on the ``n_f``-fold integral, written on the error states;
    ``errors``: ``s_(n_f)`` too (float's form)."""
    m, nf = est._m, est._nf
    d = est.params["discretization"]
    implicit = d == "implicit"
    fact = np.cumprod([1.0] + list(range(1, m + 2)), dtype=float)
    constants = f"static const real GAIN[{m + 1}] = {array(est._gain)};\n"
    if not implicit:
        constants += f"static const real EXPO[{m + 1}] = {array(est._expo)};\n"
    if d == "taylor":
        constants += f"static const real FACT[{m + 2}] = {array(fact)};\n"
    if implicit:
        core = _FD_IMPLICIT
    else:
        core = _FD_EXPLICIT.replace("@TAYLOR@", _FD_TAYLOR.strip("\n") if d == "taylor" else "")
        core = core.replace("@SIGMA@", "s->s[0] - y" if nf == 0 and not errors else "s->s[0]")
    core = _fill(core, _FD_ERROR if errors else _FD_POSITION)
    taylor_macs = sum(3 * max(0, m - j - 1) for j in range(m + 1)) if d == "taylor" else 0
    # implicit: the step's powers, w, the gain, and per state its update and x's power
    implicit_macs = (m + 1) + (m + 2) + 1 + sum(3 + (m - j) for j in range(m + 1))
    fresh = _FD_FRESH if not implicit else _FD_FRESH.replace("    s->ds[j] = 0.0;\n", "")
    notes = ["finite from the first sample (the state starts at s_(n_f) = y0, the rest 0)"]
    if errors:
        fresh += "s->yl = 0.0;\n"
        notes.append(
            f"s[{nf}] holds s_(n_f) - y of the last sample (yl): float resolves that "
            "error, not the position of 4 cm it is the difference of"
        )
    return MethodCode(
        method=est.name,
        summary=f"s_j' = -lambda_(m-j) L^((j+1)/(m+1)) |sigma|^((m-j)/(m+1)) sign(sigma) + "
        f"s_(j+1) [- y at j = n_f - 1], m = {m}, n_f = {nf}; {d}",
        fields=[Field("s", m + 1, doc="the error states s_0..s_m")]
        + ([] if implicit else [Field("ds", m + 1, doc="F(s, y) of the last sample")])
        + ([Field("yl", doc="the last sample")] if errors else [])
        + [Field("need_init", integer=True, doc="1: the next finite sample starts the state")],
        fresh=fresh,
        core=core,
        constants=constants,
        helpers=_IPOW if implicit else "",
        macs=(3 * (m + 1) + taylor_macs) if not implicit else implicit_macs,
        calls=f"{m + 1} pow" if not implicit else "1 pow and a few Newton steps",
        steps=Steps.OWN_TIMES,
        notes=notes,
        values={"M": str(m), "M1": str(m + 1), "NF": str(nf)},
    )
