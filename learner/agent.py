"""Learner i of an IPE run over Zenoh: the learner core (learner/core.py: Algorithm 1 for one i)
driven in its own process, with the run around it: the guide inbox and the barrier (guides.py), the
transitions and episodes to D and the chief (experience.py), the mini-batches from D (batches.py),
the evaluations (evaluator.py), the status (status.py) and the checkpoint (checkpoint.py).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from dataclasses import dataclass

import zenoh

from learner import checkpoint as learner_checkpoint
from learner.algorithm import build_acting
from learner.batches import MIN_REPLY_BATCHES, BatchStream, Sampler
from learner.core import LearnerCore, Parts
from learner.device import configure_torch, resolve_device
from learner.envproc import ActingSpec, EnvProcess, env_process_wanted
from learner.envs import env_dims, make_env
from learner.evaluator import Evaluator
from learner.experience import Experience
from learner.guides import NUDGE_S, GuideInbox
from learner.loop import Period, algorithm1, run_alone
from learner.methods import METHODS
from learner.methods.base import MethodContext
from learner.nets import numpy_params
from learner.seeds import LearnerSeeds
from learner.shared import ZenohSharedPolicy
from learner.status import Rates, StatusReporter
from learner.steps import StepsSender
from learner.stops import PeerLost, Stopped
from proto import Guide, Keys, LearnerConfig, RejectCounter, params_digest
from proto.events import said
from proto.transport import BLOCK

log = logging.getLogger("learner")


class Links:
    """The learner's publishers to the chief and its policy queryable, which answers with the snapshot
    of phi^i in `policy_reply` (proto/README.md, "Key expressions"); transitions and episodes:
    learner/experience.py."""

    def __init__(self, session: zenoh.Session, keys: Keys, i: int):
        def pub(key: str):
            return session.declare_publisher(key, congestion_control=BLOCK)

        self.report, self.evaluation = pub(keys.report(i)), pub(keys.evaluation(i))
        self.status, self.stats, self.steps = pub(keys.learner_status(i)), pub(keys.train_stats(i)), pub(keys.steps(i))
        self.policy_key = keys.policy(i)
        self.policy_reply = b""
        self.policy = session.declare_queryable(self.policy_key, self._on_policy_query)

    def _on_policy_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.policy_key, self.policy_reply)

    def close(self) -> None:
        self.policy.undeclare()


@dataclass
class Children:
    """The learner's child processes, started before the learner itself is built (`fork_children`)."""

    envproc: EnvProcess | None = None
    evaluator: Evaluator | None = None

    def close(self) -> None:
        for child in (self.envproc, self.evaluator):
            if child is not None:
                child.close()


def fork_children(cfg: LearnerConfig) -> Children:
    """The env process (where --env-process wants one) and the evaluation process (unless --eval-inline
    or no evaluations), forked from this process, which must have no other thread yet and no Zenoh
    session (learner/child.py): a learner calls this first, before it joins its run. The env process
    copies phi^i once the learner has built it (`EnvProcess.bind`)."""
    if threading.active_count() != 1:
        raise RuntimeError("fork_children: this process already runs other threads; a fork could copy their "
                           "locks held")
    env = make_env(cfg.env, cfg.algo)
    try:
        dims = env_dims(env)
    finally:
        env.close()
    acting = build_acting(cfg, dims)
    seeds = LearnerSeeds.of(cfg.seed, cfg.id)
    children = Children()
    try:
        if env_process_wanted(cfg):
            spec = ActingSpec(cfg.env, seeds.actions, seeds.acting_noise, acting)
            children.envproc = EnvProcess(spec, acting.make_policy(), start_method="fork")
        if cfg.eval_every and not cfg.eval_inline:
            children.evaluator = Evaluator(cfg.env, acting, cfg.eval_episodes, start_method="fork")
    except BaseException:
        children.close()
        raise
    return children


