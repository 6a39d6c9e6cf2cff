"""The chief's queries for a learner's policy phi^i: phi^init at the start, phi^b at each period end."""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from proto import Guide, Keys, PolicyReply, RejectCounter, layout_mismatch
from proto.waiting import until


class PolicyFetcher:
    def __init__(self, session: zenoh.Session, keys: Keys, rejects: RejectCounter, live: Callable[[], set[int]],
                 drain: Callable[[float], None], layout: Callable[[], Guide | None], stop: threading.Event):
        self.session, self.keys, self.rejects, self.stop = session, keys, rejects, stop
        self.live = live  # the live learners
        self.drain = drain  # keeps the chief ingesting while it waits
        self.layout = layout  # the guide whose phi^b layout replies must have (None before guide 0)

    def __call__(self, i: int, period: int | None, timeout: float = 10.0) -> PolicyReply | None:
        """Ask learner i for phi^i (the snapshot it took at t = period * M when `period` is given)."""
        guide = self.layout()

        def ask() -> tuple[PolicyReply | None] | None:
            """(the reply,) to keep; (None,) to give up (a bad layout, a learner gone); None to ask again."""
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
                    return (None,)
                if period is None or pol.period >= period:
                    return (pol,)
            return None if i in self.live() else (None,)

        # Between rounds the chief keeps ingesting (a learner may still be on its way to the barrier).
        got = until(ask, timeout, self.stop, every=0.05, pause=self.drain)
        return got[0] if got else None

