"""Physical parameters of the simulated electropneumatic rig (SI units throughout).

Defaults are of the class of the study's bench (method notes, section 4). Where a value
is not given by the notes it is marked *assumed* with the reason it is plausible.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

CONTROL_H = 1e-3  # s: the position loop's period, the usual rate of such benches
RHO_ANR = 1.185  # kg/m^3, air density at ISO 8778 reference conditions (20 C, 1 atm)
# s of its messages a rig keeps on Zenoh for a service that comes back (0: none), and
# what it keeps when neither its rig file nor the command line says
HISTORY_RANGE = (0.0, 3600.0)
DEFAULT_HISTORY = 30.0


@dataclass(frozen=True)
class RigParams:
    """The bench. Positions are measured from mid-stroke (``y = 0``)."""

    # load carriage and main actuator
    M: float = 17.0  # kg, moving mass (notes)
    S: float = 4.5e-3  # m^2, piston area (notes; 80 mm bore less the rod)
    stroke: float = 0.5  # m (notes)
    b_v: float = 70.0  # N s/m, viscous friction (notes)
    F_coulomb: float = 100.0  # N, seal friction; notes: 50-200 N for an 80 mm bore
    v_coulomb: float = 1e-3  # m/s, assumed: tanh regularisation of the Coulomb term
    V_dead: float = 5e-5  # m^3, assumed: 50 cm^3 of dead volume (ports, hoses) per chamber
    # end stops at +-stroke/2: assumed stiff spring-damper (steel stop with a pad)
    k_stop: float = 1e7  # N/m
    c_stop: float = 5e3  # N s/m
    # air and supply
    p_supply: float = 7e5  # Pa abs (notes)
    p_exhaust: float = 1e5  # Pa abs (notes)
    T_air: float = 293.0  # K (notes)
    r_air: float = 287.0  # J/(kg K) (notes)
    k_poly: float = 1.2  # polytropic exponent (notes)
    # servodistributors: ISO 6358 orifices, one valve per chamber
    u_max: float = 10.0  # V, command range +-u_max (notes)
    q_nominal_lpm: float = 700.0  # L/min (ANR) at 6 bar gauge in, 1 bar drop (the class's rating)
    b_critical: float = 0.3  # assumed critical pressure ratio, typical of spool valves
    leak_fraction: float = 0.005  # assumed: 0.5 % of full conductance leaks at the null spool
    tau_valve: float = 2e-3  # s, assumed first-order spool lag (~80 Hz bandwidth; notes 50-150)
    # perturbation actuator (notes)
    F_load_amplitude: float = 500.0  # N
    F_load_frequency: float = 0.17  # Hz
    # a load step on top (e.g. a payload put on the carriage); none by default
    F_load_step: float = 0.0  # N
    t_load_step: float = 0.0  # s

    @property
    def sonic_conductance(self) -> float:
        """ISO 6358 ``C`` (m^3/(s Pa)) that passes ``q_nominal_lpm`` at 7 -> 6 bar abs."""
        p1, p2 = 7e5, 6e5
        ratio = (p2 / p1 - self.b_critical) / (1.0 - self.b_critical)
        subsonic = math.sqrt(1.0 - ratio * ratio)
        return (self.q_nominal_lpm / 1000.0 / 60.0) / (p1 * subsonic)

    def validate(self) -> None:
        """ValueError naming the first parameter that is not physical."""
        for f in fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise ValueError(f"rig parameter {f.name} must be finite, got {v!r}")
            zero_ok = {"F_coulomb", "F_load_amplitude", "b_v", "F_load_step", "t_load_step"}
            if f.name == "F_load_step":
                continue  # a step either way
            if v < 0 or (v == 0 and f.name not in zero_ok):
                raise ValueError(f"rig parameter {f.name} must be > 0, got {v!r}")
        if not self.p_exhaust < self.p_supply:
            raise ValueError("p_exhaust must be below p_supply")
        if not 0 < self.b_critical < 6 / 7:  # the rating point (7 -> 6 bar) is subsonic
            raise ValueError(f"b_critical must be in (0, 6/7), got {self.b_critical}")
        omega = math.sqrt(self.k_stop / self.M)  # an end stop's natural frequency, rad/s
        if omega * 1e-4 > 1.0:  # the 0.1 ms RK4 step must resolve it
            raise ValueError(
                f"k_stop / M = {self.k_stop / self.M:.3g} 1/s^2 is too stiff for the 0.1 ms "
                "integration step (at most 1e8: soften k_stop or add mass)"
            )

    def as_dict(self) -> dict:
        return asdict(self)


CONTROL_LAWS = ("adaptive_twisting", "twisting", "plestan2010")


@dataclass(frozen=True)
class ControllerParams:
    """Position controller: twisting sliding mode on ``sigma = de/dt + lam e``.

    ``u = -K (sign(sigma) + ratio sign(dsigma/dt))`` (V), ``0 < ratio < 1`` (the
    twisting condition ``r1 = K > r2 = ratio K``), computed from the true states at each
    control instant and held over the control period. The gain ``K``:

    - ``adaptive_twisting`` (default, the study's controller class; Taleb, Levant and
      Plestan 2013): ``dK/dt = rate sign(|sigma| - mu)``, kept in ``[K_min, K_max]``:
      the gain climbs at a constant rate while the sliding variable is outside the
      vicinity ``mu`` and decreases inside it, so it follows the disturbance instead of
      staying at its worst case (the non-overestimating adaptation of Shtessel, Taleb
      and Plestan 2012, applied to twisting);
    - ``twisting``: ``K = K0`` fixed;
    - ``plestan2010``: ``dK/dt = kappa |sigma| sign(|sigma| - mu)`` (Plestan et al. 2010).

    The adaptive laws start from ``K0``.
    """

    law: str = "adaptive_twisting"
    lam: float = 30.0  # 1/s
    K0: float = 3.0  # V: the fixed gain r1 (and the adaptive laws' initial gain)
    ratio: float = 0.5  # r2 / r1
    rate: float = 5.0  # V/s: adaptive_twisting's rate of gain change
    mu: float = 0.015  # m/s: the vicinity of sigma = 0 the adaptive laws aim for
    kappa: float = 2000.0  # V/(m/s) per s: plestan2010's adaptation gain
    K_min: float = 1.5  # V
    K_max: float = 6.6  # V: K (1 + ratio) stays within the valve's +-10 V
    tau_adapt: float = 0.05  # s: low-pass of sigma seen by the adaptation (0: sigma itself)

    def validate(self) -> None:
        """ValueError naming the first setting that cannot work."""
        if self.law not in CONTROL_LAWS:
            raise ValueError(
                f"controller law must be one of {', '.join(CONTROL_LAWS)}, got {self.law!r}"
            )
        if not (math.isfinite(self.tau_adapt) and self.tau_adapt >= 0):
            raise ValueError(f"controller parameter tau_adapt must be >= 0 s, got {self.tau_adapt}")
        for name in ("lam", "K0", "rate", "mu", "kappa", "K_min", "K_max"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"controller parameter {name} must be finite and > 0, got {v!r}")
        if not 0 < self.ratio < 1:
            raise ValueError(f"twisting needs 0 < ratio < 1 (r1 > r2 > 0), got {self.ratio!r}")
        if not self.K_min <= self.K_max:
            raise ValueError(f"K_min ({self.K_min}) must not exceed K_max ({self.K_max})")
        if self.law != "twisting" and not self.K_min <= self.K0 <= self.K_max:
            raise ValueError(f"K0 ({self.K0}) must be in [K_min, K_max] for an adaptive law")


@dataclass(frozen=True)
class SensorParams:
    """Position sensor: 16-bit ADC over the stroke (7.6 um steps), white noise, bias."""

    bits: int = 16
    span: float = 0.5  # m, the ADC's full scale (the stroke)
    noise_std: float = 5e-6  # m, assumed: below one LSB, as for a good linear potentiometer
    bias: float = 0.0  # m

    @property
    def step(self) -> float:
        """Quantisation step (m)."""
        return self.span / 2**self.bits

    def validate(self) -> None:
        """ValueError naming the first parameter out of range."""
        if not (isinstance(self.bits, int) and 1 <= self.bits <= 32):
            raise ValueError(f"sensor bits must be an integer in [1, 32], got {self.bits!r}")
        if not (math.isfinite(self.span) and self.span > 0):
            raise ValueError(f"sensor span must be > 0 m, got {self.span!r}")
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"sensor noise_std must be >= 0 m, got {self.noise_std!r}")
        if not math.isfinite(self.bias):
            raise ValueError(f"sensor bias must be finite, got {self.bias!r}")


@dataclass(frozen=True)
class DaqParams:
    """The data acquisition's clock (``plant/daq.py``): a free-running sampling loop of
    nominal period ``h``. The defaults are a perfect clock (samples at ``seq h``, none
    lost, no stalls).

    - ``jitter`` F in [0, 1): step ``i`` is ``h (1 + F u_i)``, ``u_i ~ U[-1, 1]``
      independent; the instants are the running sum of the steps (no clock behind them);
    - ``drop`` P in [0, 0.5]: each sample is lost with probability P (never published;
      ``seq`` jumps over it);
    - ``pause_every``, ``pause_length`` (s; both 0: no stalls): the loop stalls at the
      events of a Poisson process of rate ``1 / pause_every`` on its running time (the
      time it spends sampling, stalls excluded), each stall adding ``pause_length`` to
      the step it falls in; no sample is taken during a stall and ``seq`` does not count
      it.
    """

    jitter: float = 0.0  # 1, relative half-width of each step's spread
    drop: float = 0.0  # 1, probability that a sample is lost
    pause_every: float = 0.0  # s, mean running time between stalls (0: no stalls)
    pause_length: float = 0.0  # s, each stall's length

    @property
    def on_grid(self) -> bool:
        """True when the samples are at ``seq h`` exactly (no jitter, no stalls)."""
        return self.jitter == 0 and self.pause_every == 0

    def validate(self) -> None:
        """ValueError naming the first setting out of range."""
        for name in ("jitter", "drop", "pause_every", "pause_length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"daq {name} must be a finite number, got {v!r}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"daq jitter must be in [0, 1) (steps h (1 +- F)), got {self.jitter}")
        if not 0 <= self.drop <= 0.5:
            raise ValueError(f"daq drop must be a probability in [0, 0.5], got {self.drop}")
        if self.pause_every < 0 or self.pause_length < 0:
            raise ValueError(
                f"daq pause_every and pause_length must be >= 0 s, got {self.pause_every} "
                f"and {self.pause_length}"
            )
        if (self.pause_every > 0) != (self.pause_length > 0):
            raise ValueError(
                "daq pauses need both pause_every and pause_length > 0 (both 0: no pauses), "
                f"got pause_every = {self.pause_every} s, pause_length = {self.pause_length} s"
            )
