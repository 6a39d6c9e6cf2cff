"""Distributed RL (section 4.3): one policy, learner 0's (the others are its actors), so only learner 0
is evaluated; nothing is exchanged with the chief until the end."""

from __future__ import annotations

from chief.methods.base import ChiefMethod


class DRL(ChiefMethod):
    def learning(self, n: int) -> set[int]:
        return {0}