class ZenohStore:
    """D for the core: transitions gathered into groups, each published once the replay server is there
    (Experience)."""

    def __init__(self, experience: Experience, peer_timeout: float, stop: threading.Event):
        self.experience, self.peer_timeout, self.stop = experience, peer_timeout, stop
        self.books = experience.books

    @property
    def env_steps(self) -> int:
        return self.experience.env_steps

    def store(self, t: int, obs, action, next_obs, reward: float, terminated: bool, truncated: bool) -> bool:
        xp = self.experience
        if xp.pending and t != xp.first_pending + xp.pending:  # t moved on (a learner behind the run)
            self.flush()
        ended = xp.store(t, obs, action, next_obs, reward, terminated, truncated)
        if xp.due:
            self.flush()
        return ended

    def kept(self, t: int, obs, action, next_obs, reward: float, terminated: bool, truncated: bool) -> None:
        """A stop came first (a whole run stopped: the server went first): t is taken, so its transition
        goes into the checkpoint unsent, and the resumed learner sends it."""
        xp = self.experience
        if xp.pending and t != xp.first_pending + xp.pending:
            xp.send_group(send=False)
        xp.store(t, obs, action, next_obs, reward, terminated, truncated, send=False)
        xp.send_group(send=False)

    def flush(self) -> None:
        """The group gathered so far into D. A stop that came first (a whole run stopped: the server went
        first) leaves it in the checkpoint unsent: its steps are taken, and the resumed learner sends it."""
        xp = self.experience
        if not xp.pending:
            return
        try:
            xp.ensure_server(xp.first_pending, self.peer_timeout, self.stop)
        except Stopped:
            xp.send_group(send=False)
            raise
        xp.send_group()


