"""The chief process over Zenoh: the chief core (chief/core.py) driven by what the learners send,
with the run around it: the inbox of their messages (inbox.py), the policy queries (policies.py),
the guides, the status, the exit message and the checkpoint (checkpoint.py)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import zenoh

from chief import checkpoint as chief_checkpoint
from chief.core import ChiefCore, ChiefError
from chief.inbox import Inbox
from chief.policies import PolicyFetcher
from chief.status import chief_status, done_line, period_line
from proto import (
    Budget,
    ChiefStatus,
    Control,
    DistanceReport,
    EpisodeReward,
    EvalAck,
    EvalResult,
    Guide,
    Keys,
    LearnerStatus,
    ReplayStatus,
    RunConfig,
    RunIdentity,
    Steps,
    StepsAck,
    TrainStats,
)
from proto.events import configure
from proto.runtime import EXIT_LOST
from proto.transport import BLOCK, AliveSet
from proto.waiting import until

log = logging.getLogger("chief")
REFRESH_S = 2.0  # how often the chief asks the network which learners are alive
CHECKPOINT_S = 30.0  # eso, drl, single (no periods): how often the chief checkpoints
BUDGET_RESEND_S = 1.0  # the budget again this often while a live learner does not hold it


class Chief:
    def __init__(self, cfg: RunConfig, session: zenoh.Session, out=print):
        self.cfg, self.session, self.keys, self.out = cfg, session, Keys(cfg.run), out
        self.stop = threading.Event()  # serve()'s: a signal ends every wait within a second
        self.events = configure(cfg.run_path(), "chief")
        self._guide_bytes: bytes | None = None
        self._budget_bytes: bytes | None = None
        self._budget_sent_at = 0.0
        marker = chief_checkpoint.peek(cfg) if cfg.resume else None
        if marker is not None:  # periods.jsonl back to the checkpoint's period: the rest is taken again
            chief_checkpoint.cut_periods(cfg.run_path() / "periods.jsonl", marker["period"])
        self.inbox = Inbox(cfg.learners, {}, self._on_alive)
        self._arrived: set[int] = set()  # tokens seen (_token_came), also before the core below exists
        self.rejects, self.drain = self.inbox.rejects, self.inbox.drain
        alive = AliveSet(session, self.keys.alive_all("learner"), self.inbox.alive, on_arrival=self._token_came)
        self.fetch_policy = PolicyFetcher(session, self.keys, self.rejects, alive.snapshot, self.drain,
                                          lambda: self.core.periods.guide, self.stop)
        self.core = ChiefCore(cfg, alive, self.fetch_policy, self._send_guide, self._send_budget,
                              self._save_before_rows, resume_at=marker["env_steps"] if marker else None)
        core = self.core
        for i in list(self._arrived):  # tokens that came before the core did (after it: _token_came)
            self._token_came(i)
        self.inbox.handlers.update({EpisodeReward: core.learners.episode, DistanceReport: core.report,
                                    LearnerStatus: core.learners.status, EvalResult: self._on_eval,
                                    Steps: self._on_steps, TrainStats: core.train_stats})
        if marker is not None:
            chief_checkpoint.restore(cfg, core)
            if core.periods.guide is not None:
                self._guide_bytes = core.periods.guide.encode()  # queries get it until the next one is out
            if core.periods.budget is not None:
                self._budget_bytes = core.periods.budget.encode()
            core.curve.resume(chief_checkpoint.curve_rows(cfg.run_path() / "curve.csv"))
            log.info("resumed run %s from its checkpoint at period %d (%s)", cfg.run, marker["period"],
                     marker["written"])
            self.events.emit("resumed", period=marker["period"], env_steps=marker["env_steps"])
        self._saved_at = time.monotonic()
        self._to_ack: list[EvalAck] = []
        self.replay_final: ReplayStatus | None = None  # the replay server's last status, once it is done
        self._identity = RunIdentity(digest=cfg.digest(), config=cfg.run_fields()).encode()
        self.pub_guide = session.declare_publisher(self.keys.guide, congestion_control=BLOCK)
        self.pub_budget = session.declare_publisher(self.keys.budget, congestion_control=BLOCK)
        self.pub_status = session.declare_publisher(self.keys.chief_status, congestion_control=BLOCK)
        self.pub_control = session.declare_publisher(self.keys.control, congestion_control=BLOCK)
        self.decls: list[Any] = [
            *self.inbox.subscribe(session, self.keys),
            session.declare_queryable(self.keys.guide, self._on_guide_query),
            session.declare_queryable(self.keys.budget, self._on_budget_query),
            session.declare_queryable(self.keys.identity, self._on_identity_query),
            session.declare_subscriber(self.keys.replay_status, self._on_replay_status),
        ]

    # --- transport -------------------------------------------------------------------------------
    def _token_came(self, i: int) -> None:
        """On Zenoh's thread, before learner i is live to the chief's thread: its rows wait for the word
        of whichever process holds the token (LearnerView.awaiting_word), never count a dead one's.
        Noted first: one that comes while the core is being built is marked by __init__ once it is."""
        self._arrived.add(i)
        core = getattr(self, "core", None)
        if core is not None and (v := core.learners.view.get(i)) is not None:  # an id past N: no view
            v.awaiting_word = True

    def _on_alive(self, i: int, up: bool) -> None:
        if up:
            self.core.learners.view[i].ever_alive = True
        self.events.emit("learner_joined" if up else "learner_gone", learner=i)

    def _on_steps(self, i: int, msg: Steps) -> None:
        """A learner's step accounting, taken (once: LearnerView.apply), then acknowledged: a duplicate or
        an overtaken one too, so that its sender stops."""
        self.core.learners.steps(i, msg)
        ack = StepsAck(learner=i, incarnation=msg.incarnation, seq=msg.seq)
        self.session.put(self.keys.steps_ack(i), ack.encode(), congestion_control=BLOCK)

    def _on_eval(self, i: int, msg: EvalResult) -> None:
        """An evaluation result: acknowledged once it is safe, at the next checkpoint (`save`, which the
        loop makes at once while results wait for their row) or in a written row."""
        self.core.curve.add(i, msg)
        self._to_ack.append(EvalAck(learner=i, index=msg.index))

    def _on_guide_query(self, query: zenoh.Query) -> None:
        with query:
            if self._guide_bytes is not None:
                query.reply(self.keys.guide, self._guide_bytes)

    def _on_budget_query(self, query: zenoh.Query) -> None:
        with query:
            if self._budget_bytes is not None:
                query.reply(self.keys.budget, self._budget_bytes)

    def _on_replay_status(self, sample: zenoh.Sample) -> None:
        st = self.rejects.decode(ReplayStatus, sample.payload.to_bytes(), str(sample.key_expr))
        if st is not None and st.phase == "done":
            self.replay_final = st

    def _on_identity_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.identity, self._identity)

    def _send_guide(self, g: Guide) -> None:
        self._guide_bytes = g.encode()
        if self.core.method.periods:
            self.pub_guide.put(self._guide_bytes)
        # eso, drl, single: guide 0 (phi^init) is the answer to a learner's start query, with the budget's.

    def _send_budget(self, b: Budget | None = None) -> None:
        """A new budget out, or (None) the current one again: until every live learner holds it."""
        if b is not None:
            self._budget_bytes = b.encode()
        if self._budget_bytes is not None:
            self.pub_budget.put(self._budget_bytes)
            self._budget_sent_at = time.monotonic()

    def _budget_unheld(self) -> bool:
        b, view = self.core.periods.budget, self.core.learners.view
        return b is not None and any((a := view[i].account) is None or a.budget_seq < b.seq
                                     for i in self.core.learners.live())

    # --- the run ---------------------------------------------------------------------------------
    def status(self) -> ChiefStatus:
        return chief_status(self.core, self.rejects)

    def finish(self, gone: bool = False) -> int:
        """The end of the run: the last curve rows, the final policies, the exit message (ChiefCore.conclude
        says the code)."""
        core = self.core
        # An evaluation published just before a learner's final status can still be on its way:
        # the curve waits for every one the statuses promise (at most a few seconds).
        until(lambda: not core.curve.owed(), 10.0, self.stop, every=0.05, pause=self.drain)
        if core.curve.owed():
            log.warning("%d evaluations announced by the learners never arrived", core.curve.owed())
        code, reason = core.conclude(gone)
        self.pub_status.put(self.status().encode())
        promised = core.learners.transitions_promised()
        self.pub_control.put(Control(command="exit", reason=reason, expected_transitions=promised).encode())
        # The replay server's count of D once it has taken what is still on its way (at most 10 s):
        # a run that lost promised transitions says so, in its last line, end.json and exit code.
        until(lambda: self.replay_final is not None, 20.0, self.stop, every=0.05)
        held = self.replay_final.inserts if self.replay_final is not None else None
        lost = max(0, promised - held) if held is not None else None
        line = done_line(core)
        if held is None:
            log.warning("the replay server's final count never came: what D holds is not known")
            line += "; D's final count never came"
        elif lost:
            log.error("D lost %d of %d promised transitions", lost, promised)
            line += f"; D lost {lost} of {promised} promised transitions"
            code = EXIT_LOST if code == 0 else code
        line = _record_end(self.events, core, self.cfg.learners, self.cfg.env_steps, code, reason, line,
                           promised, held, lost)
        self.out(line)
        return code

    def save(self, stopping: bool = False) -> None:
        """`stopping`: the save of a chief stopped by a signal. Its learners are stopping at the same
        time, so who runs now is not who the resumed run must wait for: the last save's set stands."""
        if not stopping:
            # Those a restored chief still waits for stay awaited by the next one (a save between period
            # steps can come while they are on their way back).
            self.core.running_at_save = self.core.learners.running() | self.core.periods.expected_back
        chief_checkpoint.save(self.cfg, self.core)
        self._saved_at = time.monotonic()
        self.core.curve.unsaved = 0
        for ack in self._to_ack:  # every result taken is in this checkpoint or in a row written
            self.session.put(self.keys.eval_ack(ack.learner), ack.encode(), congestion_control=BLOCK)
        self._to_ack.clear()

    def _save_before_rows(self) -> None:
        """A checkpoint before curve rows go out: a restored chief then knows every incarnation that they
        counted, also one that died since the last period step (its steps would be missing from the next
        row, which would then count fewer steps than the row before it)."""
        if self.core.phase == "run":
            self.save()

    def serve(self, stop: threading.Event) -> int:
        self.stop = self.fetch_policy.stop = stop
        core = self.core
        next_status = next_refresh = 0.0
        last_running = time.monotonic()
        while not stop.is_set():
            self.drain(0.02)
            if time.monotonic() - self._budget_sent_at >= BUDGET_RESEND_S and self._budget_unheld():
                self._send_budget()
            core.curve.write(before=self._save_before_rows)
            if core.curve.unsaved:  # results held for later rows: in the checkpoint at once
                self._save_before_rows()
            if time.monotonic() >= next_refresh:  # liveliness asked again (AliveSet.refresh)
                core.learners.alive.refresh()
                next_refresh = time.monotonic() + REFRESH_S
            if core.phase == "start":
                if core.start():
                    self.save()  # a chief killed before its first period step goes on from here, curve kept
            elif core.phase == "run":
                rows = core.period_steps()
                for row in rows:
                    self.out(period_line(row, core.curve.best_eval()))
                if rows or (not core.method.periods and time.monotonic() - self._saved_at > CHECKPOINT_S):
                    self.save()  # after every period step (docs/design.md, "Checkpoints")
                if core.finished():
                    return self.finish()
                if core.learners.live():
                    last_running = time.monotonic()
                elif time.monotonic() - last_running > self.cfg.peer_timeout:
                    log.error("no learner alive for %.0f s", self.cfg.peer_timeout)
                    return self.finish(gone=True)
            now = time.monotonic()
            if now >= next_status:
                self.pub_status.put(self.status().encode())
                next_status = now + self.cfg.status_period
        return 130

    def close(self, disk_work: Callable[[], AbstractContextManager] = nullcontext) -> None:
        """`disk_work`: what the chief's files close inside (a stopped chief's ExitWatchdog.paused)."""
        with disk_work():
            self.core.close()
        for d in self.decls:
            d.undeclare()


def _record_end(events, core, learners: int, budget: int, code: int, reason: str, line: str, promised: int,
                held: int | None, lost: int | None) -> str:
    """end.json and the `ended` event; the last line, with "degraded" added where it applies. A run
    whose end some learner did not reach ran part of its budget with fewer learners than it asked:
    degraded, and a grid does not count it as a run of its variant (experiments/runner.py)."""
    finished = sorted(i for i, v in core.learners.view.items() if v.done)
    degraded = len(finished) < learners
    if degraded:
        line += f"; degraded: {len(finished)} of {learners} learners reached the end"
    core.records.end({"exit": code, "reason": reason, "env_steps": core.learners.env_steps(),
                      "env_steps_budget": budget, "transitions_promised": promised, "transitions_held": held,
                      "transitions_lost": lost, "learners": learners, "learners_finished": finished,
                      "degraded": degraded})
    events.emit("ended", exit=code, reason=reason, degraded=degraded, learners_finished=finished,
                env_steps=core.learners.env_steps(), budget=budget, transitions_lost=lost,
                promised_by=core.learners.promised_by(), best=core.final_best)
    return line


__all__ = ["Chief", "ChiefError"]
