"""The one wait every process uses: an attempt, a deadline and a stop event."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def until(attempt: Callable[[], T], timeout: float, stop: threading.Event | None = None, every: float = 0.2,
          pause: Callable[[float], object] | None = None) -> T | None:
    """Call `attempt()` until it returns something truthy, and return that; None once `stop` is set or
    `timeout` s have passed (after at least one attempt). Between attempts, `pause(s)` for at most
    `every` s: an Event's or a Condition's wait that a notifier cuts short, or a sleep by default. A
    stop is seen within `every` s, so a signal never waits out a timeout."""
    deadline = time.monotonic() + timeout
    while True:
        got = attempt()
        if got:
            return got
        left = deadline - time.monotonic()
        if left <= 0 or (stop is not None and stop.is_set()):
            return None
        (pause or time.sleep)(min(every, left))


def condition_pause(cond: threading.Condition, ready: Callable[[], bool]) -> Callable[[float], object]:
    """A pause for `until` that waits on `cond` unless `ready()` already holds under it (a notify between
    the attempt and the wait is not missed)."""
    def pause(seconds: float) -> None:
        with cond:
            if not ready():
                cond.wait(seconds)

    return pause
