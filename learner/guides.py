"""What a learner hears from its chief: guides, the exit message, the acknowledgements of its step
account, and whether the chief is alive.

Guide k = (k, b, beta, phi^b) and the budget (t_stop) arrive on Zenoh threads; the callbacks only check
and hand them over under a condition, and the time-step loop takes the newest between time steps
(`take`, `take_budget`), or waits for them at the period barrier (`wait_for`). docs/design.md, "The
period protocol".
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from learner.stops import PeerLost
from proto import Budget, Control, EvalAck, Guide, Keys, RejectCounter, StepsAck, layout_mismatch
from proto.transport import token_present
from proto.waiting import condition_pause, until

log = logging.getLogger("learner")
NUDGE_S = 5.0  # at the barrier: resend the report and ask for the current guide this often
POLL_S = 0.2  # the longest a wait here sleeps before it looks at the stop event again (a signal)


class GuideInbox:
    def __init__(self, session: zenoh.Session, keys: Keys, learners: int, period: int, peer_timeout: float,
                 param_shapes: dict[str, tuple[int, ...]], stop: threading.Event):
        self.session = session
        self.keys = keys
        self.learners = learners
        self.period = period
        self.peer_timeout = peer_timeout
        self.param_shapes = param_shapes
        self.rejects = RejectCounter(log)
        self.cond = threading.Condition()  # also woken by the exit message and the chief's departure
        self.newest: Guide | None = None
        self.applied: Guide | None = None
        self.budget: Budget | None = None  # the newest budget heard (the highest seq)
        self.budget_applied: Budget | None = None
        self.exit_requested = threading.Event()
        self.stop = stop  # a signal: every wait here ends within POLL_S s
        self._chief_lost_at: float | None = None
        self.chief_returns = 0  # how often the chief came back after it was gone (a restart, a lapse)
        self._returns_seen = 0
        self._asked_at = 0.0
        self.decls = [
            session.declare_subscriber(keys.guide, self._on_guide),
            session.declare_subscriber(keys.budget, self._on_budget),
            session.declare_subscriber(keys.control, self._on_control),
            session.liveliness().declare_subscriber(keys.alive("chief", 0), self._on_chief_alive, history=True),
        ]

    # --- Zenoh callbacks (decode and hand over; no work here) ------------------------------------
    def _on_guide(self, sample: zenoh.Sample) -> None:
        g = self.rejects.decode(Guide, sample.payload.to_bytes(), str(sample.key_expr))
        if g is not None:
            self.offer(g)

    def offer(self, g: Guide) -> None:
        if not -1 <= g.best < self.learners:
            self.rejects.reject(Guide.KIND, f"best learner {g.best} outside the run")
            return
        bad = layout_mismatch(g.params, self.param_shapes)
        if bad:
            self.rejects.reject(Guide.KIND, f"phi^b does not fit this policy: {bad}")
            return
        if g.t != g.period * self.period:
            self.rejects.reject(Guide.KIND, f"guide {g.period} is for t = {g.t}, not {g.period} x M = "
                                f"{g.period * self.period}")
            return
        with self.cond:
            if self.newest is None or g.period > self.newest.period:
                self.newest = g
                self.cond.notify_all()

    def _on_budget(self, sample: zenoh.Sample) -> None:
        b = self.rejects.decode(Budget, sample.payload.to_bytes(), str(sample.key_expr))
        if b is not None:
            self.offer_budget(b)

    def offer_budget(self, b: Budget) -> None:
        """The newest budget by seq (the same seq again: a chief that began afresh)."""
        with self.cond:
            if self.budget is None or b.seq >= self.budget.seq:
                self.budget = b
                self.cond.notify_all()

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = self.rejects.decode(Control, sample.payload.to_bytes(), str(sample.key_expr))
        if msg is not None and msg.command == "exit":
            self.exit_requested.set()
            with self.cond:
                self.cond.notify_all()

    def _on_chief_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            if self._chief_lost_at is not None:
                self.chief_returns += 1
            self._chief_lost_at = None
        else:
            self._chief_lost_at = time.monotonic()
            with self.cond:
                self.cond.notify_all()

    def on_acks(self, i: int, steps: Callable[[StepsAck], None], evals: Callable[[EvalAck], None] | None) -> None:
        """Hand learner i's acknowledgements, of its Steps (learner/steps.py) and of its evaluation results
        (learner/evaluator.py), to those who wait for them, on Zenoh's thread."""
        def taker(kind: type, take: Callable) -> Callable[[zenoh.Sample], None]:
            def on(sample: zenoh.Sample) -> None:
                ack = self.rejects.decode(kind, sample.payload.to_bytes(), str(sample.key_expr))
                if ack is not None and ack.learner == i:
                    take(ack)
            return on

        self.decls.append(self.session.declare_subscriber(self.keys.steps_ack(i), taker(StepsAck, steps)))
        if evals is not None:
            self.decls.append(self.session.declare_subscriber(self.keys.eval_ack(i), taker(EvalAck, evals)))

    # --- for the time-step loop ------------------------------------------------------------------
    def chief_came_back(self) -> bool:
        """True once for each return of the chief (a restart, a lapse of the link) since the last call."""
        seen, self._returns_seen = self._returns_seen, self.chief_returns
        return seen != self.chief_returns

    def check_chief(self) -> None:
        """Raise PeerLost once the chief has been gone for --peer-timeout s. While it seems gone, ask
        the network about once a second: after a lapse of this learner's own link the router reports
        the chief's token gone and does not announce it again when the link is back."""
        lost = self._chief_lost_at
        if lost is None:
            return
        now = time.monotonic()
        if now - self._asked_at >= 1.0:
            self._asked_at = now
            if token_present(self.session, self.keys.alive("chief", 0), timeout=1.0):
                log.info("the chief of run %s is still there", self.keys.run)
                self._chief_lost_at = None
                self.chief_returns += 1
                return
        if now - lost > self.peer_timeout:
            raise PeerLost(f"the chief of run {self.keys.run} has been gone for {self.peer_timeout:.0f} s")

    def take(self) -> Guide | None:
        """The newest guide if the loop has not applied it yet (it is applied from now on)."""
        with self.cond:
            g = self.newest
        if g is None or g is self.applied:
            return None
        self.applied = g
        return g

    def take_budget(self) -> Budget | None:
        """The newest budget if the loop has not applied it yet."""
        with self.cond:
            b = self.budget
        if b is None or b is self.budget_applied:
            return None
        self.budget_applied = b
        return b

    def holds_budget_of(self, g: Guide | None) -> bool:
        """A budget at least as new as the one guide g was given with."""
        return g is not None and self.budget is not None and self.budget.seq >= g.budget_seq

    def wait(self, ready: Callable[[], bool], timeout: float, tick: Callable[[], None]) -> bool:
        """Wait until `ready()` (checked under the condition), the exit message, or `timeout` s;
        `tick()` at least every POLL_S s (status). False on timeout. Raises PeerLost."""
        def done() -> bool:
            with self.cond:
                return ready() or self.exit_requested.is_set() or self.stop.is_set()

        wait = condition_pause(self.cond, lambda: ready() or self.exit_requested.is_set() or self.stop.is_set())

        def pause(seconds: float) -> None:
            wait(seconds)
            # Outside the condition: the Zenoh callbacks that take it must never wait on a query.
            self.check_chief()
            tick()

        return until(done, timeout, every=POLL_S, pause=pause) is not None

    def wait_for(self, period: int, timeout: float, tick: Callable[[], None], resend: Callable[[], None]) -> None:
        """The period barrier: wait for guide `period` (or newer), at most `timeout` s.

        A report or a guide lost in a lapse of a link would hold the barrier to its timeout: every
        NUDGE_S s this `resend`s the learner's report (the chief keeps one per learner and period) and
        asks the chief for its current guide."""
        nudged = [time.monotonic()]

        def tick_and_nudge() -> None:
            tick()
            if time.monotonic() - nudged[0] >= NUDGE_S:
                nudged[0] = time.monotonic()
                resend()
                self.ask_current()

        if not self.wait(lambda: self.newest is not None and self.newest.period >= period
                         and self.holds_budget_of(self.newest), timeout, tick_and_nudge):
            log.warning("no guide %d after %.0f s: going on with guide %d", period, timeout,
                        self.newest.period if self.newest else -1)

    def ask_current(self, timeout: float = 2.0) -> None:
        """Ask the chief for its current guide and budget and take them as if they had been published."""
        asks: tuple[tuple[str, type, Callable[[Any], None]], ...] = (
            (self.keys.guide, Guide, self.offer), (self.keys.budget, Budget, self.offer_budget))
        for key, kind, offer in asks:
            for reply in self.session.get(key, timeout=timeout):
                if reply.ok is not None:
                    msg = self.rejects.decode(kind, reply.ok.payload.to_bytes(), key)
                    if msg is not None:
                        offer(msg)

    def fetch_initial(self, timeout: float) -> Guide | None:
        """Ask the chief for its current guide and budget (a late joiner gets the run's current ones)."""
        def got() -> bool:
            if not self.holds_budget_of(self.newest) and not self.exit_requested.is_set():
                self.ask_current()
            return self.holds_budget_of(self.newest) or self.exit_requested.is_set()

        def pause(seconds: float) -> None:
            self.check_chief()
            with self.cond:
                self.cond.wait(seconds)  # a published guide wakes us earlier

        if not until(got, timeout, self.stop, every=POLL_S, pause=pause) and not self.stop.is_set():
            raise PeerLost(f"the chief of run {self.keys.run} gave no guide and budget within {timeout:.0f} s")
        return self.newest

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()
