"""Measure the controller's sustained oscillation ("chattering") in a simulated run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .simulation import CONTROL_H, PlantSimulation


@dataclass(frozen=True)
class Chattering:
    """Tracking and chattering figures over the steady state of one run (SI units)."""

    h: float
    f: float
    rms_tracking_error: float  # m, y - y_ref
    position_amplitude: float  # m, RMS of y - y_ref above the cutoff
    velocity_amplitude: float  # m/s, RMS of v - v_ref above the cutoff
    acceleration_amplitude: float  # m/s^2, RMS of a - a_ref above the cutoff
    frequency: float  # Hz, the acceleration error's dominant frequency above the cutoff


def above(x: np.ndarray, h: float, cutoff: float) -> tuple[np.ndarray, np.ndarray]:
    """``x`` (mean removed) with its spectrum below ``cutoff`` Hz set to zero (the
    chattering part of a tracking error), and the magnitude of that spectrum."""
    spec = np.fft.rfft(x - x.mean())
    freq = np.fft.rfftfreq(len(x), h)
    spec[freq < cutoff] = 0
    return np.fft.irfft(spec, len(x)), np.abs(spec)


def measure(
    h: float = 1e-3,
    f: float = 0.5,
    duration: float = 20.0,
    start: float = 5.0,
    cutoff: float = 5.0,
    sim: PlantSimulation | None = None,
    control_h: float | None = CONTROL_H,
) -> Chattering:
    """Simulate ``duration`` s and measure over ``[start, duration]``; the chattering is
    the part of each tracking error above ``cutoff`` Hz (the reference is at most 1 Hz)."""
    sim = sim or PlantSimulation(h=h, f=f, control_h=control_h)
    truth, ref, _ = sim.advance(round(duration / h))
    s = slice(round(start / h), None)
    ey, ev, ea = (
        np.asarray(tr[s, 0] - rf[s, 0])
        for tr, rf in ((truth.y, ref.y), (truth.v, ref.v), (truth.a, ref.a))
    )
    hy, _ = above(ey, h, cutoff)
    hv, _ = above(ev, h, cutoff)
    ha, mag = above(ea, h, cutoff)
    freq = np.fft.rfftfreq(len(ea), h)
    return Chattering(
        h,
        f,
        float(np.sqrt(np.mean(ey**2))),
        float(np.sqrt(np.mean(hy**2))),
        float(np.sqrt(np.mean(hv**2))),
        float(np.sqrt(np.mean(ha**2))),
        float(freq[np.argmax(mag)]),
    )
