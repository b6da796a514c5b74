"""Option groups several commands share, and the service configuration they describe
(:func:`service_config`); the sample source they describe is built in :mod:`.sources`.

Defaults shown in help come from the dataclasses that own them
(:class:`~service.core.config.ServiceConfig`, :mod:`plant.params`) or from argparse's
own default (``%(default)s``); ranges are checked at parse time (:mod:`.arg_types`).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable

from plant.params import CONTROL_H, CONTROL_LAWS, ControllerParams, DaqParams, SensorParams

from ..core.config import ServiceConfig
from ..core.feedback import FEEDBACK_TRUTH
from .arg_types import (
    at_least,
    between,
    control_period,
    positive,
    retire,
    rig_count_or_file,
    rig_setting,
    service_setting,
)

LIVE_WINDOW = 10.0  # s of sample time a live view scrolls over (serve, view)
MAX_BATCH = 100_000  # samples per message a publisher takes
DEFAULT_RIGS = 1  # rigs a simulated source runs when --rigs is not given
# the simulated DAQ's flags: option dest -> the rig file's [daq] key
DAQ_FLAGS = {
    "jitter": "jitter",
    "drop": "drop",
    "pause_every": "pause_every",
    "pause_length": "pause_length",
}


class UsageError(ValueError):
    """Options that cannot work together: the command's usage and the message, exit 2."""


def default(cls: type, name: str):
    """The default of the dataclass field ``cls.name`` (what help shows)."""
    return next(f.default for f in dataclasses.fields(cls) if f.name == name)


def add_command(
    subparsers, name: str, run: Callable[[argparse.Namespace], int], help: str, **kwargs
) -> argparse.ArgumentParser:
    """The sub-parser of command ``name``, dispatched to ``run(args)``; a
    :class:`UsageError` that ``run`` raises is reported with this command's usage."""
    kwargs.setdefault("description", help[0].upper() + help[1:] + ".")
    kwargs.setdefault("allow_abbrev", False)  # serve --workers passes options on by name
    p = subparsers.add_parser(name, help=help, **kwargs)
    p.set_defaults(run=run, usage_error=p.error)
    return p


def add_plant_arguments(g, jitter_axis: bool = False) -> None:
    """The simulated bench: ``--rig-config``, ``--control-law``, ``--control-h``, the
    sensor and the DAQ (:func:`add_daq_arguments`); a flag given overrides the rig
    file's value, checked as the file's is."""
    law = default(ControllerParams, "law")
    g.add_argument(
        "--rig-config",
        default=None,
        metavar="FILE",
        help="a rig description (TOML; `derivscope rig --print-config` writes the default)",
    )
    g.add_argument(
        "--control-law",
        choices=CONTROL_LAWS,
        default=None,
        help=f"the plant's position controller (default {law}, the study's; twisting: "
        "fixed gains; plestan2010)",
    )
    g.add_argument(
        "--control-h",
        type=control_period,
        default=None,
        metavar="S|same",
        help=f"the plant's control period, s ({CONTROL_H:g}); h must be a multiple of it; "
        "'same': the controller runs at h",
    )
    sensor = {k: default(SensorParams, k) for k in ("noise_std", "bias", "bits")}
    g.add_argument(
        "--noise",
        type=rig_setting("sensor", "noise_std"),
        default=None,
        metavar="M",
        help=f"sensor noise STD, m ({sensor['noise_std']:g})",
    )
    g.add_argument(
        "--bias",
        type=rig_setting("sensor", "bias"),
        default=None,
        metavar="M",
        help=f"sensor bias, m ({sensor['bias']:g})",
    )
    g.add_argument(
        "--bits",
        type=rig_setting("sensor", "bits"),
        default=None,
        metavar="N",
        help=f"sensor ADC bits over the stroke ({sensor['bits']})",
    )
    add_daq_arguments(g, jitter_axis)


