"""The zenoh bus's delivery over a real router: every sample in order, keep-last-one for a slow consumer, and a
close that drops a backlog instead of running it into undeclared publishers."""

from __future__ import annotations

import threading
import time

from common.bus import ZenohBus
from common.config import BusConfig
from tests.procs import Stack

KEY = "test/bus/samples"
SENT = 200


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def _sessions(stack: Stack) -> tuple[ZenohBus, ZenohBus]:
    stack.start("router")
    config = BusConfig(endpoint=stack.endpoint)
    return ZenohBus(config, mode="client"), ZenohBus(config, mode="client")


def test_a_slow_latest_only_subscriber_gets_the_newest_in_order_and_a_plain_one_gets_every_sample(tmp_path):
    stack = Stack(tmp_path)
    producer = consumer = None
    try:
        producer, consumer = _sessions(stack)
        every, newest = [], []

        def slow(key: str, payload: bytes) -> None:
            newest.append(int(payload))
            time.sleep(0.01)  # 100 samples/s at most, against a burst of 200 at once

        consumer.subscribe(KEY, lambda k, p: every.append(int(p)))
        consumer.subscribe(KEY, slow, latest_only=True)
        put = producer.publisher(KEY, control=True)
        time.sleep(0.5)  # the subscriptions reach the router
        for i in range(SENT):
            put(str(i).encode())
        assert _wait(lambda: len(every) == SENT and newest and newest[-1] == SENT - 1, 10.0), (len(every), newest[-3:])
        time.sleep(0.1)
        assert every == list(range(SENT))
        assert newest[-1] == SENT - 1 and all(a < b for a, b in zip(newest, newest[1:], strict=False)), newest
        assert len(newest) < SENT // 4, len(newest)  # the burst took ~1 ms: nearly all of it was replaced
    finally:
        for bus in (producer, consumer):
            if bus is not None:
                bus.close()
        stack.stop()


def test_close_drops_the_backlog_and_no_callback_runs_after_it(tmp_path):
    stack = Stack(tmp_path)
    producer = consumer = None
    try:
        producer, consumer = _sessions(stack)
        handled, started = [], threading.Event()
        echo = consumer.publisher("test/bus/echo")

        def slow(key: str, payload: bytes) -> None:
            started.set()
            time.sleep(0.02)
            echo(payload)  # a callback that publishes, as every node does
            handled.append(int(payload))

        consumer.subscribe(KEY, slow)
        put = producer.publisher(KEY, control=True)
        time.sleep(0.5)
        for i in range(SENT):  # 4 s of work for the callback
            put(str(i).encode())
        assert started.wait(5.0)
        t0 = time.monotonic()
        consumer.close()
        closed_s = time.monotonic() - t0
        n = len(handled)
        time.sleep(0.3)
        assert closed_s < 1.0, closed_s  # the callback under way finishes, the queued ones are dropped
        assert len(handled) == n < SENT // 2, (n, len(handled))
    finally:
        for bus in (producer, consumer):
            if bus is not None:
                bus.close()
        stack.stop()


def test_a_subscription_for_a_while_gets_samples_until_it_ends_and_none_after(tmp_path):
    stack = Stack(tmp_path)
    producer = consumer = None
    try:
        producer, consumer = _sessions(stack)
        seen: list[int] = []
        put = producer.publisher(KEY, control=True)
        end = consumer.subscription(KEY, lambda k, p: seen.append(int(p)))
        time.sleep(0.5)  # the subscription reaches the router
        for i in range(50):
            put(str(i).encode())
        assert _wait(lambda: len(seen) == 50, 5.0), len(seen)
        end()
        end()  # a second end is harmless
        time.sleep(0.3)
        for i in range(50, 100):
            put(str(i).encode())
        time.sleep(0.5)
        assert seen == list(range(50))  # nothing after the end
        # The session goes on: a new one sees the next samples, and close ends it as well.
        again: list[int] = []
        consumer.subscription(KEY, lambda k, p: again.append(int(p)))
        time.sleep(0.5)
        put(b"100")
        assert _wait(lambda: again == [100], 5.0), again
    finally:
        for bus in (producer, consumer):
            if bus is not None:
                bus.close()
        stack.stop()


def test_a_ring_subscription_drops_the_oldest_for_a_slow_observer_and_ends_with_its_thread(tmp_path):
    import pytest

    stack = Stack(tmp_path)
    producer = consumer = None
    try:
        producer, consumer = _sessions(stack)
        with pytest.raises(ValueError, match="ring must hold at least one sample"):
            consumer.subscription(KEY, lambda k, p: None, ring=0)
        seen: list[int] = []
        release = threading.Event()

        def slow(key: str, payload: bytes) -> None:
            release.wait(10.0)  # the observer is stuck on its first sample while 200 more arrive
            seen.append(int(payload))

        put = producer.publisher(KEY, control=True)
        end = consumer.subscription(KEY, slow, ring=8)
        time.sleep(0.5)  # the subscription reaches the router
        put(b"0")
        time.sleep(0.3)
        for i in range(1, 201):
            put(str(i).encode())
        time.sleep(1.0)  # all 200 reach the ring while the observer is stuck
        release.set()
        assert _wait(lambda: seen and seen[-1] == 200, 5.0), seen
        # The first, then only the newest that fit in the ring: the rest were dropped, in order.
        assert seen[0] == 0 and 2 <= len(seen) <= 1 + 8 and seen == sorted(seen), seen
        threads = {t.name for t in threading.enumerate()}
        assert "zenoh-ring" in threads
        end()
        assert "zenoh-ring" not in {t.name for t in threading.enumerate()}  # end joined its thread
        for i in range(201, 211):
            put(str(i).encode())
        time.sleep(0.5)
        assert seen[-1] == 200  # nothing after the end
    finally:
        for bus in (producer, consumer):
            if bus is not None:
                bus.close()
        stack.stop()
