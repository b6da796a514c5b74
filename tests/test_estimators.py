"""The four study methods against exact mathematics and streaming invariants."""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from estimators.algebraic import continuous_kernels
from estimators.history import History

H_S = 1e-3
STUDY = ["backward", "three_point", "algebraic", "sliding_mode"]
SMALL = {  # short windows so the tests see steady state quickly
    "backward": {"H_samples": 5},
    "three_point": {"H_samples": 5},
    "algebraic": {"T_samples": 20},
    "sliding_mode": {},
}
ALL_VARIANTS = [
    ("backward", {"H_samples": 5}),
    ("three_point", {"H_samples": 5}),
    ("algebraic", {"T_samples": 20}),
    ("algebraic", {"T_samples": 20, "kernel": "exact"}),
    ("algebraic", {"T_samples": 1000}),  # long enough for the FFT path in batch
    ("sliding_mode", {}),
    ("sliding_mode", {"discretization": "taylor"}),
    ("sliding_mode", {"discretization": "implicit"}),
    ("kalman", {}),
    ("kalman", {"form": "alpha_beta_gamma"}),
    ("high_gain_observer", {}),
    ("tracking_differentiator", {}),
    ("filtering_differentiator", {}),
    ("filtering_differentiator", {"n_f": 2, "discretization": "taylor"}),
    ("filtering_differentiator", {"n_f": 1, "discretization": "implicit"}),
    ("kalman_smoother", {"lag_samples": 5}),
    ("kalman_smoother", {"lag_samples": 0, "q": 1e4, "r": 1e-6}),
    ("matern_smoother", {}),
    ("matern_smoother", {"lag_samples": 0, "order": 1, "levels": 1}),
    (
        "matern_smoother",
        {"lag_samples": 40, "order": 4, "sigma": 0.05, "r": 1e-8, "window_samples": 7},
    ),
    ("wiener_fir", {}),
    ("wiener_fir", {"lag_samples": 7, "weights": tuple(np.sin(np.arange(40.0)) / 40)}),
    ("wiener_fir", {"lag_samples": 0, "quantity": "acceleration", "weights": (1.0, -2.0, 1.0)}),
    ("wiener_fir", {"lag_samples": 50, "weights": tuple(np.cos(np.arange(700.0)) / 700)}),
]
BIT_EXACT = {
    "backward",
    "three_point",
    "sliding_mode",
    "kalman",
    "high_gain_observer",
    "tracking_differentiator",
    "filtering_differentiator",
    "kalman_smoother",
    "matern_smoother",
}