def add_daq_arguments(g, jitter_axis: bool = False) -> None:
    """The simulated DAQ's clock (a rig file's ``[daq]`` keys, checked as the file's are):
    ``--jitter``, ``--drop``, ``--pause-every``, ``--pause-length``. ``jitter_axis``:
    ``--jitter F [F ...]``, several values (a study's axis)."""
    g.add_argument(
        "--jitter",
        type=rig_setting("daq", "jitter"),
        nargs="+" if jitter_axis else None,
        default=None,
        metavar="F",
        help="free-running DAQ: each sampling step is h (1 + F u), u uniform in [-1, 1], "
        f"0 <= F < 1 ({default(DaqParams, 'jitter'):g}: the perfect clock)"
        + ("; several: an axis of the study" if jitter_axis else ""),
    )
    g.add_argument(
        "--drop",
        type=rig_setting("daq", "drop"),
        default=None,
        metavar="P",
        help="DAQ: each sample is lost with probability P, 0 .. 0.5 (never published; seq "
        f"jumps over it) ({default(DaqParams, 'drop'):g})",
    )
    g.add_argument(
        "--pause-every",
        type=rig_setting("daq", "pause_every"),
        default=None,
        metavar="S",
        help="DAQ stalls: mean running time between them, s, a Poisson process; with "
        f"--pause-length ({default(DaqParams, 'pause_every'):g}: none)",
    )
    g.add_argument(
        "--pause-length",
        type=rig_setting("daq", "pause_length"),
        default=None,
        metavar="S",
        help="DAQ stalls: each one's length, s, no sample taken and not counted by seq "
        f"({default(DaqParams, 'pause_length'):g}: none)",
    )


def add_source_arguments(
    p: argparse.ArgumentParser, endless: bool, rig_feedback: bool = True, many_f: bool = False
) -> None:
    """Where samples come from (``rig``, ``demo``, ``tune``). ``endless``: the command
    takes ``--duration 0`` as "until stopped"; ``rig_feedback``: the rigs' ``--feedback
    METHOD [P=V ...]`` (``tune`` has its own ``--feedback``); ``many_f``: ``--f`` takes
    several frequencies (a list, default ``[0.5]``)."""
    g = p.add_argument_group("source")
    g.add_argument(
        "--source",
        choices=["rig", "reference", "replay", "stdin"],
        default="rig",
        help="rig: the simulated bench (%(default)s); reference: the reference trajectory "
        "through the sensor, no dynamics; replay: a recording (--file); stdin: samples "
        "piped in (--format)",
    )
    g.add_argument(
        "--format",
        choices=["csv", "jsonl"],
        default="csv",
        help="stdin: csv, a table as --columns, --units and --delimiter describe, or jsonl, "
        "one JSON object a line (%(default)s)",
    )
    g.add_argument(
        "--file",
        default=None,
        help="replay: a recording or a DAQ's log (a text table: .csv, .tsv, .txt; or .parquet)",
    )
    g.add_argument("--rig-id", default=None, help="replay, stdin: rig id (the file's stem; stdin)")
    _add_log_arguments(g)
    _add_trajectory_arguments(g, endless, many_f)
    _add_rigs_arguments(g, rig_feedback)
    add_plant_arguments(g)


def add_period_argument(g, default: float | list[float] = 1e-3, note: str = "") -> None:
    """``--h``: the sampling period in s (several with a list ``default``: a grid);
    ``note`` ends its help. Given, ``h_given`` is set (a log's source infers it else)."""
    many = isinstance(default, list)
    shown = " ".join(f"{h:g}" for h in default) if many else "%(default)g"
    g.add_argument(
        "--h",
        type=positive(float),
        nargs="+" if many else None,
        default=default,
        action=Given,
        metavar="S",
        help=f"sampling period{'s' if many else ''}, s ({shown}){note}",
    )


class Given(argparse.Action):
    """Stores the value and sets ``<dest>_given``: the option was on the command line."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def add_frequency_argument(
    g, default: float | list[float] = 0.5, what: str = "reference frequency"
) -> None:
    """``--f``: the reference's frequency in Hz (several with a list ``default``)."""
    many = isinstance(default, list)
    shown = f"{default[0]:g} .. {default[-1]:g}" if many else "%(default)g"
    g.add_argument(
        "--f",
        type=positive(float),
        nargs="+" if many else None,
        default=default,
        metavar="HZ",
        help=f"{what.removesuffix('y') + 'ies' if many else what}, Hz ({shown})",
    )


def add_duration_argument(g, what: str = "s of sample time", endless: bool = False) -> None:
    """``--duration`` in s (> 0; with ``endless``, 0 runs until stopped)."""
    g.add_argument(
        "--duration",
        type=at_least(0) if endless else positive(float),
        default=20.0,
        action=Given,
        metavar="S",
        help=f"{what}{'; 0 = endless' if endless else ''} (%(default)g)",
    )


def add_seed_argument(g, what: str = "sensor noise seed") -> None:
    """``--seed``: the sensor noise's seed (a whole number >= 0)."""
    g.add_argument(
        "--seed",
        type=at_least(0, int),
        default=0,
        metavar="N",
        help=f"{what} (%(default)s)",
    )


