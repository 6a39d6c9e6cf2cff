"""One learner's policy shared with others as it learns (the drl method's channel, section 4.3): its
owner publishes phi every few time steps, the others wait for one recent enough and act with it.

`SharedPolicy` is the channel in one process (experiments/serial.py); `ZenohSharedPolicy` the same
over the run's `drl/policy` key, declared on first use, so that a learner whose method never shares
declares nothing.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np
import zenoh

from proto import Keys, PolicyReply, RejectCounter, layout_mismatch
from proto.transport import BLOCK
from proto.waiting import condition_pause, until

log = logging.getLogger("learner")


class SharedPolicy:
    def __init__(self, stop: threading.Event | None = None, ended: Callable[[], bool] = lambda: False):
        """`stop` (a signal) and `ended()` (the run's end) cut a wait short."""
        self.cond = threading.Condition()
        self.newest: PolicyReply | None = None
        self.stop = stop
        self.ended = ended

    def offer(self, pol: PolicyReply) -> None:
        with self.cond:
            if self.newest is None or pol.t > self.newest.t:
                self.newest = pol
                self.cond.notify_all()

    def subscribe(self) -> None:
        """Listen from now on (in one process: always)."""

    def publish(self, learner: int, t: int, period: int, params: dict[str, np.ndarray]) -> None:
        self.offer(PolicyReply(learner=learner, t=t, period=period, params=params))

    def wait(self, t: int, timeout: float) -> PolicyReply | None:
        """The newest policy once there is one of time step t or later (at most `timeout` s: then the
        newest there is, or None)."""
        def recent() -> bool:
            return (self.newest is not None and self.newest.t >= t) or self.ended()

        until(recent, timeout, self.stop, pause=condition_pause(self.cond, recent))
        return self.newest


class ZenohSharedPolicy(SharedPolicy):
    def __init__(self, session: zenoh.Session, keys: Keys, shapes: dict[str, tuple[int, ...]],
                 rejects: RejectCounter, stop: threading.Event, ended: Callable[[], bool]):
        super().__init__(stop, ended)
        self.session, self.key, self.shapes, self.rejects = session, keys.drl_policy, shapes, rejects
        self._pub: zenoh.Publisher | None = None
        self._sub: zenoh.Subscriber | None = None

    def subscribe(self) -> None:
        if self._sub is None:
            self._sub = self.session.declare_subscriber(self.key, self._on_policy)

    def _on_policy(self, sample: zenoh.Sample) -> None:
        pol = self.rejects.decode(PolicyReply, sample.payload.to_bytes(), str(sample.key_expr))
        if pol is None:
            return
        bad = layout_mismatch(pol.params, self.shapes)
        if bad:
            self.rejects.reject(PolicyReply.KIND, f"the shared policy does not fit this one: {bad}")
            return
        self.offer(pol)

    def publish(self, learner: int, t: int, period: int, params: dict[str, np.ndarray]) -> None:
        if self._pub is None:
            self._pub = self.session.declare_publisher(self.key, congestion_control=BLOCK)
        self._pub.put(PolicyReply(learner=learner, t=t, period=period, params=params).encode())

    def wait(self, t: int, timeout: float) -> PolicyReply | None:
        self.subscribe()
        return super().wait(t, timeout)

    def close(self) -> None:
        for d in (self._pub, self._sub):
            if d is not None:
                d.undeclare()
