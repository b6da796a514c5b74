"""The position messages' hand-on (:mod:`service.live.position_drain`): over a real
Zenoh session on loopback, every message reaches the intake's side once and in order,
also in bursts, and the thread ends when its subscriber is undeclared."""

from __future__ import annotations

import threading
import time

import zenoh

from service.core import zenoh_session
from service.live.position_drain import PositionDrain


def test_every_message_is_handed_on_once_in_order_and_the_thread_ends_with_its_subscriber(
    port,
):
    ep = f"tcp/127.0.0.1:{port}"
    got: list[int] = []
    held = threading.Event()  # while set, the hand-on stalls: the channel fills meanwhile

    def take(sample: zenoh.Sample) -> None:
        held.wait(5)
        got.append(int(sample.payload.to_bytes()))

    with (
        zenoh_session.open_session(zenoh_session.make_config([ep])) as sub_side,
        zenoh_session.open_session(zenoh_session.make_config([], [ep])) as pub_side,
    ):
        sub = sub_side.declare_subscriber("drain/test/*", zenoh.handlers.FifoChannel(4096))
        drain = PositionDrain(sub.handler, take).start()
        pub = pub_side.declare_publisher(
            "drain/test/a", congestion_control=zenoh.CongestionControl.BLOCK
        )
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(500):  # a burst into the channel while the hand-on waits
            pub.put(str(i).encode())
        while len(got) < 1 and time.monotonic() < deadline:  # (nothing is taken yet)
            held.set()
            time.sleep(0.001)
            held.clear()
        time.sleep(0.2)  # the burst waits in Zenoh's channel
        held.set()
        while len(got) < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert drain.wakes <= 3  # the first message's wake, then the rest in one go
        for i in range(500, 1000):  # and a stream as it comes
            pub.put(str(i).encode())
        while len(got) < 1000 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == list(range(1000))
        sub.undeclare()
        drain.join(5)
        assert not drain.running
