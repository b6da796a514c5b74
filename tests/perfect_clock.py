"""The simulated sources' streams on a perfect clock, for ``tests/data/perfect_clock.npz``.

That file holds what the code made of these runs before the DAQ had a clock of its own
(commit fe04f11); ``tests/test_daq_clock.py`` checks that the default DAQ (no jitter,
no loss, no stalls) still gives it bit for bit. This module uses only what that code
had, so the file can be written again from it::

    git archive fe04f11 | tar -x -C OLD && cp tests/perfect_clock.py OLD/tests/
    PYTHONPATH=OLD python -m tests.perfect_clock tests/data/perfect_clock.npz
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from plant.sources import ReferenceSource, SimulatedRig

FILE = Path(__file__).with_name("data") / "perfect_clock.npz"
READS = (7, 100, 33)  # samples per read, in turn (blocks that do not divide the run)
CASES = {
    "open_h1ms": lambda: SimulatedRig(h=1e-3, duration=0.4, rigs=2, seed=3),
    "open_h5ms": lambda: SimulatedRig(h=5e-3, duration=0.6, rigs=2, seed=1, f=0.7),
    "truth_loop_h2ms": lambda: SimulatedRig(h=2e-3, duration=0.4, feedback_name="truth"),
    "coupled_h5ms": lambda: SimulatedRig(h=5e-3, duration=0.5, control_h=None, seed=2),
    "reference": lambda: ReferenceSource(h=1e-3, duration=0.3, rigs=2, seed=5),
}


def streams() -> dict[str, np.ndarray]:
    """Every case's stream, per rig: seq, t, y, analytic and truth (and loop) arrays."""
    out: dict[str, np.ndarray] = {}
    for case, make in CASES.items():
        src, batches, i = make(), [], 0
        while read := src.read(READS[i % len(READS)]):
            batches += read
            i += 1
        for rig in src.rig_ids:
            mine = [b for b in batches if b.rig == rig]
            key = f"{case}/{rig}/"
            out[key + "seq"] = np.array([b.seq for b in mine])
            for name in ("t", "y"):
                out[key + name] = np.concatenate([getattr(b, name) for b in mine])
            for group in ("analytic", "truth", "loop"):
                if getattr(mine[0], group) is None:
                    continue
                fields = ("u", "sigma", "e") if group == "loop" else ("y", "v", "a")
                for q in fields:
                    out[f"{key}{group}_{q}"] = np.concatenate(
                        [getattr(getattr(b, group), q) for b in mine]
                    )
    return out


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **streams())
