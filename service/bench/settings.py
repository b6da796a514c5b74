"""What each bench runs by default: one dataclass per `derivscope bench` sub-command,
the single place its defaults are written (the command line's help reads them). Light:
the parser imports it."""

from __future__ import annotations

from dataclasses import dataclass

STEPS = (1, 5, 10, 20, 30, 50, 60, 80, 100, 120)  # rigs per step of `bench service`
PROBLEMS = ("sine", "triangle", "pop_dyn")  # PyNumDiff's test problems
NOISE_LEVELS = (0.01, 0.1)  # the std of PyNumDiff's white noise on them


@dataclass(frozen=True)
class EstimatorsBench:
    methods: tuple[str, ...] = ("all",)
    samples: int = 1_000_000  # one channel's batch; many channels share it out
    channels: int = 64
    repeat: int = 5  # best of


@dataclass(frozen=True)
class RigBench:
    rigs: tuple[int, ...] = (1, 20)
    seconds: float = 5.0  # simulated, per run (best of 3)
    feedback: tuple[str, ...] = ()  # METHOD [P=V ...]: the loop closed through it


@dataclass(frozen=True)
class ServiceBench:
    steps: tuple[int, ...] = STEPS
    step_seconds: float = 20.0
    workers: int = 0  # 0: one process; N: a router and N members
    overload: int | None = None  # rigs of the overload run (None: the steps)
    overload_seconds: float = 120.0
    latency_only: bool | None = None  # only the latency run (one rig at batch 1)
    plot: str | None = None  # a PNG of latency and CPU against rigs
    out: str | None = None  # the recordings' and logs' folder (None: a temporary one)
    foxglove: bool | None = None  # serve --foxglove too (a WebSocket server, nobody on it)
    mcap: bool | None = None  # serve --mcap too (an MCAP file beside the .rrd)


@dataclass(frozen=True)
class OfflineBench:
    seconds: float = 5.0  # of one 1 kHz rig's stream


@dataclass(frozen=True)
class TuneBench:
    problems: tuple[str, ...] = PROBLEMS
    noise_levels: tuple[float, ...] = NOISE_LEVELS
    pynumdiff: bool = True  # PyNumDiff's own optimiser beside the tuner


@dataclass(frozen=True)
class JitterBench:
    methods: tuple[str, ...] = ("all",)
    jitters: tuple[float, ...] = (0.0, 0.2, 0.5)  # each step h (1 + F u), u in [-1, 1]
    drop: float = 0.01  # the fraction of samples lost at the non-zero jitter levels
    seed: int = 0


ATTACKS = (
    "ghost_members",
    "forged_estimates",
    "tiny_h",
    "h_flip",
    "slot_fill",
    "variant_heavy",
    "flood",
)


@dataclass(frozen=True)
class AttackBench:
    attacks: tuple[str, ...] = ATTACKS
    seconds: float = 15.0  # of each attack
    port: int = 7560  # the first service's; each attack its own, counting up


@dataclass(frozen=True)
class ExportBench:
    types: tuple[str, ...] = ("double", "float")
    seconds: float = 20.0  # of each golden recording of the simulated rig
    h: float = 1e-3  # s: the study's sampling period


LOOP_METHODS = ("backward", "three_point", "algebraic", "sliding_mode", "kalman")
# the closed-loop manual's hand-picked settings (plant/README.md), by method
HAND_PICKED = {
    "three_point": "three_point H=0.005",
    "backward": "backward H=0.005",
    "kalman": "kalman",
    "algebraic": "algebraic T=0.02",
}


@dataclass(frozen=True)
class LoopTuneBench:
    methods: tuple[str, ...] = LOOP_METHODS
    f: float = 0.5  # Hz: the tuning's and the figures' reference frequency
    check_fs: tuple[float, ...] = tuple(round(0.1 * k, 1) for k in range(1, 11))  # the study's
    seeds: tuple[int, ...] = (0, 1)  # of each tuning candidate
    duration: float = 10.0  # s: a tuning candidate's run ...
    start: float = 4.0  # ... scored from this s
    protocol_duration: float = 20.0  # s: the pick's figures, the study's protocol ...
    protocol_start: float = 5.0  # ... from this s, ...
    # ... over these sensor seeds, the same for the pick, the hand-picked setting and the
    # true state (common random numbers), none of the tuning's (a check out of sample)
    protocol_seeds: tuple[int, ...] = (10, 11, 12, 13)
    workers: int = 0  # 0: one per core
