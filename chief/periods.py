"""The chief's period step (section 3.1; docs/design.md, "The period protocol"): once period k's
distance reports are in, D_best and D_change by eq. (3), beta by the method (eq. 2 for IPE), b by the
mean of the last E_r episodic rewards, phi^b fetched from learner b, and guide k published after the
budget: the time step at which the learners stop, shared among those running."""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable

from chief.learners import Learners
from chief.logic import period_distances, spread_time_step, stop_time_step
from chief.methods import ChiefMethod
from chief.records import RunRecords
from proto import Budget, DistanceReport, Guide, PolicyReply, RunConfig
from proto.events import said

log = logging.getLogger("chief")


class Periods:
    def __init__(self, cfg: RunConfig, learners: Learners, method: ChiefMethod, records: RunRecords,
                 fetch_policy: Callable[[int, int | None], PolicyReply | None], send: Callable[[Guide], None],
                 send_budget: Callable[[Budget], None], before_budget: Callable[[], None] = lambda: None):
        """`send`: a guide out (on the wire, or only kept for queries: ChiefMethod.periods); `send_budget`:
        a budget on the wire; `before_budget()`: called before a new one goes (the chief's checkpoint, so
        that a chief restored later counts its seq on from the last one sent)."""
        self.cfg = cfg
        self.learners = learners
        self.method = method
        self.records = records
        self.fetch_policy = fetch_policy  # (learner, period or None) -> its snapshot, or None
        self.send = send
        self.send_budget, self.before_budget = send_budget, before_budget
        self.budget: Budget | None = None
        self.reports: dict[int, dict[int, DistanceReport]] = collections.defaultdict(dict)
        self.first_seen: dict[int, float] = {}
        self.beta = cfg.beta_init
        self.best = -1
        self.period = 0  # the last period whose guide has been published
        self.d_best: float | None = None
        self.d_change: float | None = None
        self.guide: Guide | None = None
        # The running learners the last t_stop was spread over, with their newest incarnations.
        self._running: dict[int, str | None] | None = None
        # A restored chief: the learners that were running at its checkpoint and have not come back yet
        # (docs/design.md, "Checkpoints"). Until they are back, no period step is taken without them (up
        # to a barrier timeout) and no t_stop is spread without them (eso, drl: up to --start-timeout).
        self.expected_back: set[int] = set()
        self._restored_at = 0.0

    def expect_back(self, learners: set[int]) -> None:
        self.expected_back = set(learners)
        self._restored_at = time.monotonic()

    def _still_expected(self) -> set[int]:
        self.expected_back -= self.learners.live()
        return self.expected_back

    def awaited(self) -> set[int]:
        """The learners this restored chief still waits for, until --start-timeout from the restore."""
        return set(self.expected_back) if self.awaiting_return() else set()

    def awaiting_return(self) -> bool:
        """A restored chief still waits for learners that were running at its checkpoint (at most
        --start-timeout from the restore; then it goes on without them)."""
        if not self._still_expected():
            return False
        if time.monotonic() - self._restored_at < self.cfg.start_timeout:
            return True
        log.warning("learners %s did not come back within %.0f s; going on without them",
                    sorted(self.expected_back), self.cfg.start_timeout)
        self.expected_back = set()
        return False

    def state_dict(self) -> dict:
        """Its part of the chief's checkpoint: the period step's state and the guide out now."""
        return {"period": self.period, "beta": self.beta, "best": self.best, "d_best": self.d_best,
                "d_change": self.d_change, "guide": self.guide.encode().hex() if self.guide is not None else None,
                "budget": self.budget.encode().hex() if self.budget is not None else None}

    def load_state_dict(self, state: dict) -> None:
        self.period, self.beta, self.best, self.d_best, self.d_change = (
            state[k] for k in ("period", "beta", "best", "d_best", "d_change"))
        if state["guide"]:
            self.guide = Guide.decode(bytes.fromhex(state["guide"]))
        if state["budget"]:
            self.budget = Budget.decode(bytes.fromhex(state["budget"]))

    def publish(self, g: Guide) -> None:
        self.guide = g
        self.send(g)

    def set_t_stop(self, t_stop: int) -> Budget:
        """The budget in force: a new one (the next seq) if t_stop moved."""
        if self.budget is None or self.budget.t_stop != t_stop:
            self.before_budget()
            self.budget = Budget(t_stop=t_stop, seq=self.budget.seq + 1 if self.budget is not None else 1)
            self.send_budget(self.budget)
        return self.budget

    def respread(self) -> None:
        """eso and drl have no period step to move t_stop: whenever the running learners change (one
        died, finished, or came back), a budget goes out with the t_stop at which the learners still
        here spend what is left, so a dead learner's share is spent by the others."""
        if self.awaiting_return():
            return  # a resumed run's learners come back one by one: spread over all of them
        running = self.learners.running()
        # Spread again also when a running learner's newest incarnation changes: the first status of one
        # resumed from a checkpoint says where it went on from (its liveliness token, which made it
        # running, came before it, while the chief still knew only its predecessor's t).
        key = {i: self.learners.view[i].newest for i in running}
        if key == self._running or self.budget is None:
            return
        self._running = key
        if running:
            self._spread()

    def top_up(self) -> None:
        """Every method: no learner runs, some wait at their t_stop, and the budget is not spent (a
        learner died after the last t_stop was set): a budget with the t_stop at which those
        waiting spend the rest (a learner at its t_stop waits for the chief's word: docs/design.md)."""
        if (self.budget is None or self.learners.running() or self.learners.env_steps() >= self.cfg.env_steps
                or self.awaiting_return()):
            return
        self._spread()

    def _spread(self) -> None:
        """A budget with the t_stop at which every live learner, running or waiting at its t_stop, spends
        its part of what is left from where it is."""
        assert self.budget is not None
        live = self.learners.live()
        if not live:
            return
        # From where each one's steps are new: a time step taken again counts once (LearnerView.frontier).
        t_stop = spread_time_step({i: self.learners.view[i].frontier() for i in live}, self.learners.env_steps(),
                                  self.cfg.env_steps)
        if t_stop != self.budget.t_stop:
            said(log, "t_stop_spread", "learners {learners} run on: t_stop {old} -> {new}", learners=sorted(live),
                 old=self.budget.t_stop, new=t_stop)
            self.set_t_stop(t_stop)

    def add(self, i: int, msg: DistanceReport) -> bool:
        """Keep learner i's report; False for one of a period that has ended (sent again by the
        learner's barrier nudge after the guide was out: used already)."""
        if msg.period <= self.period:
            return False
        if i not in self.reports.get(msg.period, {}):
            self.first_seen.setdefault(msg.period, time.monotonic())
        self.reports[msg.period][i] = msg
        return True

    def next(self) -> int:
        """The next period to end: periods ending before T_initial take no step (Algorithm 1, line 13),
        so guide 0 holds until the first kM >= T_initial."""
        return max(self.period + 1, self.cfg.first_period)

    def ready(self, k: int) -> bool:
        got = self.reports.get(k, {})
        # A resumed run: a learner that is not back yet is waited for as one that is running, else the
        # first to come back would take period steps alone and the others would join behind the run.
        waiting_for = (self.learners.running() | self._still_expected()) - set(got)
        if not got:
            # Learners already report a later period: period k's reports are lost for good (they went
            # past its barrier's timeout while this chief's link was down); close k with none.
            if any(p > k for p in self.reports):
                log.warning("period %d: no report arrived and learners are past it; going on", k)
                return True
            return False
        if not waiting_for:
            return True
        if time.monotonic() - self.first_seen[k] > self.cfg.barrier_timeout:
            said(log, "period_without", "period {period}: no report from {missing} within {timeout:.0f} s; going on",
                 level=30, period=k, missing=sorted(waiting_for), timeout=self.cfg.barrier_timeout)
            self.expected_back -= waiting_for  # if they come later, they join as late joiners do
            return True
        return False

    def _best_policy(self, k: int, candidates: set[int], prev_best: int) -> tuple[int, dict]:
        """b by the E_r rule and its snapshot of period k; the next best if b does not answer; the
        previous reference if none does."""
        fallback = prev_best if prev_best in candidates else min(candidates, default=prev_best)
        b = self.method.choose_best(k, candidates, self.learners.best_of(candidates, fallback))
        tried = set()
        while b not in tried and b >= 0:
            tried.add(b)
            pol = self.fetch_policy(b, k if self.cfg.barrier else None)
            if pol is not None:
                return b, pol.params
            log.warning("period %d: learner %d did not answer the policy query", k, b)
            rest = candidates - tried
            if rest:
                b = self.learners.best_of(rest, min(rest))
        assert self.guide is not None
        return prev_best, self.guide.params

    def end(self, k: int) -> dict:
        """Period k's step; returns its row of periods.jsonl."""
        cfg = self.cfg
        period_reports = self.reports.pop(k, {})
        self.first_seen.pop(k, None)
        reports = {i: r.distance for i, r in period_reports.items()}
        prev_best = self.best
        # Guide 0 has no best learner (b = -1): nothing moved "unguided", so D_change counts as 0.
        self.d_best, self.d_change = period_distances(reports, prev_best)
        if self.d_best is not None:
            self.beta = self.method.next_beta(self.beta, self.d_best, self.d_change or 0.0, cfg)
        live = self.learners.live()
        b, params = self._best_policy(k, live & set(reports) or live, prev_best)
        self.best = b
        self.method.on_best(k, b, params)
        running = self.learners.running()
        t_stop = stop_time_step(k * cfg.period, self.learners.steps_at_period_end(period_reports, running),
                                cfg.env_steps, max(len(running), 1))
        if self.budget is not None and not running:
            t_stop = self.budget.t_stop
        budget = self.set_t_stop(t_stop)
        self.publish(Guide(period=k, t=k * cfg.period, best=b, beta=self.beta, params=params, budget_seq=budget.seq,
                           d_best=self.d_best, d_change=self.d_change))
        self.period = k
        means = {i: v.mean_reward() for i, v in self.learners.view.items()}
        row = {"period": k, "t": k * cfg.period, "env_steps": self.learners.env_steps(), "beta": self.beta,
               "best": b, "d_best": self.d_best, "d_change": self.d_change, "reports": reports,
               "mean_rewards": means}
        self.records.period_row(row)
        return row
