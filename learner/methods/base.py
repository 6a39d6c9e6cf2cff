"""What a parallel method (section 4.3) does on a learner, beside the time step every method shares
(act, store, update, evaluate). One subclass per method says everything it does differently; the
registry in learner/methods/__init__.py maps --method to it (docs/design.md, "Adding a parallel
method"). A method is given its learner's `MethodContext` and nothing else."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from learner.algorithm import Algorithm
    from learner.shared import SharedPolicy
    from proto import Guide, LearnerConfig


@dataclass
class MethodContext:
    """All a method's hooks may use of its learner."""

    i: int
    cfg: LearnerConfig
    algo: Algorithm
    shared: SharedPolicy
    """One learner's policy shared with the others as it learns (learner/shared.py)."""
    snapshot: Callable[[], None]
    """phi^i as it is now becomes what a policy query answers."""


class LearnerMethod:
    """The defaults: every learner updates and evaluates alone; no IPE term; no period exchange."""

    exchanges_periods = False
    """At every period end t = kM (k >= the first period step): publish the distance report of eq. (3)
    and, with the barrier, wait for guide k."""

    def __init__(self, ctx: MethodContext):
        self.ctx = ctx

    @property
    def role(self) -> str:
        return "learner"

    def updates(self) -> bool:
        """Whether this learner does gradient updates at all."""
        return True

    def evaluates(self) -> bool:
        """Whether this learner's policy is evaluated (section 4.2)."""
        return True

    def guided(self, best: int) -> bool:
        """Whether the next updates add the IPE term (eq. 6, 18, 19), b being `best`."""
        return False

    def on_guide(self, guide: Guide) -> None:
        """A new guide is applied (the reference pi^b, beta, b and t_stop are already taken from it)."""

    def before_act(self, t: int) -> None:
        """Before a_t is chosen, after T_initial."""

    def after_step(self, t: int) -> None:
        """After time step t's transition and updates."""
