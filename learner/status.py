"""When a learner says how it is: its status at most every --status-period s (the message itself is
its runner's, learner/agent.py), and its rates of updates and environment steps."""

from __future__ import annotations

import time
from collections.abc import Callable


class Rates:
    """Updates and environment steps per second, over windows of at least a second."""

    def __init__(self) -> None:
        self.updates_per_s = 0.0
        self.steps_per_s = 0.0
        self._at = (time.monotonic(), 0, 0)

    def update(self, updates: int, env_steps: int) -> None:
        now = time.monotonic()
        t0, u0, s0 = self._at
        if now - t0 >= 1.0:
            self.updates_per_s = (updates - u0) / (now - t0)
            self.steps_per_s = (env_steps - s0) / (now - t0)
            self._at = (now, updates, env_steps)


class StatusReporter:
    def __init__(self, period: float, send: Callable[[], None]):
        self.period, self.send = period, send
        self._next = 0.0

    def maybe(self, force: bool = False) -> None:
        """`send()` if --status-period s have passed since the last one, or `force`d."""
        now = time.monotonic()
        if force or now >= self._next:
            self.send()
            self._next = now + self.period
