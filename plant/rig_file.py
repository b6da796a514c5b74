"""Rig description files: a bench's plant, controller, sensor, DAQ and control period in TOML.

Every key has a unit and an allowed range; :func:`load` refuses unknown keys, wrong
types and values out of range with an error naming the key (and the file), and
:func:`default_text` writes the full default file with a comment per key::

    control_h = 0.001        # s
    [plant]
    M = 17.0                 # kg, moving mass (carriage and piston)
    [controller]
    law = "adaptive_twisting"
    [sensor]
    bits = 16
    [daq]
    jitter = 0.0
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from .params import (
    CONTROL_LAWS,
    DEFAULT_HISTORY,
    HISTORY_RANGE,
    ControllerParams,
    DaqParams,
    RigParams,
    SensorParams,
)
from .simulation import CONTROL_H

# key: (unit, what it is, lowest, highest). The ranges are what a bench of this class
# (method notes, section 4) can physically have, wide enough for other benches.
PLANT_KEYS: dict[str, tuple[str, str, float, float]] = {
    "M": ("kg", "moving mass (carriage, piston, load)", 0.1, 1000.0),
    "S": ("m^2", "piston area", 1e-5, 0.1),
    "stroke": ("m", "stroke (positions from mid-stroke)", 0.01, 5.0),
    "b_v": ("N s/m", "viscous friction", 0.0, 1e5),
    "F_coulomb": ("N", "Coulomb (seal) friction", 0.0, 1e4),
    "v_coulomb": ("m/s", "tanh regularisation speed of the Coulomb term", 1e-6, 1.0),
    "V_dead": ("m^3", "dead volume per chamber (ports, hoses)", 1e-7, 1e-2),
    "k_stop": ("N/m", "end-stop stiffness (k_stop / M at most 1e8 1/s^2)", 1e3, 1e10),
    "c_stop": ("N s/m", "end-stop damping", 1e-3, 1e7),
    "p_supply": ("Pa abs", "supply pressure", 1.5e5, 2e6),
    "p_exhaust": ("Pa abs", "exhaust pressure", 5e4, 2e5),
    "T_air": ("K", "air temperature", 200.0, 400.0),
    "r_air": ("J/(kg K)", "gas constant of air", 250.0, 320.0),
    "k_poly": ("1", "polytropic exponent (1: isothermal, 1.4: adiabatic)", 1.0, 1.4),
    "u_max": ("V", "valve command range +-u_max", 0.1, 100.0),
    "q_nominal_lpm": ("L/min (ANR)", "valve flow rating at 7 -> 6 bar abs", 1.0, 1e5),
    "b_critical": ("1", "valve critical pressure ratio (ISO 6358)", 0.01, 0.85),
    "leak_fraction": ("1", "null-spool leak, fraction of full conductance", 1e-6, 0.2),
    "tau_valve": ("s", "valve spool lag (first order)", 1e-4, 0.1),
    "F_load_amplitude": ("N", "perturbation actuator: sinusoid amplitude", 0.0, 1e5),
    "F_load_frequency": ("Hz", "perturbation actuator: sinusoid frequency", 1e-3, 100.0),
    "F_load_step": ("N", "a load step on top (e.g. a payload)", -1e5, 1e5),
    "t_load_step": ("s", "when the load step comes", 0.0, 1e6),
}
CONTROLLER_KEYS: dict[str, tuple[str, str, float, float]] = {
    "lam": ("1/s", "sliding variable sigma = de/dt + lam e", 0.1, 1e4),
    "K0": ("V", "fixed gain r1 (initial gain of the adaptive laws)", 1e-3, 100.0),
    "ratio": ("1", "r2 / r1 (twisting needs 0 < ratio < 1)", 1e-3, 0.999),
    "rate": ("V/s", "adaptive_twisting: rate of gain change", 1e-3, 1e5),
    "mu": ("m/s", "adaptive laws: the vicinity of sigma = 0 aimed for", 1e-6, 10.0),
    "kappa": ("V/(m/s) per s", "plestan2010: adaptation gain", 1e-3, 1e7),
    "K_min": ("V", "adaptive laws: lowest gain", 1e-3, 100.0),
    "K_max": ("V", "adaptive laws: highest gain", 1e-3, 100.0),
    "tau_adapt": ("s", "low-pass of sigma seen by the adaptation (0: none)", 0.0, 10.0),
}
SENSOR_KEYS: dict[str, tuple[str, str, float, float]] = {
    "bits": ("bit", "ADC resolution over the span", 1, 32),
    "span": ("m", "ADC full scale", 1e-3, 10.0),
    "noise_std": ("m", "white noise standard deviation", 0.0, 1e-2),
    "bias": ("m", "constant bias", -1.0, 1.0),
}
DAQ_KEYS: dict[str, tuple[str, str, float, float]] = {
    "jitter": ("1", "each sampling step h (1 + jitter u), u ~ U[-1, 1]", 0.0, 1.0),
    "drop": ("1", "probability that a sample is lost (seq skips it)", 0.0, 0.5),
    "pause_every": ("s", "mean running time between stalls (0: no stalls)", 0.0, 1e6),
    "pause_length": ("s", "each stall's length, no sample taken (0: no stalls)", 0.0, 3600.0),
}
CONTROL_H_RANGE = (1e-5, 0.1)  # s
INTEGER_KEYS = {"bits"}
OPEN_ABOVE = {"jitter"}  # keys whose highest value is excluded (jitter 1: a step of 0)
SECTIONS = {
    "plant": (PLANT_KEYS, RigParams),
    "controller": (CONTROLLER_KEYS, ControllerParams),
    "sensor": (SENSOR_KEYS, SensorParams),
    "daq": (DAQ_KEYS, DaqParams),
}


@dataclass(frozen=True)
class RigDescription:
    """One bench: its plant, position controller, sensor, DAQ and control period (s)."""

    rig: RigParams = field(default_factory=RigParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    daq: DaqParams = field(default_factory=DaqParams)
    control_h: float = CONTROL_H
    source: str | None = None  # the file it came from
    # what the position controller runs on: None, the true state (idealised); else a
    # differentiator as ``"METHOD P=V ..."`` (checked against the registry by service/)
    feedback: str | None = None
    # s of its messages the rig keeps on Zenoh for a service that comes back (0: none;
    # None: the command's default)
    history: float | None = None


def _value(where: str, key: str, v, spec: tuple, integer: bool = False, open_above=False):
    unit, _, lo, hi = spec
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(v, int) if integer else isinstance(v, int | float)
    if isinstance(v, bool) or not ok_type:
        raise ValueError(f"{where}{key} must be {kind} ({unit}), got {v!r}")
    if not (math.isfinite(v) and lo <= v <= hi and not (open_above and v == hi)):
        top = f"< {hi:g}" if open_above else f"{hi:g}"
        shown = "" if unit == "1" else f" {unit}"  # a ratio has no unit to name
        raise ValueError(f"{where}{key} = {v!r} is out of range: allowed {lo:g} .. {top}{shown}")
    return v if integer else float(v)


def checked(name: str | None, key: str, v, where: str = ""):
    """``v`` for ``[name] key`` (``name`` None: a top-level key) checked against the key's
    unit and range, as in a file (the command line's overrides use it too)."""
    if name is None:
        top = HISTORY_RANGE if key == "history" else CONTROL_H_RANGE
        return _value(where, key, v, ("s", "", *top))
    keys = SECTIONS[name][0]
    return _value(f"{where}{name}.", key, v, keys[key], key in INTEGER_KEYS, key in OPEN_ABOVE)


def _section(where: str, name: str, table, keys: dict, cls) -> object:
    if not isinstance(table, dict):
        raise ValueError(f"{where}[{name}] must be a table, got {table!r}")
    values = {}
    allowed = set(keys) | ({"law"} if cls is ControllerParams else set())
    for key, v in table.items():
        if key not in allowed:
            raise ValueError(
                f"{where}unknown key {name}.{key} (allowed: {', '.join(sorted(allowed))})"
            )
        if key == "law":
            if v not in CONTROL_LAWS:
                raise ValueError(
                    f"{where}controller.law must be one of {', '.join(CONTROL_LAWS)}, got {v!r}"
                )
            values[key] = v
            continue
        values[key] = checked(name, key, v, where)
    obj = cls(**values)
    try:
        obj.validate()
    except ValueError as exc:
        raise ValueError(f"{where}[{name}]: {exc}") from None
    return obj


def parse(data: dict, source: str | None = None) -> RigDescription:
    """A description from parsed TOML (``source`` names it in errors)."""
    where = f"{source}: " if source else ""
    sections = {*SECTIONS, "control_h", "feedback", "history"}
    for key in data:
        if key not in sections:
            raise ValueError(f"{where}unknown key {key} (allowed: {', '.join(sorted(sections))})")
    control_h = CONTROL_H
    if "control_h" in data:
        control_h = checked(None, "control_h", data["control_h"], where)
    history = None
    if "history" in data:
        history = checked(None, "history", data["history"], where)
    feedback = data.get("feedback")
    if feedback is not None and not (isinstance(feedback, str) and 0 < len(feedback) <= 200):
        raise ValueError(
            f'{where}feedback must be a text like "sliding_mode L=20" (at most 200 '
            f"characters), got {feedback!r}"
        )
    tables = {
        name: _section(where, name, data.get(name, {}), keys, cls)
        for name, (keys, cls) in SECTIONS.items()
    }
    return RigDescription(
        feedback=feedback,
        history=history,
        rig=tables["plant"],
        controller=tables["controller"],
        sensor=tables["sensor"],
        daq=tables["daq"],
        control_h=control_h,
        source=source,
    )


def load(path: str | Path) -> RigDescription:
    """Read and check a rig description file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"no such rig description file: {path}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path}: not a text (UTF-8) file: {exc.reason} at byte {exc.start}"
        ) from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid TOML: nested too deep") from None
    return parse(data, str(path))


def _line(key: str, value, spec: tuple) -> str:
    unit, what, lo, hi = spec
    text = f'"{value}"' if isinstance(value, str) else repr(value)
    top = f"<{hi:g}" if key in OPEN_ABOVE else f"{hi:g}"
    return f"{f'{key} = {text}':<34}# {unit}: {what} ({lo:g} .. {top})"


def default_text() -> str:
    """The full default description, a comment per key (``derivscope rig --print-config``)."""
    d = RigDescription()
    out = [
        "# derivscope rig description: the simulated bench (plant, position controller,",
        "# sensor, DAQ, control period). SI units; every key optional (defaults below).",
        "# Use: derivscope rig --rig-config THIS.toml (also demo, study, tune).",
        "",
        _line("control_h", d.control_h, ("s", "period of the position loop", *CONTROL_H_RANGE)),
        '# feedback = "sliding_mode L=20"  # the controller runs on this differentiator',
        "#   (METHOD P=V ...: a method of estimators/README.md); absent: the true state",
        f"# {f'history = {DEFAULT_HISTORY:g}':<32}# s: its messages kept on Zenoh for a service",
        f"#   that comes back ({HISTORY_RANGE[0]:g} .. {HISTORY_RANGE[1]:g}; 0: none); absent: "
        f"rig --history's, default {DEFAULT_HISTORY:g}",
        "",
        "[plant]",
    ]
    out += [_line(k, getattr(d.rig, k), spec) for k, spec in PLANT_KEYS.items()]
    out += ["", "[controller]"]
    law = 'law = "' + d.controller.law + '"'
    out.append(f"{law:<34}# one of {', '.join(CONTROL_LAWS)}")
    out += [_line(k, getattr(d.controller, k), spec) for k, spec in CONTROLLER_KEYS.items()]
    out += ["", "[sensor]"]
    out += [_line(k, getattr(d.sensor, k), spec) for k, spec in SENSOR_KEYS.items()]
    out += [
        "",
        "[daq]",
        "# the sampling loop's clock, nominal period h (the defaults: samples at seq h, none",
        "# lost, no stalls); stalls: a Poisson process of mean interval pause_every on the",
        "# loop's running time, each adding pause_length to one step (plant/README.md)",
    ]
    out += [_line(k, getattr(d.daq, k), spec) for k, spec in DAQ_KEYS.items()]
    return "\n".join(out) + "\n"


def _check_tables_cover_the_parameters() -> None:
    """Every parameter of the dataclasses has a key here (run by the tests)."""
    for keys, cls in SECTIONS.values():
        extra = {"law"} if cls is ControllerParams else set()
        missing = {f.name for f in fields(cls)} - set(keys) - extra
        if missing:
            raise AssertionError(f"{cls.__name__}: no rig-file key for {sorted(missing)}")
