"""The chief process: collects rewards and reports, picks b and beta every M steps, publishes guides.

DESIGN step 4 per period k: once period k's reports are in (or the barrier timeout passes, or the
missing learners' liveliness tokens are gone), D_best and D_change by eq. (3), beta by eq. (2),
b_new by the mean of the last E_r episodic rewards, phi^{b_new} fetched from learner b_new, and
guide k = (k, b_new, beta, phi^{b_new}) published.
"""

from __future__ import annotations

import collections
import logging
import queue
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from chief.logic import committed_steps, period_distances, select_best, stop_time_step, update_beta
from chief.records import RunRecords
from proto import (
    ChiefStatus,
    Control,
    DistanceReport,
    EpisodeReward,
    EvalResult,
    Guide,
    Keys,
    LearnerRow,
    LearnerStatus,
    PolicyReply,
    RejectCounter,
    RunConfig,
    TrainStats,
    layout_mismatch,
    params_digest,
)
from proto.transport import BLOCK, AliveSet

log = logging.getLogger("chief")
REFRESH_S = 2.0  # how often the chief asks the network which learners are alive


class ChiefError(RuntimeError):
    pass


@dataclass
class LearnerView:
    """What the chief knows of one learner."""

    recent: collections.deque
    episodes: int = 0
    last_reward: float | None = None
    status: LearnerStatus | None = None
    # Per process incarnation (a learner restarted with the same id is a new one): steps and transitions.
    steps: dict[str, int] = field(default_factory=dict)
    sent: dict[str, int] = field(default_factory=dict)
    # Per incarnation: the time step its count of steps began at (t - env_steps: 0, or a late joiner's t).
    starts: dict[str, int] = field(default_factory=dict)
    t: int = 0
    ever_alive: bool = False
    evals: dict[int, float] = field(default_factory=dict)

    @property
    def env_steps(self) -> int:
        return sum(self.steps.values())

    def count(self, incarnation: str, env_steps: int, t: int) -> None:
        self.steps[incarnation] = max(self.steps.get(incarnation, 0), env_steps)
        self.starts[incarnation] = min(self.starts.get(incarnation, t - env_steps), t - env_steps)

    def steps_at(self, t: int, running: str | None) -> int:
        """Environment steps this learner had taken by time step t, over all its incarnations: one a
        time step from its start; an incarnation that is over (dead, done) stops at its last count.
        `running`: the incarnation still taking steps, if any."""
        n = 0
        for inc, start in self.starts.items():
            k = max(0, t - start)
            n += k if inc == running else min(k, self.steps[inc])
        return n


