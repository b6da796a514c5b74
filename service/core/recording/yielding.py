"""Where the recording process hands the CPU to a live-path thread that waits for it.

This host's kernel does not preempt a running ``SCHED_IDLE`` task when a live-path
thread wakes on its core: the woken thread waits until the task blocks or yields, or
until the next tick (4 ms at 250 Hz). Measured on the 2-core host, a thread sleeping
1 ms at a time (3000 wakes) beside two ``SCHED_IDLE`` processes: its wakes' p99 lateness
was 0.65 and 3.0 ms with the two spinning, 0.11 ms with them yielding every 15 us or so.
So the recording process's work yields after each hand-over item, between the recorders
an item goes to, and between slices of the Foxglove recorder's per-sample messages: a
woken thread waits for what is left of a slice at most.

A yield, not a pause: a yield when no thread waits returns at once (about 1 us), with the
caches warm. Paused up to 1 ms between slices (waiting for the next hand-over), the
recording process ran each slice on cold caches: 0.22 ms of CPU at the median against
0.075 yielding, 40 ms of CPU a second at one rig against 26, for no fewer live-path
wakes held up by it.
"""

from __future__ import annotations

import os


def yield_cpu() -> None:
    """Hand the CPU to a thread waiting for it on this core, if any."""
    os.sched_yield()
