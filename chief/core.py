"""The chief's side of a run, with no transport in it: the learners' views (learners.py), the period
step of eq. (2)-(3) (periods.py), the budget (when the run starts, who spends what is left, when it
is over), the curve (curve.py) and the run folder's records and policies (records.py, exports.py).

What it reaches beyond itself it is given: who is alive (an AliveSet over Zenoh, or everyone in one
process), how to ask a learner for its policy, and where a guide goes. Two runners drive it: the
chief process over Zenoh (chief/server.py) and the lock-step serial run (experiments/serial.py).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from chief.curve import Curve
from chief.exports import Exports
from chief.learners import Learners
from chief.logic import stop_time_step
from chief.methods import METHODS
from chief.periods import Periods
from chief.records import RunRecords
from chief.tracking import tracker
from proto import Budget, DistanceReport, Guide, PolicyReply, RunConfig, TrainStats

log = logging.getLogger("chief")


class ChiefError(RuntimeError):
    pass


class Everyone:
    """Who is alive when the learners run in the chief's process: all of them, all the run (the calls
    the core makes of an AliveSet)."""

    def __init__(self, n: int):
        self.ids = set(range(n))

    def snapshot(self) -> set[int]:
        return set(self.ids)

    def refresh(self) -> None: ...

    def undeclare(self) -> None: ...


class ChiefCore:
    def __init__(self, cfg: RunConfig, alive, fetch_policy: Callable[[int, int | None], PolicyReply | None],
                 send: Callable[[Guide], None], send_budget: Callable[[Budget], None],
                 before_budget: Callable[[], None] = lambda: None, resume_at: int | None = None):
        """`alive`: the live learner ids (`snapshot()`, `refresh()`; proto/transport.py AliveSet);
        `fetch_policy(i, period)`: learner i's snapshot; `send(guide)`, `send_budget(budget)`: out to the
        learners, `before_budget()` first (chief/periods.py); `resume_at`: a restored chief's environment
        steps."""
        self.cfg = cfg
        self.method = METHODS[cfg.method]()
        self.records = RunRecords(cfg.run_path(), cfg.learners, resume_at=resume_at,
                                  tracker=tracker(cfg, cfg.run_path()))
        self.learners = Learners(cfg.learners, cfg.recent_episodes, alive)
        self.exports = Exports(cfg)
        self.periods = Periods(cfg, self.learners, self.method, self.records, fetch_policy, send, send_budget,
                               before_budget)
        self.curve = Curve(self.learners, self.method.evaluators(cfg.learners), self.records, self.exports,
                           awaited=self.periods.awaited)
        self.fetch_policy = fetch_policy
        self.phase = "start"
        self.started_at = time.monotonic()
        self.t0_run: float | None = None
        self.restored_run_s = 0.0  # seconds the run had run before a restart from a checkpoint
        self.final_best: int | None = None
        self.running_at_save: set[int] = set()  # the learners running at the last checkpoint

    # --- what learners say (the runner hands each message over) -----------------------------------
    def report(self, i: int, msg: DistanceReport) -> None:
        if self.periods.add(i, msg):
            self.learners.view[i].count(msg.incarnation, msg.env_steps, msg.t)

    def train_stats(self, i: int, msg: TrainStats) -> None:
        self.records.train_stats(i, msg.means, msg.updates_per_s, self.learners.steps_at(msg.t))

    # --- the run ----------------------------------------------------------------------------------
    def run_seconds(self) -> float:
        """Seconds the run has been running, across restarts from checkpoints."""
        return self.restored_run_s + (time.monotonic() - self.t0_run if self.t0_run is not None else 0.0)

    def start(self) -> bool:
        """Once the N learners are there (or --start-timeout has passed): guide 0 with phi^init."""
        live = self.learners.live()
        waited = time.monotonic() - self.started_at
        if len(live) < self.cfg.learners and waited < self.cfg.start_timeout:
            return False
        if not live:
            raise ChiefError(f"no learner of run {self.cfg.run} appeared within {self.cfg.start_timeout:.0f} s")
        if len(live) < self.cfg.learners:
            log.warning("starting with %d of %d learners after %.0f s", len(live), self.cfg.learners, waited)
        # Algorithm 1, line 1: phi^1 = ... = phi^N = phi^b; every learner initialised identically from the
        # run seed, so any learner's t = 0 policy is the common initialisation.
        pol = next((p for p in (self.fetch_policy(i, None) for i in sorted(live)) if p is not None), None)
        if pol is None:
            raise ChiefError("no learner answered a policy query")
        t_stop = stop_time_step(0, 0, self.cfg.env_steps, len(live))
        budget = self.periods.set_t_stop(t_stop)
        self.periods.publish(Guide(period=0, t=0, best=-1, beta=self.periods.beta, params=pol.params,
                                   budget_seq=budget.seq))
        self.phase = "run"
        self.t0_run = time.monotonic()
        log.info("run %s started: %d learners, %d env steps, t_stop %d", self.cfg.run, len(live),
                 self.cfg.env_steps, t_stop)
        return True

    def period_steps(self) -> list[dict]:
        """Every period step that is ready now (eq. 2-3: a guide each); their periods.jsonl rows. For the
        methods without periods: the budget spread again over the learners still running."""
        rows = []
        if self.method.periods:
            k = self.periods.next()
            while self.periods.ready(k):
                rows.append(self.periods.end(k))
                k += 1
        else:
            self.periods.respread()
        self.periods.top_up()
        return rows

    def current_best(self) -> int:
        """The best learner now (E_r rule); for eso, drl and single the chief never picks one before the end."""
        if self.final_best is not None:
            return self.final_best
        if self.method.periods:
            return self.periods.best
        live = self.learners.live() or set(self.learners.view)
        return self.learners.best_of(live, min(live))

    def finished(self) -> bool:
        """No learner is running (also when the network is asked again), one reached its t_stop, and
        the budget is spent.

        Every learner gone before its end is not an end: a lapse of this chief's own link reports every
        learner gone at once, and they come back when it is restored; the runner waits --peer-timeout for
        them ("no learner alive")."""
        if self.phase != "run" or self.learners.running() or not self.learners.ever_ran():
            return False
        if self.periods.awaiting_return():  # resumed: a learner that finished is not the end of the others
            return False
        self.learners.alive.refresh()
        if self.learners.running() or not self.learners.any_done():
            return False
        # Learners wait at their t_stop for this word: while the budget is not spent, those still
        # here take what is left (Periods.top_up) instead of ending the run short. None live is not an
        # end either, with one done: a restart of the router (the replay server) or a lapse of this
        # chief's link reports every learner gone at once; the runner waits --peer-timeout for them.
        return self.learners.env_steps() >= self.cfg.env_steps

    def conclude(self, gone: bool = False) -> tuple[int, str]:
        """The end: the best learner named (eso, drl, single: here, section 4.3), the last curve rows and the
        final policies. (exit code, reason): 0 when the counted environment steps reached the budget; 1
        when they did not, or every learner has been gone for --peer-timeout (`gone`)."""
        total = self.learners.env_steps()
        self.final_best = self.current_best()
        self.phase = "done"
        self.curve.write(final=True)
        self.exports.final(self.learners.steps_at)
        self.records.policies(self.exports.folder)
        if gone:
            return 1, "every learner gone for --peer-timeout"
        if total < self.cfg.env_steps:
            log.error("the run ended with %d of %d env steps", total, self.cfg.env_steps)
            return 1, "no learner left"
        return 0, "budget reached"

    # --- its checkpoint's part --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {**self.periods.state_dict(), "phase": self.phase, "run_s": self.run_seconds(),
                "running": sorted(self.running_at_save), "learners": self.learners.state_dict(),
                "curve": self.curve.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.periods.load_state_dict(state)
        self.phase = state["phase"]
        self.restored_run_s = state["run_s"]
        if self.phase == "run":  # guide 0 is out: the run goes on (learners ask for the restored guide)
            self.t0_run = time.monotonic()
        self.learners.load_state_dict(state["learners"])
        self.curve.load_state_dict(state["curve"])
        # The learners that were running: a resumed run waits for them (Periods.expected_back).
        running = state["running"]
        self.running_at_save = set(running)
        if self.phase == "run":
            self.periods.expect_back(self.running_at_save)

    def close(self) -> None:
        self.records.close()
        self.learners.close()
