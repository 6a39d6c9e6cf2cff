"""The chief process: collects the learners' rewards, reports and evaluations, takes the period steps
and publishes the guides, its status and the run's records.

The shell here is the transport and the lifecycle (start: guide 0; serve; finish: the exit message);
the parts are the inbox of what learners send (inbox.py), the learners' views (learners.py), the
period step (periods.py), the curve (curve.py),
the run folder's files (records.py), and what the parallel method changes (methods/).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from chief import checkpoint as chief_checkpoint
from chief.curve import Curve
from chief.exports import Exports
from chief.inbox import Inbox
from chief.learners import Learners
from chief.logic import stop_time_step
from chief.methods import METHODS
from chief.periods import Periods
from chief.policies import PolicyFetcher
from chief.records import RunRecords
from chief.status import chief_status, period_line
from proto import ChiefStatus, Control, Guide, Keys, RunConfig, RunIdentity
from proto.transport import BLOCK
from proto.waiting import until

log = logging.getLogger("chief")
REFRESH_S = 2.0  # how often the chief asks the network which learners are alive
CHECKPOINT_S = 30.0  # eso, drl, single (no periods): how often the chief checkpoints


class ChiefError(RuntimeError):
    pass


class Chief:
    def __init__(self, cfg: RunConfig, session: zenoh.Session, out=print):
        self.cfg, self.session, self.keys, self.out = cfg, session, Keys(cfg.run), out
        self.inbox = Inbox(self)
        self.rejects, self.drain = self.inbox.rejects, self.inbox.drain
        self.method = METHODS[cfg.method]()
        marker = chief_checkpoint.peek(cfg) if cfg.resume else None
        if marker is not None:  # periods.jsonl back to the checkpoint's period: the rest is taken again
            chief_checkpoint.cut_periods(cfg.run_path() / "periods.jsonl", marker["period"])
        self.records = RunRecords(cfg.run_path(), cfg.learners, resume_at=marker["env_steps"] if marker else None)
        self.learners = Learners(session, self.keys, cfg.learners, cfg.recent_episodes,
                                 self.inbox.alive)
        self.exports = Exports(cfg)
        self.curve = Curve(self.learners, self.method.evaluators(cfg.learners), self.records, self.exports)
        self.stop = threading.Event()  # serve()'s: a signal ends every wait within a second
        self.fetch_policy = PolicyFetcher(session, self.keys, self.rejects, self.learners.live, self.drain,
                                          lambda: self.periods.guide, self.stop)
        self.periods = Periods(cfg, self.learners, self.method, self.records, self.fetch_policy, self._send_guide,
                               lambda g: self._send_guide(g, announce=True))
        self.phase = "start"
        self.started_at = time.monotonic()
        self.t0_run: float | None = None
        self.restored_run_s = 0.0  # seconds the run had run before a restart from a checkpoint
        self._guide_bytes: bytes | None = None
        self._final_best: int | None = None
        self.running_at_save: set[int] = set()  # the learners running at the last checkpoint (save)
        if marker is not None:
            chief_checkpoint.restore(self)
            log.info("resumed run %s from its checkpoint at period %d (%s)", cfg.run, marker["period"],
                     marker["written"])
        self._saved_at = time.monotonic()
        self._identity = RunIdentity(digest=cfg.digest(), config=cfg.run_fields()).encode()
        self.pub_guide = session.declare_publisher(self.keys.guide, congestion_control=BLOCK)
        self.pub_status = session.declare_publisher(self.keys.chief_status, congestion_control=BLOCK)
        self.pub_control = session.declare_publisher(self.keys.control, congestion_control=BLOCK)
        self.decls: list[Any] = [
            *self.inbox.subscribe(session, self.keys),
            session.declare_queryable(self.keys.guide, self._on_guide_query),
            session.declare_queryable(self.keys.identity, self._on_identity_query),
        ]

    # --- transport -------------------------------------------------------------------------------
    def _on_guide_query(self, query: zenoh.Query) -> None:
        with query:
            if self._guide_bytes is not None:
                query.reply(self.keys.guide, self._guide_bytes)

    def _on_identity_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.identity, self._identity)

    def run_seconds(self) -> float:
        """Seconds the run has been running, across restarts from checkpoints."""
        return self.restored_run_s + (time.monotonic() - self.t0_run if self.t0_run is not None else 0.0)

    def restore_guide(self, g: Guide) -> None:
        """A restored chief answers guide queries with its checkpoint's guide until it publishes the next."""
        self._guide_bytes = g.encode()

    def _send_guide(self, g: Guide, announce: bool = False) -> None:
        self._guide_bytes = g.encode()
        if self.method.periods or announce:
            self.pub_guide.put(self._guide_bytes)
        # eso, drl, single: guide 0 (phi^init, t_stop) is the answer to a learner's start query: when
        # the run starts and how long it runs; it goes out again only with a new t_stop (respread).

    # --- the run ---------------------------------------------------------------------------------
    def start(self) -> bool:
        """Wait for the N learners (or --start-timeout), then publish guide 0 with phi^init."""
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
        self.periods.publish(Guide(period=0, t=0, best=-1, beta=self.periods.beta, params=pol.params, t_stop=t_stop))
        self.phase = "run"
        self.t0_run = time.monotonic()
        log.info("run %s started: %d learners, %d env steps, t_stop %d", self.cfg.run, len(live),
                 self.cfg.env_steps, t_stop)
        return True

    def current_best(self) -> int:
        """The best learner now (E_r rule); for eso, drl and single the chief never picks one before the end."""
        if self._final_best is not None:
            return self._final_best
        if self.method.periods:
            return self.periods.best
        live = self.learners.live() or set(self.learners.view)
        return self.learners.best_of(live, min(live))

    def status(self) -> ChiefStatus:
        return chief_status(self)

    def finished(self) -> bool:
        """No learner is running (also when the network is asked again), one reached its t_stop, and
        the budget is spent or no learner is left to spend it.

        Every learner gone before its end is not an end: a lapse of this chief's own link reports every
        learner gone at once, and they come back when it is restored; serve() waits --peer-timeout for
        them ("no learner alive")."""
        if self.phase != "run" or self.learners.running() or not self.learners.ever_ran():
            return False
        if self.periods.awaiting_return():  # resumed: a learner that finished is not the end of the others
            return False
        self.learners.alive.refresh()
        if self.learners.running() or not self.learners.any_done():
            return False
        # Learners wait at their t_stop for this word: while the budget is not spent, those still
        # here take what is left (Periods.top_up) instead of ending the run short.
        return self.learners.env_steps() >= self.cfg.env_steps or not self.learners.live()

    def finish(self, gone: bool = False) -> int:
        """The end of the run: the last curve rows, the exit message, the final policies. 0 when the
        counted environment steps reached the budget; 1 when they did not, or when every learner has
        been gone for --peer-timeout (`gone`: then the exit message says so, whatever was counted)."""
        # An evaluation published just before a learner's final status can still be on its way:
        # the curve waits for every one the statuses promise (at most a few seconds).
        until(lambda: not self.curve.owed(), 10.0, self.stop, every=0.05, pause=self.drain)
        if self.curve.owed():
            log.warning("%d evaluations announced by the learners never arrived", self.curve.owed())
        total = self.learners.env_steps()
        self._final_best = self.current_best()  # eso, drl, single: picked once, here (section 4.3)
        self.phase = "done"
        self.pub_status.put(self.status().encode())
        reason = ("every learner gone for --peer-timeout" if gone
                  else "budget reached" if total >= self.cfg.env_steps else "no learner left")
        self.pub_control.put(Control(command="exit", reason=reason,
                                     expected_transitions=self.learners.transitions_promised()).encode())
        self.write_results()
        self.exports.final(self.learners.steps_at)
        secs = self.run_seconds()
        self.out(f"done: {total} of {self.cfg.env_steps} env steps in {secs:.1f} s "
                 f"({1e4 * secs / max(total, 1):.2f} s per 10k env steps), best eval {self.curve.best_eval()}, "
                 f"best learner {self._final_best}")
        if total < self.cfg.env_steps:
            log.error("the run ended with %d of %d env steps", total, self.cfg.env_steps)
            return 1
        return 1 if gone else 0

    def save(self, stopping: bool = False) -> None:
        """`stopping`: the save of a chief stopped by a signal. Its learners are stopping at the same
        time, so who runs now is not who the resumed run must wait for: the last save's set stands."""
        if not stopping:
            self.running_at_save = self.learners.running()
        chief_checkpoint.save(self)
        self._saved_at = time.monotonic()

    def write_results(self) -> None:
        """At the end (or a signal): the curve rows still waiting for a learner."""
        self.curve.write(final=True)

    def serve(self, stop: threading.Event) -> int:
        self.stop = self.fetch_policy.stop = stop
        next_status = next_refresh = 0.0
        last_running = time.monotonic()
        while not stop.is_set():
            self.drain(0.02)
            self.curve.write()
            if time.monotonic() >= next_refresh:  # liveliness asked again (AliveSet.refresh)
                self.learners.alive.refresh()
                next_refresh = time.monotonic() + REFRESH_S
            if self.phase == "start":
                self.start()
            elif self.phase == "run":
                k = self.periods.next()
                while self.method.periods and self.periods.ready(k):
                    self.out(period_line(self.periods.end(k), self.curve.best_eval()))
                    self.save()  # after every period step (docs/design.md, "Checkpoints")
                    k += 1
                if not self.method.periods:
                    self.periods.respread()
                    if time.monotonic() - self._saved_at > CHECKPOINT_S:
                        self.save()
                self.periods.top_up()
                if self.finished():
                    return self.finish()
                if self.learners.live():
                    last_running = time.monotonic()
                elif time.monotonic() - last_running > self.cfg.peer_timeout:
                    log.error("no learner alive for %.0f s", self.cfg.peer_timeout)
                    return self.finish(gone=True)
            now = time.monotonic()
            if now >= next_status:
                self.pub_status.put(self.status().encode())
                next_status = now + self.cfg.status_period
        return 130

    def close(self) -> None:
        self.records.close()
        self.learners.close()
        for d in self.decls:
            d.undeclare()
