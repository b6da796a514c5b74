"""Free loopback ports for the processes derivscope starts (web viewers, embedded Zenoh
peers, tests). Light on purpose: the rig and the service import it too."""

from __future__ import annotations

import random
import socket

# below Linux's ephemeral range (32768-60999): a port handed out here cannot be taken by
# an unrelated `bind(port 0)` (a Zenoh session listening on `:0`) before its user binds it
LOW, HIGH = 20000, 32000


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on right now."""
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(LOW, HIGH)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # a crowded machine
        s.bind((host, 0))
        return s.getsockname()[1]