def _signal(n: int, channels: int | None = None, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * H_S
    base = 0.04 * np.sin(2 * np.pi * 0.7 * t)
    if channels is None:
        return base + 1e-4 * rng.standard_normal(n)
    return base[:, None] * (1 + np.arange(channels)) + 1e-4 * rng.standard_normal((n, channels))


def _outputs(est, y):
    out = est.update(y)
    return np.stack([out.position, out.velocity, out.acceleration])


def test_registry_lists_study_methods():
    assert estimators.METHODS[:4] == STUDY == estimators.study_methods()
    assert estimators.expand(["study", "kalman", "backward"]) == STUDY + ["kalman"]
    assert estimators.expand(["all"]) == estimators.causal_methods()
    assert estimators.expand(["all", "delayed"]) == estimators.METHODS  # + the smoothers
    assert set(estimators.METHODS) >= {
        "kalman",
        "tracking_differentiator",
        "high_gain_observer",
        "filtering_differentiator",
    }


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_causality(method, params):
    y = _signal(3000)
    base = _outputs(estimators.create(method, H_S, **params), y)
    k = 2000
    y2 = y.copy()
    y2[k] += 0.01
    pert = _outputs(estimators.create(method, H_S, **params), y2)
    if method in BIT_EXACT:
        np.testing.assert_array_equal(base[:, :k], pert[:, :k])
    else:  # an FFT batch path mixes rounding across the block: causal to 1e-12 of scale
        for q in range(3):
            scale = np.nanmax(np.abs(base[q]))
            np.testing.assert_allclose(pert[q, :k], base[q, :k], rtol=0, atol=1e-12 * scale)
    assert not np.allclose(base[:, k:], pert[:, k:], equal_nan=True)


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
@pytest.mark.parametrize("chunk", [1, 7, 100])
def test_chunk_invariance(method, params, chunk):
    y = _signal(2500)
    whole = _outputs(estimators.create(method, H_S, **params), y)
    est = estimators.create(method, H_S, **params)
    parts = np.concatenate(
        [_outputs(est, y[i : i + chunk]) for i in range(0, len(y), chunk)], axis=1
    )
    assert np.array_equal(np.isnan(whole), np.isnan(parts))
    if method in BIT_EXACT:
        np.testing.assert_array_equal(parts, whole)
    else:
        for q in range(3):
            scale = np.nanmax(np.abs(whole[q]))
            np.testing.assert_allclose(parts[q], whole[q], rtol=0, atol=1e-12 * scale)


FIR_VARIANTS = [(m, p) for m, p in ALL_VARIANTS if m not in BIT_EXACT]


@pytest.mark.parametrize(("method", "params"), FIR_VARIANTS)
def test_fir_methods_are_chunk_invariant_bit_for_bit_within_the_compiled_range(method, params):
    """Blocks up to the compiled loops' bound (samples times taps) are summed in one
    order whatever their size: any cut of a stream into such blocks (a live rig's
    messages, the worker's merged segments) gives the same bits, non-finite samples
    included; only longer blocks (the FFT) round otherwise."""
    from estimators.fir import _DIRECT_MAX_WORK

    taps = estimators.create(method, H_S, **params).kernels.shape[1]
    longest = _DIRECT_MAX_WORK // taps  # samples of the longest block the loops take
    span = min(longest, 1000)  # (a short kernel's bound is past any stream worth cutting)
    y = _signal(3 * taps + 4 * span + 37)  # warm, then a NaN's window, then warm again
    y[taps + span] = np.nan  # (a non-finite sample leaves the output as its window does)
    rng = np.random.default_rng(3)
    outs = []
    for cut in ("ones", "random", "longest"):
        est = estimators.create(method, H_S, **params)
        sizes = {
            "ones": [1] * len(y),
            "random": rng.integers(1, min(longest, len(y)) + 1, size=len(y)).tolist(),
            "longest": [longest] * len(y),
        }[cut]
        parts, i = [], 0
        for size in sizes:
            if i >= len(y):
                break
            parts.append(_outputs(est, y[i : i + size]))
            i += size
        outs.append(np.concatenate(parts, axis=1))
    assert np.isnan(outs[0]).any() and np.isfinite(outs[0]).any()
    for other in outs[1:]:
        np.testing.assert_array_equal(other, outs[0])


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_channels_are_independent(method, params):
    y = _signal(1500, channels=3)
    multi = _outputs(estimators.create(method, H_S, **params), y)
    for j in range(3):
        single = _outputs(estimators.create(method, H_S, **params), y[:, j])
        for q in range(3):
            scale = np.nanmax(np.abs(single[q]))
            np.testing.assert_allclose(multi[q, :, j], single[q], rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("method", STUDY)
def test_output_shapes_and_reset(method):
    est = estimators.create(method, H_S, **SMALL[method])
    out = est.update(np.zeros((10, 2)))
    assert out.velocity.shape == (10, 2)
    with pytest.raises(ValueError, match="channels"):
        est.update(np.zeros((10, 3)))
    est.reset()
    assert est.update(np.zeros(4)).acceleration.shape == (4,)


# -- exact mathematics ----------------------------------------------------------
A0, B, C = 0.3, -0.7, 1.9  # y = a + b t + c t^2


def _quadratic(n=400, h=H_S):
    t = np.arange(n) * h + 0.123
    return t, A0 + B * t + C * t**2


def test_backward_on_quadratic():
    t, y = _quadratic()
    m = 5
    H = m * H_S
    out = estimators.differentiate(y, H_S, "backward", H_samples=m)
    assert np.isnan(out.velocity[:m]).all() and np.isnan(out.acceleration[: 2 * m]).all()
    np.testing.assert_allclose(out.velocity[m:], B + 2 * C * (t[m:] - H / 2), atol=1e-9)
    np.testing.assert_allclose(out.acceleration[2 * m :], 2 * C, atol=1e-6)
    np.testing.assert_array_equal(out.position, y)


def test_three_point_on_quadratic():
    t, y = _quadratic()
    m = 5
    out = estimators.differentiate(y, H_S, "three_point", H_samples=m)
    assert np.isnan(out.velocity[: 2 * m]).all() and np.isnan(out.acceleration[: 4 * m]).all()
    np.testing.assert_allclose(out.velocity[2 * m :], B + 2 * C * t[2 * m :], atol=1e-9)
    np.testing.assert_allclose(out.acceleration[4 * m :], 2 * C, atol=1e-6)


def test_window_given_in_seconds_equals_samples():
    a = estimators.create("backward", H_S, H=0.1)
    b = estimators.create("backward", H_S, H_samples=100)
    assert a.params == b.params == {"h": H_S, "H": pytest.approx(0.1), "H_samples": 100}


@pytest.mark.parametrize("n_taps", [20, 200])
def test_algebraic_impulse_response_is_closed_form(n_taps):
    T = n_taps * H_S
    est = estimators.create("algebraic", H_S, T_samples=n_taps)
    est.update(np.zeros(n_taps))
    imp = np.zeros(n_taps)
    imp[0] = 1.0
    out = est.update(imp)
    s = (np.arange(n_taps) + 0.5) / n_taps
    kv = H_S * (36 - 192 * s + 180 * s**2) / T**2
    ka = H_S * (60 - 360 * s + 360 * s**2) / T**3
    np.testing.assert_allclose(out.velocity, kv, rtol=1e-10, atol=1e-12 * np.abs(kv).max())
    np.testing.assert_allclose(out.acceleration, ka, rtol=1e-10, atol=1e-12 * np.abs(ka).max())
    # the general-N construction reproduces the same closed form
    Kc = continuous_kernels(2, T, s * T)
    np.testing.assert_allclose(Kc[1] * H_S, kv, rtol=1e-10)


def test_algebraic_midpoint_leaks_constant_into_acceleration_exact_does_not():
    n_taps, c0 = 200, 0.04
    T = n_taps * H_S
    y = np.full(600, c0)
    mid = estimators.differentiate(y, H_S, "algebraic", T_samples=n_taps)
    exact = estimators.differentiate(y, H_S, "algebraic", T_samples=n_taps, kernel="exact")
    # midpoint rule on the quadratic kernel: sum = -(h^2/24) (K'(T) - K'(0)) = -30 h^2 / T^4
    leak = -30 * H_S**2 / T**4 * c0
    np.testing.assert_allclose(mid.acceleration[n_taps:], leak, rtol=1e-8)
    np.testing.assert_allclose(exact.acceleration[n_taps:], 0.0, atol=1e-9)
    np.testing.assert_allclose(exact.velocity[n_taps:], 0.0, atol=1e-11)


def test_algebraic_exact_kernel_is_exact_on_quadratic():
    t, y = _quadratic(n=300)
    n = 50
    out = estimators.differentiate(y, H_S, "algebraic", T_samples=n, kernel="exact")
    s = slice(n - 1, None)
    np.testing.assert_allclose(out.position[s], y[s], atol=1e-9)
    np.testing.assert_allclose(out.velocity[s], B + 2 * C * t[s], atol=1e-7)
    np.testing.assert_allclose(out.acceleration[s], 2 * C, atol=1e-4)
    assert np.isnan(out.velocity[: n - 1]).all()


def _sm_errors(discretization: str, h: float):
    A, w = 0.04, 2 * np.pi * 0.5  # A w^3 = 1.24 < L = 10
    t = np.arange(int(20 / h)) * h
    y = A * np.sin(w * t)
    out = estimators.differentiate(y, h, "sliding_mode", discretization=discretization)
    s = t >= 5
    return (
        np.max(np.abs(out.velocity[s] - A * w * np.cos(w * t[s]))),
        np.max(np.abs(out.acceleration[s] + A * w * w * np.sin(w * t[s]))),
    )


# Observed orders of the max error (velocity, acceleration) as h halves; see README.
EXPECTED_ORDERS = {"explicit_euler": (1.0, 1.0), "taylor": (2.0, 1.0), "implicit": (1.0, 1.0)}


@pytest.mark.parametrize("discretization", list(EXPECTED_ORDERS))
def test_sliding_mode_converges_with_measured_orders(discretization):
    e1 = np.array(_sm_errors(discretization, 1e-3))
    e2 = np.array(_sm_errors(discretization, 5e-4))
    assert e1[0] < 1e-3 and e1[1] < 0.05  # converged on the steady state
    orders = np.log2(e1 / e2)
    np.testing.assert_allclose(orders, EXPECTED_ORDERS[discretization], atol=0.25)


def test_implicit_sliding_mode_has_no_discretisation_chattering():
    h, A, w = 1e-3, 0.04, 2 * np.pi * 0.5
    t = np.arange(20000) * h
    y = A * np.sin(w * t)
    s = t >= 5
    acc = -A * w * w * np.sin(w * t[s])
    errs = {}
    for d in ("explicit_euler", "implicit"):
        e = estimators.differentiate(y, h, "sliding_mode", discretization=d).acceleration[s] - acc
        errs[d] = e
    # implicit: a smooth lag of one sample, bounded by h * max|y'''|, no switching
    assert np.max(np.abs(errs["implicit"])) <= 1.01 * h * A * w**3
    tv = {d: np.sum(np.abs(np.diff(e))) for d, e in errs.items()}
    assert tv["implicit"] < 0.01 * tv["explicit_euler"]


# -- parameters and non-finite input ----------------------------------------------
@pytest.mark.parametrize(
    ("method", "params", "match"),
    [
        ("backward", {"h": 0.0}, "h must"),
        ("backward", {"h": -1e-3}, "h must"),
        ("backward", {"h": float("nan")}, "h must"),
        ("backward", {"H": 0.5e-3}, "H"),
        ("three_point", {"H_samples": 0}, "H_samples"),
        ("algebraic", {"T_samples": 2}, r"T_samples in \[3"),
        ("algebraic", {"T": 2e-3}, r"T_samples in \[3"),
        ("algebraic", {"kernel": "simpson"}, "kernel"),
        ("sliding_mode", {"L": 0.0}, "L"),
        ("sliding_mode", {"L": -3.0}, "L"),
        ("sliding_mode", {"L": float("inf")}, "L must be finite"),
        ("sliding_mode", {"gains": (1, 2)}, "gains"),
        ("sliding_mode", {"discretization": "rk4"}, "discretization"),
        ("backward", {"Q": 1}, "unknown parameter 'Q'"),
        ("wiener_fir", {"weights": ()}, r"weights must be 1 to 20000 finite values"),
        ("wiener_fir", {"weights": (1.0, float("nan"))}, "weights must be"),
        ("wiener_fir", {"weights": "0.5, -0.5"}, "weights must be .* got a string"),
        ("wiener_fir", {"weights": (1.0, "x")}, "weights must be"),
        ("wiener_fir", {"weights": (0.5, -0.5), "lag_samples": 2}, "lag_samples must be < the 2"),
        ("wiener_fir", {"quantity": "jerk"}, "quantity"),
        ("wiener_fir", {"fit_h": 2e-3}, "fit_h = 0.002 s: these taps were fitted at that period"),
        ("nope", {}, "unknown method 'nope'"),
    ],
)
def test_bad_parameters_raise_valueerror_naming_them(method, params, match):
    params = dict(params)
    h = params.pop("h", H_S)
    with pytest.raises(ValueError, match=match):
        estimators.create(method, h, **params)


@pytest.mark.parametrize(("method", "params"), ALL_VARIANTS)
def test_nonfinite_samples_do_not_poison_state(method, params):
    y = _signal(4000)
    y[1000:1010] = np.nan
    y[1005] = np.inf
    est = estimators.create(method, H_S, **params)
    out = _outputs(est, y)
    assert np.isnan(out[:, 1000:1010]).all()
    span = 4 * params.get("H_samples", 0) + params.get("T_samples", 0) + 1
    span += est.params.get("lag_samples", 0)  # a smoother restarts that many samples late
    span += len(est.params.get("weights", ()))  # a fitted FIR's window
    rows = [0, 1, 2]
    if method == "wiener_fir":  # the derivative its taps were not fitted for is NaN
        rows.remove(3 - estimators.DERIVATIVE_ORDER[est.params["quantity"]])
    assert np.isfinite(out[rows, 1010 + span :]).all()
    assert np.isnan(out[[r for r in (1, 2) if r not in rows]]).all()


# -- the methods beyond the study ---------------------------------------------------
@pytest.mark.parametrize(
    ("method", "params"),
    [
        ("kalman", {"q": 1e3, "r": 1e-10}),
        ("kalman", {"form": "alpha_beta_gamma", "q": 1e3}),
        ("high_gain_observer", {"omega0": 200.0}),
    ],
)
def test_observers_are_exact_on_the_quadratic_their_model_assumes(method, params):
    t, y = _quadratic(n=4000)
    out = estimators.differentiate(y, H_S, method, **params)
    s = slice(3000, None)  # after convergence
    np.testing.assert_allclose(out.position[s], y[s], atol=1e-10)
    np.testing.assert_allclose(out.velocity[s], B + 2 * C * t[s], atol=1e-8)
    np.testing.assert_allclose(out.acceleration[s], 2 * C, atol=1e-6)


def test_alpha_beta_gamma_is_the_kalman_steady_state():
    y = _signal(6000)
    kf = estimators.differentiate(y, H_S, "kalman")
    abg = estimators.differentiate(y, H_S, "kalman", form="alpha_beta_gamma")
    np.testing.assert_allclose(kf.velocity[4000:], abg.velocity[4000:], rtol=1e-6, atol=1e-9)


def test_high_gain_observer_poles_are_binomial():
    from estimators.observers import pole_placement_gain, transition

    h, w0 = 1e-3, 80.0
    K = pole_placement_gain(h, np.exp(-w0 * h))
    A = (np.eye(3) - np.outer(K, [1.0, 0, 0])) @ transition(h)
    np.testing.assert_allclose(np.poly(A), np.poly([np.exp(-w0 * h)] * 3), atol=1e-12)


@pytest.mark.parametrize("d", ["explicit_euler", "taylor", "implicit"])
def test_filtering_differentiator_of_order_zero_is_levants(d):
    y = _signal(5000)
    fd = estimators.differentiate(y, H_S, "filtering_differentiator", n_f=0, discretization=d)
    sm = estimators.differentiate(y, H_S, "sliding_mode", discretization=d)
    # the implicit schemes solve their scalar equation differently (Horner cubic vs the
    # general polynomial): equal to rounding, which the sliding phase scales by 1/(L h^3)
    tol = 1e-10 if d == "implicit" else 1e-12
    for q in ("position", "velocity", "acceleration"):
        a, b = getattr(fd, q), getattr(sm, q)
        np.testing.assert_allclose(a, b, rtol=0, atol=tol * np.abs(b).max())


def test_implicit_filtering_differentiator_does_not_chatter():
    A, w = 0.04, 2 * np.pi * 0.5
    t = np.arange(20000) * H_S
    y = A * np.sin(w * t)
    s = t >= 5
    acc = -A * w * w * np.sin(w * t[s])
    tv = {}
    for d in ("explicit_euler", "implicit"):
        out = estimators.differentiate(y, H_S, "filtering_differentiator", n_f=1, discretization=d)
        e = out.acceleration[s] - acc
        assert np.max(np.abs(e)) < 0.05
        tv[d] = np.sum(np.abs(np.diff(e)))
    assert tv["implicit"] < 0.01 * tv["explicit_euler"]


@pytest.mark.parametrize(
    ("method", "params", "v_tol", "a_tol"),
    [
        ("filtering_differentiator", {"n_f": 1}, 1e-3, 0.05),
        ("filtering_differentiator", {"n_f": 2, "discretization": "taylor"}, 1e-3, 0.05),
        ("tracking_differentiator", {}, 2e-2, 0.1),
    ],
)
def test_nonlinear_differentiators_converge_on_a_sine(method, params, v_tol, a_tol):
    A, w = 0.04, 2 * np.pi * 0.5
    t = np.arange(20000) * H_S
    out = estimators.differentiate(A * np.sin(w * t), H_S, method, **params)
    s = t >= 5
    assert np.max(np.abs(out.velocity[s] - A * w * np.cos(w * t[s]))) < v_tol
    assert np.max(np.abs(out.acceleration[s] + A * w * w * np.sin(w * t[s]))) < a_tol


def test_fhan_reaches_a_constant_and_stays():
    y = np.full(3000, 0.02)
    y[:10] = 0.0
    out = estimators.differentiate(y, H_S, "tracking_differentiator")
    np.testing.assert_allclose(out.position[-500:], 0.02, atol=1e-9)
    np.testing.assert_allclose(out.velocity[-500:], 0.0, atol=1e-7)


@pytest.mark.parametrize(
    ("method", "params", "match"),
    [
        ("kalman", {"q": 0.0}, "q out of range"),
        ("kalman", {"r": -1.0}, "r out of range"),
        ("kalman", {"form": "ukf"}, "form"),
        ("high_gain_observer", {"omega0": 0.0}, "omega0"),
        ("high_gain_observer", {"omega0": 1e5}, "omega0"),
        ("tracking_differentiator", {"r": 0.0}, "r out of range"),
        ("tracking_differentiator", {"h0_samples": 0}, "h0_samples"),
        ("filtering_differentiator", {"n_f": 4}, "n_f out of range"),
        ("filtering_differentiator", {"discretization": "rk4"}, "discretization"),
    ],
)
def test_new_methods_validate_parameters(method, params, match):
    with pytest.raises(ValueError, match=match):
        estimators.create(method, H_S, **params)


def test_history_returns_the_tail_and_block_through_every_move():
    """``extend`` equals ``concat(tail, block)`` for blocks of 1 sample (the buffer's
    room used up and moved back many times) and for blocks larger than its room."""
    rng = np.random.default_rng(3)
    hist = History(100, 2, fill=np.nan)
    kept = np.full((100, 2), np.nan)
    for n in [1] * 300 + [7, 250, 1, 1, 64, 65, 1000] + [1] * 200:
        block = rng.normal(size=(n, 2))
        want = np.concatenate((kept, block))
        np.testing.assert_array_equal(hist.extend(block), want)
        kept = want[-100:]
        np.testing.assert_array_equal(hist.tail, kept)
    assert hist.filled == 100


@pytest.mark.parametrize("name", ["backward", "three_point"])
def test_finite_differences_are_the_array_formulas_bit_for_bit(name):
    """The compiled sample-by-sample differences equal the array formulas of the method
    notes exactly, in any chunking, non-finite samples included."""
    from estimators.finite_difference import backward_difference, three_point_difference

    diff, lags = {"backward": (backward_difference, 1), "three_point": (three_point_difference, 2)}[
        name
    ]
    rng = np.random.default_rng(1)
    y = np.cumsum(rng.normal(size=(3000, 3)), 0) * 1e-3
    y[500, 1], y[900, 2], y[1200, 0] = np.nan, np.inf, -np.inf
    n, h = 7, 1e-3
    H, span = n * h, lags * n
    before = np.full((span, 3), np.nan)
    v = diff(np.concatenate((before, np.where(np.isfinite(y), y, np.nan))), n, H)
    a = diff(np.concatenate((before, v)), n, H)
    est = estimators.create(name, h, H_samples=n)
    parts = [est.update(y[i:j]) for i, j in ((0, 1), (1, 11), (11, 3000))]
    np.testing.assert_array_equal(np.concatenate([p.velocity for p in parts]), v)
    np.testing.assert_array_equal(np.concatenate([p.acceleration for p in parts]), a)
