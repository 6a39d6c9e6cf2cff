"""What a parallel method (section 4.3) does on the chief, beside what every method shares (the
learners' views, the curve, the budget). One subclass per method says everything it does
differently; the registry in chief/methods/__init__.py maps --method to it. docs/design.md,
"Adding a parallel method"."""

from __future__ import annotations


class ChiefMethod:
    """The defaults: no period steps and no guides after guide 0 (which still answers a learner's
    start query: when the run starts and its t_stop); the best learner is named once, at the end."""

    periods = False
    """Period steps: collect the distance reports, pick b, publish guide k (k, b, beta, phi^b)."""

    adapts_beta = False
    """beta follows eq. (2) (IPE): the run's report shows how the guidance went (results/README.md)."""

    def learning(self, n: int) -> set[int]:
        """The learners that update a policy of their own: what a run needs of the machine's cores."""
        return set(range(n))

    def evaluators(self, n: int) -> set[int]:
        """The learners whose policies are evaluated (section 4.2): those that learn one."""
        return self.learning(n)

    def next_beta(self, beta: float, d_best: float, d_change: float, cfg) -> float:
        """beta for the next period, from this period's distances (eq. 2, 3)."""
        return beta

    def choose_best(self, period: int, candidates: set[int], by_reward: int) -> int:
        """b for period `period` among the learners that reported; `by_reward`: the E_r rule's pick
        (section 3: the highest mean of the last E_r episodic rewards)."""
        return by_reward

    def on_best(self, period: int, best: int, params: dict) -> None:
        """Period `period` picked learner `best` with policy `params`."""
