"""`derivscope analyze`: frequency response, cutoff, group delay and noise gain of every
method, and a ranking at one operating point.

Linear methods (``Estimator.linear``): from the impulse response ``g`` after warm-up,
``G(w) = sum_k g[k] exp(-j w k h)``, exact. Nonlinear ones: by simulation, the
fundamental (least squares on sin/cos) of the steady-state response to
``A sin(w t)`` (a describing function: it depends on ``A``), and the noise gain from the
response to ``A sin + white noise`` minus the noise-free response.

Figures are relative to the ideal differentiator: ``G / (jw)^n`` for derivative ``n``;
cutoff = the lowest frequency where ``|G / (jw)^n|`` falls below -3 dB; group delay
= ``-d arg(G / (jw)^n) / dw`` (s); noise gain = output STD per unit STD of white input
noise (1/s for velocity, 1/s^2 for acceleration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import estimators

from ..core.config import MethodConfig

QUANTITIES = estimators.QUANTITIES
DERIVATIVE_ORDER = estimators.DERIVATIVE_ORDER


@dataclass
class Response:
    """Frequency response of one quantity of one method on ``freqs`` (Hz)."""

    method: str
    quantity: str
    freqs: np.ndarray
    G: np.ndarray  # complex, relative to the ideal differentiator
    noise_gain: float
    measured: bool  # True: by simulation (nonlinear method)

    def cutoff(self) -> float:
        """Lowest frequency (Hz) where the relative gain falls below -3 dB (nan if none),
        interpolated in log frequency."""
        db = 20 * np.log10(np.maximum(np.abs(self.G), 1e-300))
        out = np.flatnonzero(db < -3.0)
        if not out.size:
            return math.nan
        i = out[0]
        if i == 0:
            return float(self.freqs[0])
        lf = np.log(self.freqs[i - 1 : i + 1])
        return float(np.exp(np.interp(-3.0, [db[i], db[i - 1]], [lf[1], lf[0]])))

    def peak_db(self) -> float:
        """Largest relative gain (dB): the overshoot above the ideal differentiator."""
        return float(20 * np.log10(np.abs(self.G).max()))

    def group_delay(self, f: float) -> float:
        """``-d arg(G_rel)/dw`` at ``f`` Hz (s), from the unwrapped phase."""
        phase = np.unwrap(np.angle(self.G))
        w = 2 * np.pi * self.freqs
        return float(-np.interp(2 * np.pi * f, w[1:-1], np.gradient(phase, w)[1:-1]))


def _warmup(h: float) -> int:
    """Samples to let a method forget its start (5 s: longer than any default window)."""
    return max(int(5.0 / h), 1)


def linear_response(
    m: MethodConfig, h: float, freqs: np.ndarray, length: int = 1 << 15
) -> dict[str, Response]:
    """Exact response of a linear method from its impulse response after warm-up."""
    warm = _warmup(h)
    y = np.zeros(warm + length)
    base = estimators.differentiate(y, h, m.method, **m.params)
    y[warm] = 1.0
    imp = estimators.differentiate(y, h, m.method, **m.params)
    out = {}
    k = np.arange(length)
    for q in QUANTITIES:
        g = (getattr(imp, q) - getattr(base, q))[warm:]
        w = 2 * np.pi * freqs
        if np.isnan(g).all():  # a quantity the method does not estimate
            nan = np.full(len(freqs), np.nan, dtype=complex)
            out[q] = Response(m.name, q, freqs, nan, math.nan, False)
            continue
        g = np.nan_to_num(g)
        G = np.exp(-1j * np.outer(w, k) * h) @ g
        ideal = (1j * w) ** DERIVATIVE_ORDER[q]
        out[q] = Response(m.name, q, freqs, G / ideal, float(np.sqrt(np.sum(g * g))), False)
    return out


def measured_response(
    m: MethodConfig,
    h: float,
    freqs: np.ndarray,
    f_noise: float = 0.5,
    amplitude: float = 0.04,
    noise: float = 5e-6,
    seconds: float = 10.0,
) -> dict[str, Response]:
    """Describing-function response of a nonlinear method to ``amplitude sin`` (m), and
    its noise gain for white noise of ``noise`` (m) on a sine at ``f_noise`` Hz."""
    warm = _warmup(h)
    G = {q: np.empty(len(freqs), complex) for q in QUANTITIES}
    for i, f in enumerate(freqs):
        n = warm + max(int(seconds / h), int(4 / (f * h)))
        t = np.arange(n) * h
        w = 2 * np.pi * f
        out = estimators.differentiate(amplitude * np.sin(w * t), h, m.method, **m.params)
        tt = t[warm:]
        basis = np.column_stack([np.sin(w * tt), np.cos(w * tt)])
        for q in QUANTITIES:
            coef, *_ = np.linalg.lstsq(basis, getattr(out, q)[warm:], rcond=None)
            # A sin -> a sin + b cos = A Im(G e^{jwt}) with G = (a + j b) / A
            G[q][i] = (coef[0] + 1j * coef[1]) / amplitude / (1j * w) ** DERIVATIVE_ORDER[q]
    f0 = f_noise
    n = warm + int(seconds / h)
    t = np.arange(n) * h
    clean = amplitude * np.sin(2 * np.pi * f0 * t)
    rng = np.random.default_rng(0)
    a = estimators.differentiate(clean, h, m.method, **m.params)
    b = estimators.differentiate(clean + noise * rng.standard_normal(n), h, m.method, **m.params)
    out = {}
    for q in QUANTITIES:
        gain = float(np.std((getattr(b, q) - getattr(a, q))[warm:]) / noise)
        out[q] = Response(m.name, q, freqs, G[q], gain, True)
    return out


def response(
    m: MethodConfig, h: float, freqs: np.ndarray, f_op: float = 0.5
) -> dict[str, Response]:
    """Exact (linear method) or measured (nonlinear) response of ``m`` at period ``h``."""
    if estimators.method_class(m.method).linear:
        return linear_response(m, h, freqs)
    return measured_response(m, h, freqs, f_noise=f_op)


def plot(responses: list[dict[str, Response]], path, names: list[str]) -> None:
    """Amplitude (dB) and phase (deg) relative to the ideal differentiator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from viewer import style

    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    for resp in responses:
        c = tuple(x / 255 for x in style.method_color(names.index(resp["velocity"].method)))
        for j, q in enumerate(QUANTITIES):
            r = resp[q]
            ls = "--" if r.measured else "-"
            axes[0, j].semilogx(r.freqs, 20 * np.log10(np.abs(r.G)), ls, color=c, label=r.method)
            axes[1, j].semilogx(r.freqs, np.degrees(np.unwrap(np.angle(r.G))), ls, color=c)
            axes[0, j].set_title(f"{q}: |G / (jw)^{DERIVATIVE_ORDER[q]}| (dB)")
            axes[1, j].set_title(f"{q}: phase of G / (jw)^{DERIVATIVE_ORDER[q]} (deg)")
    for ax in axes.flat:
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylim(-60, 20)
    axes[0, 1].set_ylim(-60, 20)
    axes[1, 0].set_xlabel("f (Hz)")
    axes[1, 1].set_xlabel("f (Hz)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("relative to the ideal differentiator; dashed: measured (nonlinear)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
