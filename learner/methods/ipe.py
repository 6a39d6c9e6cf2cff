"""IPE (section 3): every period the chief's guide names b and phi^b; every other learner adds the IPE
term beta D(pi^i, pi^b) to its policy loss (eq. 1: the indicator 1{i != b})."""

from __future__ import annotations

from learner.methods.base import LearnerMethod


class IPE(LearnerMethod):
    exchanges_periods = True

    def guided(self, best: int) -> bool:
        return self.ctx.i != best
