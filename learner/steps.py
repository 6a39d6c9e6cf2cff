"""A learner process's step accounting on the wire (docs/design.md, "Accounting"): the `Steps` message,
sent when what it says changes and again until the chief acknowledges it.

Each `Steps` is the whole account of this process (steps taken, transitions sent, the newest evaluation
published, done, where it went on from), so only the newest matters: a newer one replaces one that was
never acknowledged, and the chief applies each one idempotently. What cannot wait (done, a new
evaluation, a resume point) goes at once; a t that only moved goes at most every --status-period s.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

from proto import Steps, StepsAck

RESEND_S = 1.0  # an unacknowledged Steps goes again this often (a lapse of the link, a restarted chief)


class Account(NamedTuple):
    """What a Steps says, less its learner, incarnation and seq."""

    t: int
    env_steps: int
    transitions_sent: int
    eval_index: int
    eval_from: int
    done: bool
    resumed_at: int
    resumed_from: str
    resumed_from_start: int
    held_incarnation: str
    held_t: int
    budget_seq: int

    def urgent_against(self, old: Account) -> bool:
        """A change the chief must not hear late: anything but the counts moving."""
        return (self.eval_index, self.eval_from, self.done, self.resumed_at, self.held_t, self.budget_seq) != (
            old.eval_index, old.eval_from, old.done, old.resumed_at, old.held_t, old.budget_seq)


class StepsSender:
    def __init__(self, put: Callable[[bytes], None], learner: int, incarnation: str, period: float,
                 clock: Callable[[], float] = time.monotonic, born: float | None = None):
        self.put, self.learner, self.incarnation = put, learner, incarnation
        self.born = time.time() if born is None else born
        self.period, self.clock = period, clock
        self.seq = 0
        self.account: Account | None = None
        self.acked = 0  # the newest seq the chief acknowledged (set on Zenoh's thread: one int store)
        self._sent_seq = 0
        self._sent_at = -float("inf")

    def note(self, account: Account) -> None:
        """What the account is now; sent at once if it changed in a way that cannot wait."""
        old = self.account
        if old == account:
            return
        self.seq += 1
        self.account = account
        if old is None or account.urgent_against(old):
            self._send()

    def maybe(self) -> None:
        """Send the newest account if the chief has not acknowledged it and it is due: a new one every
        --status-period s, one sent already every RESEND_S s."""
        if self.account is None or self.acked >= self.seq:
            return
        due = self.period if self._sent_seq < self.seq else RESEND_S
        if self.clock() - self._sent_at >= due:
            self._send()

    def _send(self) -> None:
        assert self.account is not None
        self.put(Steps(learner=self.learner, incarnation=self.incarnation, seq=self.seq, born=self.born,
                       **self.account._asdict()).encode())
        self._sent_seq, self._sent_at = self.seq, self.clock()

    def on_ack(self, ack: StepsAck) -> None:
        if ack.learner == self.learner and ack.incarnation == self.incarnation:
            self.acked = max(self.acked, ack.seq)

    def unack(self) -> None:
        """A chief restored from its checkpoint may lack what the one before it acknowledged: all again."""
        self.acked = 0
        self._sent_at = -float("inf")
