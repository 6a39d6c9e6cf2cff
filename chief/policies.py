"""The chief's queries for a learner's policy phi^i: phi^init at the start, phi^b at each period end."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from proto import Guide, Keys, PolicyReply, RejectCounter, layout_mismatch


class PolicyFetcher:
    def __init__(self, session: zenoh.Session, keys: Keys, rejects: RejectCounter, live: Callable[[], set[int]],
                 drain: Callable[[float], None], layout: Callable[[], Guide | None], stop: threading.Event):
        self.session, self.keys, self.rejects, self.stop = session, keys, rejects, stop
        self.live = live  # the live learners
        self.drain = drain  # keeps the chief ingesting while it waits
        self.layout = layout  # the guide whose phi^b layout replies must have (None before guide 0)

    def __call__(self, i: int, period: int | None, timeout: float = 10.0) -> PolicyReply | None:
        """Ask learner i for phi^i (the snapshot it took at t = period * M when `period` is given)."""
        deadline = time.monotonic() + timeout
        guide = self.layout()
        while time.monotonic() < deadline and not self.stop.is_set():
            for reply in self.session.get(self.keys.policy(i), timeout=2.0):
                if reply.ok is None:
                    continue
                pol = self.rejects.decode(PolicyReply, reply.ok.payload.to_bytes(), self.keys.policy(i))
                if pol is None or pol.learner != i:
                    continue
                if guide is not None:
                    bad = layout_mismatch(pol.params, {k: v.shape for k, v in guide.params.items()})
                else:  # guide 0's phi^init: its layout becomes the run's, so it must be one learners accept
                    bad = layout_mismatch(pol.params, {k: v.shape for k, v in pol.params.items()}) \
                        or ("" if pol.params else "no parameters")
                if bad:
                    self.rejects.reject(PolicyReply.KIND, f"learner {i}'s policy does not fit phi^init's layout: {bad}")
                    return None
                if period is None or pol.period >= period:
                    return pol
            if i not in self.live():
                return None
            self.drain(0.05)  # a learner still on its way to the barrier: keep ingesting meanwhile
        return None