class Chief:
    def __init__(self, cfg: RunConfig, session: zenoh.Session, out=print):
        self.cfg = cfg
        self.session = session
        self.keys = Keys(cfg.run)
        self.out = out
        self.rejects = RejectCounter(log)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        n = cfg.learners
        self.view = {i: LearnerView(recent=collections.deque(maxlen=cfg.recent_episodes)) for i in range(n)}
        self.reports: dict[int, dict[int, DistanceReport]] = collections.defaultdict(dict)
        self.report_first_seen: dict[int, float] = {}
        self.evals: dict[int, dict[int, EvalResult]] = collections.defaultdict(dict)
        self.beta = cfg.beta_init
        self.best = -1
        self.period = 0  # the last period whose guide has been published
        self.d_best: float | None = None
        self.d_change: float | None = None
        self.guide: Guide | None = None
        self._guide_bytes: bytes | None = None
        self.phase = "start"
        self.started_at = time.monotonic()
        self.t0_run: float | None = None
        self.records = RunRecords(cfg.run_path(), n)
        self.curve_written: set[int] = set()
        # drl: one policy, evaluated by learner 0 only; every other method evaluates all N.
        self.evaluators = {0} if cfg.method == "drl" else set(range(n))
        self.pub_guide = session.declare_publisher(self.keys.guide, congestion_control=BLOCK)
        self.pub_status = session.declare_publisher(self.keys.chief_status, congestion_control=BLOCK)
        self.pub_control = session.declare_publisher(self.keys.control, congestion_control=BLOCK)
        put = self.inbox.put
        self.decls: list[Any] = [
            session.declare_subscriber(self.keys.episode("*"), lambda s: put((EpisodeReward, s))),
            session.declare_subscriber(self.keys.report("*"), lambda s: put((DistanceReport, s))),
            session.declare_subscriber(self.keys.evaluation("*"), lambda s: put((EvalResult, s))),
            session.declare_subscriber(self.keys.learner_status("*"), lambda s: put((LearnerStatus, s))),
            session.declare_subscriber(self.keys.train_stats("*"), lambda s: put((TrainStats, s))),
            session.declare_queryable(self.keys.guide, self._on_guide_query),
        ]
        self.alive = AliveSet(session, self.keys.alive_all("learner"), self._on_alive_change)

    # --- Zenoh callbacks -------------------------------------------------------------------------
    def _on_guide_query(self, query: zenoh.Query) -> None:
        with query:
            if self._guide_bytes is not None:
                query.reply(self.keys.guide, self._guide_bytes)

    def _on_alive_change(self, i: int, alive: bool) -> None:
        self.inbox.put(("alive", (i, alive)))

    # --- ingest ----------------------------------------------------------------------------------
    def _learner_of(self, msg, key: str, kind: str) -> int | None:
        i = msg.learner
        if not 0 <= i < self.cfg.learners or Keys.last_chunk_int(key, 2) != i:
            self.rejects.reject(kind, f"learner id {i} outside the run or not its key", key)
            return None
        return i

    def _ingest(self, item) -> None:
        kind, obj = item
        if kind == "alive":
            i, up = obj
            if 0 <= i < self.cfg.learners:
                if up:
                    self.view[i].ever_alive = True
                log.info("learner %d %s", i, "joined" if up else "is gone (liveliness token dropped)")
            return
        key = str(obj.key_expr)
        msg = self.rejects.decode(kind, obj.payload.to_bytes(), key)
        if msg is None:
            return
        i = self._learner_of(msg, key, kind.KIND)
        if i is None:
            return
        v = self.view[i]
        if kind is EpisodeReward:
            v.recent.append(msg.reward)
            v.episodes += 1
            v.last_reward = msg.reward
        elif kind is DistanceReport:
            if msg.period <= self.period:
                return  # a report sent again after its period ended (learner NUDGE_S): already used
            if msg.period not in self.reports or i not in self.reports[msg.period]:
                self.report_first_seen.setdefault(msg.period, time.monotonic())
            self.reports[msg.period][i] = msg
            v.count(msg.incarnation, msg.env_steps, msg.t)
            v.t = max(v.t, msg.t)
        elif kind is LearnerStatus:
            v.status = msg
            v.count(msg.incarnation, msg.env_steps, msg.t)
            v.sent[msg.incarnation] = max(v.sent.get(msg.incarnation, 0), msg.transitions_sent)
            v.t = max(v.t, msg.t)
        elif kind is EvalResult:
            self.evals[msg.index][i] = msg
            v.evals[msg.index] = msg.mean_return
        elif kind is TrainStats:
            self.records.train_stats(i, msg.means, msg.updates_per_s, self.run_steps_at(msg.t))

    def drain(self, timeout: float) -> None:
        try:
            item = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            try:
                self._ingest(item)
            except Exception:  # a message never kills the chief
                log.exception("error while handling a message")
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                return

    # --- helpers ---------------------------------------------------------------------------------
    def live(self) -> set[int]:
        return self.alive.snapshot()

    def running(self) -> set[int]:
        """Live learners that have not reached the end of their budget."""
        def done(st: LearnerStatus | None) -> bool:
            return st is not None and st.phase == "done"

        return {i for i in self.live() if not done(self.view[i].status)}

    def env_steps(self) -> int:
        return sum(v.env_steps for v in self.view.values())

    def steps_at_period_end(self, period_reports: dict[int, DistanceReport], running: set[int]) -> int:
        at_report = {i: r.env_steps + sum(n for inc, n in self.view[i].steps.items() if inc != r.incarnation)
                     for i, r in period_reports.items()}
        return committed_steps({i: v.env_steps for i, v in self.view.items()}, at_report, running)

    def fetch_policy(self, i: int, period: int | None, timeout: float = 10.0) -> PolicyReply | None:
        """Ask learner i for phi^i (the snapshot it took at t = period * M when `period` is given)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for reply in self.session.get(self.keys.policy(i), timeout=2.0):
                if reply.ok is None:
                    continue
                pol = self.rejects.decode(PolicyReply, reply.ok.payload.to_bytes(), self.keys.policy(i))
                if pol is None or pol.learner != i:
                    continue
                if self.guide is not None:
                    bad = layout_mismatch(pol.params, {k: v.shape for k, v in self.guide.params.items()})
                else:
                    bad = ""
                if bad:
                    self.rejects.reject(PolicyReply.KIND, f"learner {i}'s policy does not fit phi^init's layout: {bad}")
                    return None
                if period is None or pol.period >= period:
                    return pol
            if i not in self.live():
                return None
            self.drain(0.05)  # a learner still on its way to the barrier: keep ingesting meanwhile
        return None

    def _publish_guide(self, g: Guide) -> None:
        self.guide = g
        self._guide_bytes = g.encode()
        if self.cfg.guided:
            self.pub_guide.put(self._guide_bytes)
        # eso, drl, single: no guide is ever published. Guide 0 (phi^init, t_stop) is still the
        # answer to a learner's start query: when the run starts and how long it runs.

    # --- the protocol ----------------------------------------------------------------------------
    def start(self) -> bool:
        """Wait for the N learners (or --start-timeout), then publish guide 0 with phi^init."""
        live = self.live()
        waited = time.monotonic() - self.started_at
        if len(live) < self.cfg.learners and waited < self.cfg.start_timeout:
            return False
        if not live:
            raise ChiefError(f"no learner of run {self.cfg.run} appeared within {self.cfg.start_timeout:.0f} s")
        if len(live) < self.cfg.learners:
            log.warning("starting with %d of %d learners after %.0f s", len(live), self.cfg.learners, waited)
        # Algorithm 1, line 1: phi^1 = ... = phi^N = phi^b; every learner initialised identically from the
        # run seed, so any learner's t = 0 policy is the common initialisation.
        pol = None
        for i in sorted(live):
            pol = self.fetch_policy(i, None)
            if pol is not None:
                break
        if pol is None:
            raise ChiefError("no learner answered a policy query")
        t_stop = stop_time_step(0, 0, self.cfg.env_steps, len(live))
        self._publish_guide(Guide(period=0, t=0, best=-1, beta=self.beta, params=pol.params, t_stop=t_stop))
        self.phase = "run"
        self.t0_run = time.monotonic()
        log.info("run %s started: %d learners, %d env steps, t_stop %d", self.cfg.run, len(live),
                 self.cfg.env_steps, t_stop)
        return True

    def period_ready(self, k: int) -> bool:
        got = self.reports.get(k, {})
        waiting_for = self.running() - set(got)
        if not got:
            # Learners already report a later period: period k's reports are lost for good (they went
            # past its barrier's timeout while this chief's link was down); close k with none.
            if any(p > k for p in self.reports):
                log.warning("period %d: no report arrived and learners are past it; going on", k)
                return True
            return False
        if not waiting_for:
            return True
        if time.monotonic() - self.report_first_seen[k] > self.cfg.barrier_timeout:
            log.warning("period %d: no report from %s within %.0f s; going on", k, sorted(waiting_for),
                        self.cfg.barrier_timeout)
            return True
        return False

    def end_period(self, k: int) -> None:
        cfg = self.cfg
        period_reports = self.reports.pop(k, {})
        reports = {i: r.distance for i, r in period_reports.items()}
        self.report_first_seen.pop(k, None)
        prev_best = self.best
        d_best, d_change = period_distances(reports, prev_best)
        # Guide 0 has no best learner (b = -1): nothing moved "unguided", so D_change counts as 0.
        self.d_best, self.d_change = d_best, d_change
        if d_best is not None and cfg.method == "ipe":  # reload: no augmented loss, beta unused
            self.beta = update_beta(self.beta, d_best, d_change or 0.0, cfg.d_search, cfg.rho,
                                    cfg.beta_min, cfg.beta_max)
        live = self.live()
        candidates = live & set(reports) or live
        fallback = prev_best if prev_best in candidates else min(candidates, default=prev_best)
        recent = {i: self.view[i].recent for i in candidates}
        b_new = select_best(recent, candidates, cfg.recent_episodes, fallback)
        pol = None
        tried = set()
        while pol is None and b_new not in tried and b_new >= 0:
            tried.add(b_new)
            pol = self.fetch_policy(b_new, k if cfg.barrier else None)
            if pol is None:
                log.warning("period %d: learner %d did not answer the policy query", k, b_new)
                rest = candidates - tried
                if rest:
                    b_new = select_best({i: self.view[i].recent for i in rest}, rest, cfg.recent_episodes,
                                        min(rest))
        if pol is None:  # keep the previous reference
            assert self.guide is not None
            b_new, params = prev_best, self.guide.params
        else:
            params = pol.params
        self.best = b_new
        if cfg.method == "reload":
            log.info("period %d: phi^b from learner %d (phi %s)", k, b_new, params_digest(params))
        running = self.running()
        t_stop = stop_time_step(k * cfg.period, self.steps_at_period_end(period_reports, running), cfg.env_steps,
                                max(len(running), 1))
        if self.guide is not None and not running:
            t_stop = self.guide.t_stop
        self._publish_guide(Guide(period=k, t=k * cfg.period, best=b_new, beta=self.beta, params=params,
                                  t_stop=t_stop, d_best=d_best, d_change=d_change))
        self.period = k
        means = {i: (sum(v.recent) / len(v.recent) if v.recent else None) for i, v in self.view.items()}
        row = {"period": k, "t": k * cfg.period, "env_steps": self.env_steps(), "beta": self.beta, "best": b_new,
               "d_best": d_best, "d_change": d_change, "reports": reports, "mean_rewards": means}
        self.records.period_row(row)
        fmt = lambda x: "-" if x is None else f"{x:.4g}"  # noqa: E731
        self.out(f"period {k:5d} t {k * cfg.period:7d} env_steps {self.env_steps():8d} beta {self.beta:8.4g} "
                 f"b {b_new} D_best {fmt(d_best)} D_change {fmt(d_change)} "
                 f"R {' '.join(fmt(means[i]) for i in sorted(means))} eval {fmt(self.best_eval())}")

    def current_best(self) -> int:
        """The best learner now (E_r rule); for eso, drl and single the chief never picks one before the end."""
        if self.cfg.guided or self.phase == "done":
            return self.best
        live = self.live() or set(self.view)
        return select_best({i: self.view[i].recent for i in live}, live, self.cfg.recent_episodes, min(live))

    def best_eval(self) -> float | None:
        if not self.evals:
            return None
        last = max(self.evals)
        return max(e.mean_return for e in self.evals[last].values())

    def status(self) -> ChiefStatus:
        live = self.live()
        rows = []
        for i, v in self.view.items():
            st = v.status
            rows.append(LearnerRow(
                learner=i, alive=i in live, t=v.t, env_steps=v.env_steps, last_reward=v.last_reward,
                mean_reward=(sum(v.recent) / len(v.recent)) if v.recent else None, episodes=v.episodes,
                updates_per_s=st.updates_per_s if st else 0.0, last_eval=st.last_eval if st else None,
                phase=st.phase if st else "-").__dict__)
        t = max((v.t for v in self.view.values()), default=0)
        return ChiefStatus(period=self.period, t=t, env_steps=self.env_steps(), env_steps_budget=self.cfg.env_steps,
                           beta=self.beta, best=self.current_best(), learners=rows, d_best=self.d_best,
                           d_change=self.d_change,
                           best_eval=self.best_eval(), elapsed_s=time.monotonic() - self.started_at, phase=self.phase,
                           rejected=dict(self.rejects.counts))

    def finished(self) -> bool:
        """No learner is running (also when the network is asked again), and one reached its t_stop.

        Every learner gone before its end is not an end: a lapse of this chief's own link reports every
        learner gone at once, and they come back when it is restored; serve() waits --peer-timeout for
        them ("no learner alive")."""
        if self.phase != "run" or self.running() or not any(v.ever_alive for v in self.view.values()):
            return False
        self.alive.refresh()
        return not self.running() and any(v.status is not None and v.status.phase == "done"
                                          for v in self.view.values())

    def evals_owed(self) -> int:
        """Evaluations the learners' statuses say they published that have not arrived yet."""
        owed = 0
        for i, v in self.view.items():
            if v.status is not None:
                got = sum(1 for idx in self.evals if i in self.evals[idx])
                owed += max(0, v.status.evals - got)
        return owed

    def finish(self) -> int:
        # An evaluation published just before a learner's final status can still be on its way:
        # the curve waits for every one the statuses promise (at most a few seconds).
        deadline = time.monotonic() + 10.0
        while self.evals_owed() and time.monotonic() < deadline:
            self.drain(0.05)
        if self.evals_owed():
            log.warning("%d evaluations announced by the learners never arrived", self.evals_owed())
        total = self.env_steps()
        expected = sum(sum(v.sent.values()) for v in self.view.values())
        self.best = self.current_best()  # eso, drl, single: picked once, here (section 4.3)
        self.phase = "done"
        self.pub_status.put(self.status().encode())
        self.pub_control.put(Control(command="exit", reason="budget reached" if total >= self.cfg.env_steps
                                     else "no learner left", expected_transitions=expected).encode())
        self.write_results()
        secs = time.monotonic() - (self.t0_run or self.started_at)
        self.out(f"done: {total} of {self.cfg.env_steps} env steps in {secs:.1f} s "
                 f"({1e4 * secs / max(total, 1):.2f} s per 10k env steps), best eval {self.best_eval()}, "
                 f"best learner {self.best}")
        if total < self.cfg.env_steps:
            log.error("the run ended with %d of %d env steps", total, self.cfg.env_steps)
            return 1
        return 0

    def run_steps_at(self, t: int, live: set[int] | None = None) -> int:
        """The run's environment steps at time step t: the sum over learners (LearnerView.steps_at)."""
        live = self.live() if live is None else live
        return sum(v.steps_at(t, self._running_incarnation(i, live)) for i, v in self.view.items())

    def _running_incarnation(self, i: int, live: set[int]) -> str | None:
        st = self.view[i].status
        return st.incarnation if i in live and st is not None and st.phase != "done" else None

    def _curve_row_ready(self, idx: int, live: set[int]) -> bool:
        """Every evaluating learner has published evaluation idx, gone past it, or cannot publish it:
        gone, or done with every evaluation its status promised delivered."""
        for i in self.evaluators:
            v = self.view[i]
            if i not in live or (v.evals and max(v.evals) >= idx):
                continue
            st = v.status
            if st is None or st.phase != "done" or len(v.evals) < st.evals:
                return False
        return True

    def write_curve(self, final: bool = False) -> None:
        """Append the curve rows that are complete (all rows when `final`), in index order.

        The row's environment steps are those the run had actually taken at the evaluation's time
        step: the sum over learners and their incarnations (LearnerView.steps_at), so after a learner
        dies or joins late the x-axis still counts real interactions, not N t.
        """
        live = self.live()
        for idx in sorted(set(self.evals) - self.curve_written):
            if not final and not self._curve_row_ready(idx, live):
                return
            ev = self.evals[idx]
            steps = self.run_steps_at(max(e.t for e in ev.values()), live)
            self.records.curve_row(idx, steps, {i: e.mean_return for i, e in ev.items()})
            self.curve_written.add(idx)

    def write_results(self) -> None:
        """At the end (or a signal): the curve rows still waiting for a learner."""
        self.write_curve(final=True)

    def serve(self, stop) -> int:
        next_status = next_refresh = 0.0
        last_running = time.monotonic()
        while not stop.is_set():
            self.drain(0.02)
            self.write_curve()
            if time.monotonic() >= next_refresh:  # liveliness asked again (AliveSet.refresh)
                self.alive.refresh()
                next_refresh = time.monotonic() + REFRESH_S
            if self.phase == "start":
                self.start()
            elif self.phase == "run":
                # Periods ending before T_initial take no step (Algorithm 1, line 13): guide 0 holds
                # until the first kM >= T_initial.
                k = max(self.period + 1, self.cfg.first_period)
                while self.period_ready(k):
                    self.end_period(k)
                    k += 1
                if self.finished():
                    return self.finish()
                if self.live():
                    last_running = time.monotonic()
                elif time.monotonic() - last_running > self.cfg.peer_timeout:
                    log.error("no learner alive for %.0f s", self.cfg.peer_timeout)
                    return self.finish() or 1
            now = time.monotonic()
            if now >= next_status:
                self.pub_status.put(self.status().encode())
                next_status = now + self.cfg.status_period
        return 130

    def close(self) -> None:
        self.records.close()
        self.alive.undeclare()
        for d in self.decls:
            d.undeclare()