def add_group_argument(g, what: str = "the group to ask") -> None:
    """``--group``: a service group's name (the configuration's default when absent)."""
    g.add_argument(
        "--group",
        type=service_setting("group", str),
        default=None,
        help=f"{what} ({default(ServiceConfig, 'group')})",
    )


def add_answer_timeout(g, seconds: float) -> None:
    """``--timeout``: how long a query waits for the group's answers, s."""
    g.add_argument(
        "--timeout",
        type=positive(float),
        default=seconds,
        metavar="S",
        help="s to wait for answers (%(default)g)",
    )


def _add_trajectory_arguments(g, endless: bool, many_f: bool = False) -> None:
    """The sampled reference: ``--h``, ``--f``, ``--amplitude``, ``--duration``."""
    add_period_argument(g, note="; replay, stdin: the nominal period (default: the median step)")
    add_frequency_argument(g, [0.5] if many_f else 0.5)
    add_duration_argument(g, endless=endless)
    g.add_argument(
        "--amplitude",
        type=positive(float),
        default=0.04,
        metavar="M",
        help="reference amplitude, m (%(default)g)",
    )


def _add_log_arguments(g) -> None:
    """How a real rig's log is laid out (replay, stdin): ``--columns``, ``--units``,
    ``--delimiter`` (checked at parse time by :mod:`plant.log_reader`)."""
    from plant.log_reader import Delimiter, Units, parse_columns, parse_units

    g.add_argument(
        "--columns",
        type=_parsed_by(parse_columns),
        default=None,
        metavar="t=COL,y=COL",
        help="replay, stdin: the time and position columns, each a header name or a 0-based "
        "index (default: the header's t and y; a headerless log of two columns is t, y)",
    )
    g.add_argument(
        "--units",
        type=_parsed_by(parse_units),
        default=Units(),
        metavar="t=U,y=U",
        help="replay, stdin: the log's units, time s, ms or us, position m, mm or um (%(default)s)",
    )
    g.add_argument(
        "--delimiter",
        choices=[d.value for d in Delimiter],
        default=Delimiter.AUTO.value,
        help="replay, stdin: what separates a text log's values (auto: from its first line: a "
        "tab, else a semicolon, else a comma, else whitespace)",
    )


def _parsed_by(parse: Callable[[str], object]) -> Callable[[str], object]:
    """An argument type whose ValueError argparse shows (as the option's usage error)."""

    def checked(text: str) -> object:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return checked


def _add_rigs_arguments(g, feedback: bool = True) -> None:
    """Which simulated rigs: ``--rigs``, ``--first-rig``, ``--seed``, ``--feedback``
    (with ``feedback``)."""
    add_seed_argument(g, "sensor noise seed, rig i gets seed + i")
    g.add_argument(
        "--rigs",
        nargs="+",
        type=rig_count_or_file,
        default=[str(DEFAULT_RIGS)],
        metavar="N|FILE",
        help=f"number of rigs rig0..rig{{N-1}} ({DEFAULT_RIGS}), or rig description files "
        "(one rig each)",
    )
    g.add_argument(
        "--first-rig",
        type=at_least(0, int),
        default=0,
        metavar="K",
        help="number of the first rig, rig{K}.. (%(default)s)",
    )
    if not feedback:
        return
    g.add_argument(
        "--feedback",
        nargs="+",
        default=None,
        metavar=("METHOD", "P=V"),
        help="close the rig's position loop through the sensor and this differentiator "
        "(e.g. sliding_mode L=20) at the control period, and publish what the loop did; "
        f"'{FEEDBACK_TRUTH}': the true-state controller (the idealised case, the default) "
        "with its loop published",
    )


