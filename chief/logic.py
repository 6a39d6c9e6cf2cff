"""The chief's decisions, algorithm-agnostic and free of transport: eq. (2), eq. (3), best selection."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence


def update_beta(beta: float, d_best: float, d_change: float, d_search: float, rho: float,
                beta_min: float = 1e-3, beta_max: float = 1e3) -> float:
    """Eq. (2): double beta when D_best >= 1.5 max(rho D_change, d_search), halve it when
    D_best < max(rho D_change, d_search) / 1.5, keep it in between; clamp to [beta_min, beta_max].

    The doubling test is >= as eq. (2) prints it (the P3S code uses >): docs/design.md, "Decisions
    where the paper is silent".
    """
    threshold = max(rho * d_change, d_search)
    if d_best >= 1.5 * threshold:
        beta = 2.0 * beta
    elif d_best < threshold / 1.5:
        beta = beta / 2.0
    return min(max(beta, beta_min), beta_max)


def period_distances(reports: Mapping[int, float], best: int) -> tuple[float | None, float | None]:
    """Eq. (3) from one period's distance reports {learner: E[D(pi^i, pi^b)]}, b = the period's best.

    D_best: mean over the reports of learners i != b (None if there is none).
    D_change: b's own report, i.e. how far b moved from its snapshot phi^b (None if b did not report,
    e.g. guide 0, which has no best learner).
    """
    others = [d for i, d in reports.items() if i != best]
    d_best = sum(others) / len(others) if others else None
    return d_best, reports.get(best)


def select_best(recent: Mapping[int, Sequence[float]], candidates: Iterable[int], recent_episodes: int,
                fallback: int) -> int:
    """b = argmax over candidates of the mean of its last E_r episodic rewards (section 3).

    A learner with fewer than E_r episodes is judged on those it has; one with none cannot be best.
    Ties go to the lower id. With no candidate that has an episode, `fallback` is kept.
    """
    best, best_score = fallback, -math.inf
    for i in sorted(candidates):
        rewards = list(recent.get(i, ()))[-recent_episodes:]
        if not rewards:
            continue
        score = sum(rewards) / len(rewards)
        if score > best_score:
            best, best_score = i, score
    return best


def committed_steps(last_heard: Mapping[int, int], at_report: Mapping[int, int], running: set[int]) -> int:
    """Environment steps as of t = kM, for splitting the rest of the budget among the `running` learners.

    A running learner that reported period k counts what it had at its report (without the barrier it
    may have run on since); a finished or dead learner, and one that did not report, count what was last
    heard of them (for a finished one that is final: its steps past kM are spent, not to be shared).
    """
    return sum(at_report[i] if i in running and i in at_report else n for i, n in last_heard.items())


def stop_time_step(period_t: int, env_steps_done: int, budget: int, alive: int) -> int:
    """The time step at which live learners stop so that the run spends exactly its budget:
    environment steps = sum of every learner's steps, shared equally among the live ones."""
    remaining = budget - env_steps_done
    if remaining <= 0 or alive <= 0:
        return period_t
    return period_t + -(-remaining // alive)


def spread_time_step(t_running: Mapping[int, int], env_steps_done: int, budget: int) -> int:
    """The time step at which the learners now at the time steps `t_running` have together spent the
    rest of the budget: the smallest t_stop with sum_i max(0, t_stop - t_i) >= budget - env_steps_done.
    A learner already past it takes no step. For a t_stop set while the learners are not at one t: the
    methods without a period step (eso, drl), and learners waiting at their t_stop after one died."""
    remaining = budget - env_steps_done
    if not t_running:
        return 0
    ts = sorted(t_running.values())
    if remaining <= 0:
        return ts[0]  # spent already: every one stops where it is
    for k in range(1, len(ts) + 1):  # the k learners furthest behind move, the others are past t_stop
        t_stop = -(-(remaining + sum(ts[:k])) // k)
        if k == len(ts) or t_stop <= ts[k]:
            return t_stop
    raise AssertionError("unreachable")