class Learner:
    def __init__(self, cfg: LearnerConfig, session: zenoh.Session, children: Children,
                 stop: threading.Event | None = None):
        """`children`: what `fork_children` started (the learner owns them from here on)."""
        self.cfg, self.i, self.session, self.keys = cfg, cfg.id, session, Keys(cfg.run)
        self.stop = stop if stop is not None else threading.Event()  # a signal: every wait ends
        self.rejects = RejectCounter(log)
        configure_torch(cfg.torch_threads)
        device = resolve_device(cfg.device)
        self.parts = parts = Parts.build(cfg, device)
        algo = parts.algo
        shapes = {k: tuple(v.shape) for k, v in algo.policy.state_dict().items()}
        # run() resets the env process's env once the run's t is known.
        self.envproc: EnvProcess | None = children.envproc
        if self.envproc is not None:
            self.envproc.bind(algo.policy)

        self.incarnation = uuid.uuid4().hex[:12]
        self.phase = "wait"
        self.resume_point = (-1, "", -1)  # the t of the checkpoint it went on from, its writer and where that began
        self.barrier_s = 0.0  # time spent waiting for guides at period ends (reported at the end)

        self.guides = GuideInbox(session, self.keys, cfg.learners, cfg.period, cfg.peer_timeout, shapes, self.stop)
        self.links = Links(session, self.keys, self.i)
        self.experience = Experience(session, self.keys, self.i, self.incarnation, cfg.run)
        self.shared = ZenohSharedPolicy(session, self.keys, shapes, self.rejects, self.stop,
                                        self.guides.exit_requested.is_set)
        method = METHODS[cfg.method](MethodContext(self.i, cfg, algo, self.shared, self.snapshot_policy))
        per_reply = max(cfg.n_updates if method.updates() else 0, MIN_REPLY_BATCHES)
        self.d = ZenohStore(self.experience, cfg.peer_timeout, self.stop)
        # While no sample comes (D empty), the group being gathered goes: it may be all D would hold.
        self.sampler = Sampler(session, self.keys, self.i, per_reply, cfg.batch_size, cfg.prefetch, timeout=10.0,
                               stop=self.stop, on_wait=self.d.flush)
        batches = BatchStream(self.sampler, per_reply, device, parts.scale, cfg.peer_timeout)
        evals = parts.evaluations(cfg, method.evaluates(), self.links.evaluation, children.evaluator)
        if evals is None and children.evaluator is not None:
            children.evaluator.close()  # a DRL actor: nothing of it is evaluated
        self.core = LearnerCore(cfg, parts, method, self.d, batches, evals, device, self.envproc,
                                snapshot=self.snapshot_policy)
        self.algo, self.method, self.evals = algo, method, evals
        self.status = StatusReporter(cfg.status_period, self._send_status)
        self.steps = StepsSender(self.links.steps.put, self.i, self.incarnation, cfg.status_period)
        self.guides.on_acks(self.i, self.steps.on_ack, self.evals.on_ack if self.evals is not None else None)
        self.rates = Rates()
        self.snapshot_policy()
        # --resume: go on from this learner's checkpoint, its guide applied once the chief is heard.
        self.restored: Guide | None = self._resume() if cfg.resume else None
        self.resumed = self.resume_point[0] >= 0

    @property
    def t(self) -> int:
        return self.core.t

    def _resume(self) -> Guide | None:
        """This learner's latest checkpoint into its parts; the guide it held. A restored learner is a new
        incarnation: its env steps count from 0, and `resume_point` tells the chief from which t its
        predecessors' steps run."""
        if (state := learner_checkpoint.load(self.cfg)) is None:
            return None
        g = learner_checkpoint.restore(state, self.core, self.experience, self.evals)
        self.resume_point = (self.core.t, *state["writer"])
        log.info("resumed from its checkpoint at t = %d", self.core.t)
        return g

    def snapshot_policy(self) -> None:
        """What a policy query answers from now on: phi^i as it is (taken at each period end)."""
        self.links.policy_reply = self.core.policy_reply().encode()

    # --- guides ----------------------------------------------------------------------------------
    def fetch_initial_guide(self, timeout: float) -> None:
        """Ask the chief for its current guide; a learner joining a running run takes the run's clock
        from it and starts its policy from phi^b."""
        if self.restored is not None:
            self.guides.offer(self.restored)  # the guide it held; the chief's current one follows
            self._apply_newest()
        g = self.guides.fetch_initial(timeout)
        if g is not None and g.period > 0 and not self.resumed:
            self.core.join(g)
            said(log, "joined", "joined run {run} at period {period} (t = {t}), policy initialised from learner "
                 "{best}", run=self.cfg.run, period=g.period, t=g.t, best=g.best)
        self._apply_newest()

    def _apply_newest(self) -> None:
        if (g := self.guides.take()) is not None:
            self.core.take(g)
        if (b := self.guides.take_budget()) is not None:
            self.core.take_budget(b)

    def _period_end(self, period: Period) -> None:
        """t = kM, phi^i's snapshot taken and the report made (learner/loop.py): the period's statistics;
        the report, and with the barrier the wait for guide k (docs/design.md, "The period protocol")."""
        k, report = period
        if (stats := self.core.train_stats(self.incarnation, self.rates.updates_per_s)) is not None:
            self.links.stats.put(stats.encode())  # the means of the update's values since the last ones
        if report is None:
            return
        payload = report.encode()
        self.links.report.put(payload)
        if self.cfg.barrier:
            t0 = time.monotonic()
            self.phase = "wait"
            self.guides.wait_for(k, self.cfg.barrier_timeout, tick=self.report,
                                 resend=lambda: self.links.report.put(payload))
            self.phase = "run"
            self.barrier_s += time.monotonic() - t0
            self._apply_newest()

    # --- status ----------------------------------------------------------------------------------
    def report(self, force: bool = False) -> None:
        """The step account as it changes (learner/steps.py), the status every --status-period s; both, and
        the evaluations, again to a chief back from a restart or a lapse (it may lack them)."""
        if self.guides.chief_came_back():
            self.steps.unack()
            if self.evals is not None:
                self.evals.publish_again()
        self.experience.catch_up(self.cfg.peer_timeout, self.stop)
        self.status.maybe(force)  # first: it publishes the evaluations finished, which the account counts
        held = self.experience.predecessor or ("", -1)
        self.steps.note(self.core.account(self.phase == "done", self.experience.transitions_sent,
                                          self.resume_point, held))
        self.steps.maybe()

    def _send_status(self) -> None:
        """The status message; results of finished evaluations are published on the way."""
        if self.evals is not None:
            self.evals.collect()
        self.rates.update(self.algo.updates, self.experience.env_steps)
        xp, g = self.experience, self.guides
        rejected = {**g.rejects.counts, **self.rejects.counts, **xp.rejects.counts,
                    **{f"sample/{k}": n for k, n in self.sampler.rejects.counts.items()}}
        self.links.status.put(self.core.status(
            self.phase, self.incarnation, updates_per_s=self.rates.updates_per_s, steps_per_s=self.rates.steps_per_s,
            transitions_sent=xp.transitions_sent, rejected=rejected).encode())

    def mean_update_rate(self) -> float:
        return self.core.stats.rate(self.algo.updates)

    # --- the run ---------------------------------------------------------------------------------
    def save(self) -> None:
        """This learner's checkpoint, at its current time step (learner/checkpoint.py)."""
        t0 = time.monotonic()
        learner_checkpoint.save(self.cfg, self.core, self.experience, self.evals, self.incarnation)
        log.info("checkpoint at t = %d in %.2f s", self.core.t, time.monotonic() - t0)

    # --- the loop's ports (learner/loop.py) ---------------------------------------------------
    def going_on(self) -> bool:
        return not self.stop.is_set() and not self.guides.exit_requested.is_set()

    def kept(self, t: int, obs, action, next_obs, reward: float, terminated: bool, truncated: bool) -> None:
        self.d.kept(t, obs, action, next_obs, reward, terminated, truncated)

    def take_guide(self) -> None:
        self._apply_newest()

    def after_step(self, t: int) -> None:
        """After the period end's guide: the checkpoint when due (also at the first period step, so that a
        learner killed early has one, whatever --checkpoint-steps is); the chief's presence; the account."""
        cfg = self.cfg
        if t % cfg.checkpoint_steps == 0 or t == cfg.first_period * cfg.period:
            self.save()
        self.guides.check_chief()
        self.report()

    def run(self, stop: threading.Event) -> None:
        cfg, core = self.cfg, self.core
        obs = core.reset()
        if self.evals is not None:
            self.evals.index = (cfg.learners * core.t) // cfg.eval_every  # a late joiner's next one
            self.evals.resume()  # a restored learner: what its checkpoint had in flight
        self.phase = "run"
        said(log, "role", "{role} {i} of run {run} ({algo}, {method}) on {env}: t_stop {t_stop}, {updates} updates/t",
             role=self.method.role, i=self.i, run=cfg.run, algo=cfg.algo, method=cfg.method, env=cfg.env,
             t_stop=core.t_stop, updates=core.n_updates)
        if core.t == 0 and not self.resumed:  # runs of a seed share phi^init (Alg. 1, line 1): checkable
            said(log, "phi_init", "phi^init {phi}", phi=params_digest(numpy_params(core.algo)))
        try:
            # A resumed learner's first updates sample D: what its checkpoint kept goes back in first
            # (D may have come back without it, or empty: learner/experience.py).
            self.experience.ensure_server(core.t, cfg.peer_timeout, stop)
            while True:
                obs = run_alone(algorithm1(core, obs, self), self._period_end)
                if stop.is_set():
                    return
                core.end_of_share(wait=cfg.peer_timeout)  # every evaluation owed is published before "done"
                self.phase = "done"
                self.report(force=True)
                if not self._more_to_do():
                    return
                said(log, "t_stop_moved", "t_stop moved to {t_stop}: going on from {t}", t_stop=core.t_stop, t=core.t)
                self.phase = "run"
        except Stopped:
            return

    def _more_to_do(self) -> bool:
        """At t_stop, stay reachable (policy queries) and say "done" until the chief says exit (False) or
        moves t_stop past t (True): a learner that died meanwhile left budget for those still here
        (docs/design.md, "Budget"). A chief gone for --peer-timeout ends the wait (False)."""
        g, core = self.guides, self.core
        nudged = [time.monotonic()]

        def tick() -> None:
            self.report()
            if time.monotonic() - nudged[0] >= NUDGE_S:  # a guide lost in a lapse of the link
                nudged[0] = time.monotonic()
                g.ask_current()

        try:
            g.wait(lambda: g.budget is not None and g.budget.t_stop > core.t, math.inf, tick)
        except PeerLost as exc:
            log.warning("%s; leaving at t_stop", exc)
            return False
        if g.exit_requested.is_set() or self.stop.is_set():
            return False
        self._apply_newest()
        return core.t < core.t_stop

    def close(self) -> None:
        for part in (self.experience, self.guides, self.shared, self.links, self.envproc, self.parts, self.evals):
            if part is not None:
                part.close()
