"""A learner's reports on itself: its status every --status-period s, and once a period the means of
what its updates computed (TrainStats, the chief's TensorBoard scalars)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import torch

from proto import LearnerStatus, TrainStats

if TYPE_CHECKING:
    from learner.agent import Learner


class StatusReporter:
    def __init__(self, learner: Learner):
        self.learner = learner
        self.updates_per_s = 0.0
        self.steps_per_s = 0.0
        self._rate = (time.monotonic(), 0, 0)
        self._next = 0.0
        # Sums and counts of what each update returns: 0-d tensors, so no device sync per update.
        self._sum: dict[str, torch.Tensor] = {}
        self._n: dict[str, int] = {}
        self._first_update_at: float | None = None
        self._last_update_at = 0.0

    def updating(self) -> None:
        """A time step's updates begin (the mean rate counts from the first)."""
        if self._first_update_at is None:
            self._first_update_at = time.monotonic()

    def updated(self) -> None:
        self._last_update_at = time.monotonic()

    def mean_update_rate(self) -> float:
        """Updates per second from the first update to the last."""
        if self._first_update_at is None:
            return 0.0
        return self.learner.algo.updates / max(self._last_update_at - self._first_update_at, 1e-9)

    def add(self, out: dict[str, torch.Tensor]) -> None:
        for k, v in out.items():
            if k in self._sum:
                self._sum[k].add_(v)
                self._n[k] += 1
            else:
                self._sum[k], self._n[k] = v.clone(), 1

    def publish_stats(self) -> None:
        """The means of the update's values since the last call (nothing if no update ran)."""
        if not self._n:
            return
        me = self.learner
        means = {k: float(v.item()) / self._n[k] for k, v in self._sum.items()}
        self._sum, self._n = {}, {}
        me.links.stats.put(TrainStats(learner=me.i, t=me.t, updates=me.algo.updates, updates_per_s=self.updates_per_s,
                                      means=means, incarnation=me.incarnation).encode())

    def maybe(self, force: bool = False) -> None:
        """The status message, at most every --status-period s unless `force`d; results of finished
        evaluations are published on the way."""
        now = time.monotonic()
        if not force and now < self._next:
            return
        me = self.learner
        if me.evals is not None:
            me.evals.collect()
        t0, u0, s0 = self._rate
        if now - t0 >= 1.0:
            self.updates_per_s = (me.algo.updates - u0) / (now - t0)
            self.steps_per_s = (me.experience.env_steps - s0) / (now - t0)
            self._rate = (now, me.algo.updates, me.experience.env_steps)
        rejected = {**me.guides.rejects.counts, **me.rejects.counts, **me.experience.rejects.counts,
                    **{f"sample/{k}": n for k, n in me.sampler.rejects.counts.items()}}
        held = me.experience.predecessor or ("", -1)
        me.links.status.put(LearnerStatus(
            learner=me.i, t=me.t, env_steps=me.experience.env_steps, episodes=me.experience.episodes,
            updates=me.algo.updates, updates_per_s=self.updates_per_s, steps_per_s=self.steps_per_s,
            transitions_sent=me.experience.transitions_sent,
            guide_period=me.guides.applied.period if me.guides.applied else -1, rejected=rejected,
            last_reward=me.experience.last_reward, last_eval=me.evals.last if me.evals else None, phase=me.phase,
            incarnation=me.incarnation, evals=me.evals.published if me.evals else 0, update_s=me.update_s,
            resumed_at=me.resumed_at, held_incarnation=held[0], held_t=held[1]).encode())
        self._next = now + me.cfg.status_period
