"""proto/waiting.py: the one wait, on its attempt, its deadline and its stop event."""

from __future__ import annotations

import threading
import time

from proto.waiting import condition_pause, until


def test_returns_the_first_truthy_attempt_and_tries_at_least_once():
    n = iter(range(10))
    assert until(lambda: next(n) >= 3, 5.0, every=0.001) is True
    assert next(n) == 4  # attempts 0..3, no more
    assert until(lambda: "now", 0.0) == "now"  # a zero timeout still tries once
    calls = []
    assert until(lambda: calls.append(1), 0.0) is None and calls == [1]


def test_a_deadline_and_a_stop_end_it_with_none():
    t0 = time.monotonic()
    assert until(lambda: False, 0.3, every=0.05) is None
    assert 0.3 <= time.monotonic() - t0 < 5.0
    stop = threading.Event()
    stop.set()
    t0 = time.monotonic()
    assert until(lambda: False, 60.0, stop) is None and time.monotonic() - t0 < 5.0


def test_a_condition_wakes_it_and_a_notify_before_the_wait_is_not_missed():
    cond = threading.Condition()
    box: list[int] = []
    ready = lambda: bool(box)  # noqa: E731
    pause = condition_pause(cond, ready)
    with cond:
        box.append(1)  # ready before the pause: it must not sleep its whole slice
    t0 = time.monotonic()
    pause(30.0)
    assert time.monotonic() - t0 < 5.0
    box.clear()

    def later() -> None:
        with cond:
            box.append(2)
            cond.notify_all()

    threading.Timer(0.05, later).start()
    t0 = time.monotonic()
    assert until(ready, 60.0, every=30.0, pause=pause) is True and time.monotonic() - t0 < 10.0