def add_service_arguments(p: argparse.ArgumentParser, methods: str = "study") -> None:
    """The estimators and their metrics (``serve``, ``demo``, ``study``, ``analyze``);
    ``methods``: the command's default selection."""
    g = p.add_argument_group("estimators and metrics")
    g.add_argument("--config", default=None, metavar="FILE", help="TOML service config")
    g.add_argument(
        "--methods",
        nargs="+",
        default=None,
        metavar="NAME",
        help="methods to run: registry names (e.g. backward sliding_mode) and the words "
        "study (the study's four), all (every causal method), delayed (the smoothers and "
        f"the delayed Jacobi family: their estimates are late); default {methods}",
    )
    g.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="METHOD.PARAM=VALUE",
        help="a method parameter, e.g. sliding_mode.L=20 (repeatable)",
    )
    setting(g, "--window", "metrics_window", "rolling metrics window, s", metavar="S")
    setting(
        g,
        "--smoothed-window",
        "smoothed_window",
        "the smoothed reference's zero-phase fit window, s (its delay is half)",
        metavar="S",
    )
    setting(
        g,
        "--steady-start",
        "steady_start",
        "steady state (metrics) from this sample time, s",
        metavar="S",
    )
    retire(p, "--start", "renamed, use --steady-start")
    setting(
        g, "--metrics-rate", "metrics_rate", "metrics messages per s of sample time", metavar="HZ"
    )
    g.add_argument(
        "--log-interval",
        type=service_setting("log_interval"),
        default=None,
        metavar="S",
        help="s of sample time between Rerun batches (0.1 with a live viewer, 2 for a file "
        "alone; raised with many rigs)",
    )


def setting(g, option: str, name: str, text: str, kind: Callable = float, **kwargs) -> None:
    """``option`` for the :class:`ServiceConfig` field ``name``: checked as the config
    checks it; unset, the config file's value or the field's default (shown)."""
    g.add_argument(
        option,
        type=service_setting(name, kind),
        default=None,
        help=_with_default(text, _shown(default(ServiceConfig, name))),
        **kwargs,
    )


def _with_default(text: str, value: str) -> str:
    """``text (value)``, or inside ``text``'s closing parenthesis: ``text (...; default v)``."""
    if text.endswith(")"):
        return f"{text[:-1]}; default {value})"
    return f"{text} ({value})"


def _shown(value) -> str:
    if isinstance(value, int) and value >= 1 << 20 and value % (1 << 20) == 0:
        return f"{value >> 20} MiB"
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_pacing_arguments(p: argparse.ArgumentParser, speed: float) -> None:
    """``--batch`` and ``--speed`` of a publisher (``rig``: real time, ``demo``: flat out)."""
    p.add_argument(
        "--batch",
        type=between(1, MAX_BATCH, int),
        default=10,
        metavar="N",
        help="samples per message (%(default)s; a free-running DAQ: sampling periods, "
        "so about as many)",
    )
    p.add_argument(
        "--speed",
        type=at_least(0),
        default=speed,
        metavar="X",
        help="x real time; 0 = flat out (%(default)g)",
    )


def add_zenoh_arguments(p: argparse.ArgumentParser, listen: bool) -> None:
    """``--listen``/``--connect``/``--zenoh-config``: a service listens on the default
    endpoint (``listen``), the other tools connect to it."""
    from ..core.zenoh_session import SERVICE_ENDPOINT, add_arguments

    if listen:
        add_arguments(p, listen=[SERVICE_ENDPOINT], connect=[])
    else:
        add_arguments(p, listen=[], connect=[SERVICE_ENDPOINT])


def check_steady_state(
    duration: float, steady_start: float, consequence: str = "every MSE would be NaN"
) -> None:
    """UsageError when a run of ``duration`` s ends before its steady state starts."""
    if steady_start >= duration:
        raise UsageError(
            f"--duration {duration:g} s ends before --steady-start {steady_start:g} s: "
            f"{consequence}; give a longer --duration or an earlier --steady-start"
        )


def service_config(args: argparse.Namespace) -> ServiceConfig:
    """The :class:`~service.core.config.ServiceConfig` the options describe."""
    from ..core import config

    return config.load(
        args.config,
        methods=args.methods,
        params=args.param,
        name=getattr(args, "name", None),
        group=getattr(args, "group", None),
        max_rigs=getattr(args, "max_rigs", None),
        max_payload=getattr(args, "max_payload", None),
        queue_messages=getattr(args, "queue_messages", None),
        queue_bytes=getattr(args, "queue_bytes", None),
        record_rate=getattr(args, "record_rate", None),
        max_gather=getattr(args, "max_gather", None),
        smoothed_window=getattr(args, "smoothed_window", None),
        history=getattr(args, "history", None),
        metrics_window=args.window,
        steady_start=args.steady_start,
        metrics_rate=args.metrics_rate,
        log_interval=args.log_interval,
    )


def estimators_check(m, h: float) -> None:
    """ValueError naming the method when it cannot run at ``h``."""
    import estimators

    try:
        estimators.create(m.method, h, **m.params)
    except ValueError as exc:
        raise ValueError(f"method {m.name!r} at h = {h:g} s: {exc}") from None
