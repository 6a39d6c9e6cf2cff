"""Learner i of an IPE run: its env copy E^i, its base algorithm, and its side of the protocol.

The time-step loop follows Algorithm 1 (Appendix B) for one i: act (uniform random while
t < T_initial, else the algorithm's exploring action), publish the transition, N updates on
mini-batches from D, and at t = kM the period step (docs/design.md, "The period protocol"). What the
parallel method changes (section 4.3) is its LearnerMethod (learner/methods/); the pieces around the
loop are the guide inbox (guides.py), the mini-batches (batches.py), the evaluations (evaluator.py)
and the status (status.py).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np
import torch
import zenoh

from learner import checkpoint as learner_checkpoint
from learner.algorithm import build_acting, build_algorithm
from learner.batches import MIN_REPLY_BATCHES, BatchStream, Sampler
from learner.device import configure_torch, resolve_device
from learner.envproc import ActingSpec, EnvProcess, choose_action, env_process_wanted
from learner.envs import action_scale, env_dims, make_env
from learner.evaluator import Evaluations, Evaluator
from learner.experience import Experience
from learner.guides import NUDGE_S, GuideInbox, PeerLost, Stopped
from learner.methods import METHODS
from learner.seeds import LearnerSeeds
from learner.status import StatusReporter
from proto import (
    DistanceReport,
    Guide,
    Keys,
    LearnerConfig,
    PolicyReply,
    RejectCounter,
)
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
        self.status, self.stats = pub(keys.learner_status(i)), pub(keys.train_stats(i))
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


class Learner:
    def __init__(self, cfg: LearnerConfig, session: zenoh.Session, children: Children,
                 stop: threading.Event | None = None):
        """`children`: what `fork_children` started (the learner owns them from here on)."""
        self.cfg, self.i, self.session, self.keys = cfg, cfg.id, session, Keys(cfg.run)
        self.stop = stop if stop is not None else threading.Event()  # a signal: every wait ends
        self.rejects = RejectCounter(log)
        configure_torch(cfg.torch_threads)
        self.device = resolve_device(cfg.device)
        self.env, self.eval_env = make_env(cfg.env, cfg.algo), make_env(cfg.env, cfg.algo)
        self.scale = action_scale(self.env.action_space)
        dims = env_dims(self.env)
        self.seeds = LearnerSeeds.of(cfg.seed, self.i)
        self.acting = build_acting(cfg, dims)
        self.algo = build_algorithm(cfg, dims, self.device, self.seeds.update_noise)
        self.param_shapes = {k: tuple(v.shape) for k, v in self.algo.policy.state_dict().items()}
        self.rng = np.random.default_rng(self.seeds.acting_noise)  # the acting streams, here or in the
        self.env.action_space.seed(self.seeds.actions)  # env process (envproc.py): the same seeds
        # run() resets the env process's env once the run's t is known.
        self.envproc: EnvProcess | None = children.envproc
        if self.envproc is not None:
            self.envproc.bind(self.algo.policy)

        # Run state.
        self.incarnation = uuid.uuid4().hex[:12]
        self.t = 0
        self.beta, self.best, self.t_stop = cfg.beta_init, -1, cfg.time_steps
        self.phase = "wait"
        self.resumed_at = -1  # the t of the checkpoint this process went on from (learner_checkpoint.resume)
        self._chief_returns_seen = 0
        self.update_s = 0.0  # wall time inside the updates (status: the learner's busy share)
        self.barrier_s = 0.0  # time spent waiting for guides at period ends (reported at the end)

        self.guides = GuideInbox(session, self.keys, cfg.learners, cfg.period, cfg.peer_timeout, self.param_shapes,
                                 self.stop)
        self.links = Links(session, self.keys, self.i)
        self.snapshot_policy()
        self.experience = Experience(session, self.keys, self.i, self.incarnation, cfg.run)
        self.method = METHODS[cfg.method](self)
        self.n_updates = cfg.n_updates if self.method.updates() else 0
        per_reply = max(self.n_updates, MIN_REPLY_BATCHES)
        self.sampler = Sampler(session, self.keys, self.i, per_reply, cfg.batch_size, cfg.prefetch, timeout=10.0,
                               stop=self.stop)
        self.batches = BatchStream(self.sampler, per_reply, self.device, self.scale, cfg.peer_timeout)
        self.status = StatusReporter(self)
        self.evals = (Evaluations(cfg, self.acting, self.algo.policy_params, self.eval_env, self.scale,
                                  self.seeds.evaluation, self.links.evaluation, children.evaluator)
                      if cfg.eval_every and self.method.evaluates() else None)
        if self.evals is None and children.evaluator is not None:
            children.evaluator.close()  # a DRL actor: nothing of it is evaluated
        # --resume: go on from this learner's checkpoint, its guide applied once the chief is heard.
        self.restored: Guide | None = learner_checkpoint.resume(self) if cfg.resume else None
        self.resumed = self.resumed_at >= 0

    # --- phi in and out --------------------------------------------------------------------------
    def numpy_params(self) -> dict[str, np.ndarray]:
        return {k: v.numpy() for k, v in self.algo.policy_params().items()}

    @staticmethod
    def torch_params(params: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in params.items()}

    def snapshot_policy(self) -> None:
        """What a policy query answers from now on: phi^i as it is (taken at each period end)."""
        self.links.policy_reply = PolicyReply(learner=self.i, t=self.t, period=self.t // self.cfg.period,
                                              params=self.numpy_params()).encode()

    # --- guides ----------------------------------------------------------------------------------
    def fetch_initial_guide(self, timeout: float) -> None:
        """Ask the chief for its current guide; a learner joining a running run takes the run's clock
        from it and starts its policy from phi^b."""
        if self.restored is not None:
            self.guides.offer(self.restored)  # the guide it held; the chief's current one follows
            self._apply_newest()
        g = self.guides.fetch_initial(timeout)
        if g is not None and g.period > 0 and not self.resumed:
            self.t = g.t
            self.algo.load_policy(self.torch_params(g.params), reset_optimizer=False)
            log.info("joined run %s at period %d (t = %d), policy initialised from learner %d",
                     self.cfg.run, g.period, g.t, g.best)
        self._apply_newest()

    def _apply_newest(self) -> None:
        applied = self.guides.applied
        g: Guide | None = self.guides.take()
        if g is None:
            return
        if applied is not None and dataclasses.replace(g, t_stop=applied.t_stop).encode() == applied.encode():
            # The same guide with another t_stop (the chief spreading the rest of the budget): only the
            # time step to stop at changes; a method acts on a guide once (Re-TD3 copies phi^b once).
            self.t_stop = g.t_stop
            return
        if g.t > self.t:
            # The run went on without this learner (its link lapsed past the lease, or it missed the
            # barrier's timeout): it takes the run's clock from the guide and goes on from there.
            log.warning("behind the run: guide %d is for t = %d, this learner is at t = %d; going on from t = %d",
                        g.period, g.t, self.t, g.t)
            self.t = g.t
        self.algo.set_reference(self.torch_params(g.params))
        self.beta, self.best, self.t_stop = g.beta, g.best, g.t_stop
        self.method.on_guide(g)

    def _period_end(self, k: int) -> None:
        """t = kM: snapshot phi^i (what the chief fetches if i is b) and the period's statistics; for the
        methods that exchange periods, from the first kM >= T_initial on (Algorithm 1, line 13: the
        random phase takes no period step), the distance report of eq. (3) and the barrier."""
        self.snapshot_policy()
        self.status.publish_stats()
        if not (self.method.exchanges_periods and k >= self.cfg.first_period):
            return
        states = self.batches.states(self.cfg.distance_batches)
        obs = torch.from_numpy(states.reshape(-1, states.shape[-1])).to(self.device)
        applied = self.guides.applied
        report = DistanceReport(
            learner=self.i, period=k, t=self.t, ref_period=applied.period if applied is not None else 0,
            distance=self.algo.distance_to_ref(obs), env_steps=self.experience.env_steps, updates=self.algo.updates,
            incarnation=self.incarnation).encode()
        self.links.report.put(report)
        if self.cfg.barrier:
            t0 = time.monotonic()
            self.phase = "wait"
            self.guides.wait_for(k, self.cfg.barrier_timeout, tick=self.status.maybe,
                                 resend=lambda: self.links.report.put(report))
            self.phase = "run"
            self.barrier_s += time.monotonic() - t0
            self._apply_newest()

    # --- the time-step loop ----------------------------------------------------------------------
    def _store(self, t: int, obs: np.ndarray, env_action: np.ndarray, next_obs: np.ndarray, reward: float,
               terminated: bool, truncated: bool, reset_obs: np.ndarray | None) -> np.ndarray:
        """Transition t into the shared D (line 11), once the replay server is there (Experience.ensure_server);
        the episode's books; the next state."""
        try:
            self.experience.ensure_server(t, self.cfg.peer_timeout, self.stop)
        except Stopped:
            # A stop while the server is away (a whole run stopped: it went first): t is taken, so its
            # transition goes into the checkpoint unsent, and the resumed learner sends it.
            self.experience.store(t, obs, env_action, next_obs, reward, terminated, truncated, send=False)
            raise
        if not self.experience.store(t, obs, env_action, next_obs, reward, terminated, truncated):
            return next_obs
        return reset_obs if reset_obs is not None else self.env.reset()[0]

    def _update(self, t: int) -> None:
        """The time step's updates, each on its own mini-batch from D (lines 16-24)."""
        guided = self.method.guided(self.best)
        self.status.updating()
        for _ in range(self.algo.updates_at(t, self.n_updates)):
            batch = self.batches.next()
            t0 = time.perf_counter()
            out = self.algo.update(batch, self.beta, guided)
            self.update_s += time.perf_counter() - t0
            self.status.add(out)
        self.algo.end_of_step(t)
        self.status.updated()

    def save(self) -> None:
        """This learner's checkpoint, at its current time step (learner/checkpoint.py)."""
        t0 = time.monotonic()
        learner_checkpoint.save(self)
        log.info("checkpoint at t = %d in %.2f s", self.t, time.monotonic() - t0)

    def _time_step(self, obs):
        """One time step t of Algorithm 1 for this learner (lines 4-29); the next state."""
        cfg = self.cfg
        self.t += 1
        t = self.t
        updating = t >= cfg.t_initial and self.n_updates > 0
        if t >= cfg.t_initial:
            self.method.before_act(t)
        if self.envproc is not None:
            # Lines 6-10 in the env process while this one runs the time step's updates (envproc.py).
            self.envproc.act(explore=t < cfg.t_initial, version=self.algo.policy_steps, t=t)
            try:
                if updating:
                    self._update(t)
            except Stopped:  # t is taken: its transition is kept for the checkpoint all the same (_store)
                self.experience.store(t, obs, *self.envproc.collect()[:5], send=False)
                raise
            env_action, s_next, r, term, trunc, reset_obs = self.envproc.collect()
            obs = self._store(t, obs, env_action, s_next, r, term, trunc, reset_obs)
        else:
            env_action = choose_action(self.acting, self.algo.policy, obs, t < cfg.t_initial,
                                       self.env.action_space, self.rng, t, self.scale)
            next_obs, reward, terminated, truncated, _ = self.env.step(self.scale.step_action(env_action))
            obs = self._store(t, obs, env_action, next_obs, float(reward), terminated, truncated, None)
            if updating:
                self._update(t)
        self.method.after_step(t)
        # Evaluation every R_eval environment steps (section 4.2; environment steps = N t).
        if self.evals is not None and self.evals.due(t):
            self.evals.evaluate(t, (cfg.learners * t) // cfg.eval_every)
        if t % cfg.period == 0:
            self._period_end(t // cfg.period)
        self._apply_newest()
        if t % cfg.checkpoint_steps == 0:  # after the period end's barrier and guide
            self.save()
        self.guides.check_chief()
        if self.guides.chief_returns != self._chief_returns_seen:
            self._chief_returns_seen = self.guides.chief_returns
            if self.evals is not None:
                self.evals.publish_again()
        self.status.maybe()
        return obs

    def run(self, stop: threading.Event) -> None:
        cfg = self.cfg
        env_seed = self.seeds.env + self.t  # a restored learner starts a new episode, not the first one again
        obs = self.envproc.reset(env_seed) if self.envproc is not None else self.env.reset(seed=env_seed)[0]
        if self.evals is not None:
            self.evals.index = (cfg.learners * self.t) // cfg.eval_every  # a late joiner's next one
            self.evals.resume()  # a restored learner: what its checkpoint had in flight
        self.phase = "run"
        log.info("%s %d of run %s (%s, %s) on %s: t_stop %d, %d update opportunities per time step",
                 self.method.role, self.i, cfg.run, cfg.algo, cfg.method, cfg.env, self.t_stop, self.n_updates)
        try:
            # A resumed learner's first updates sample D: what its checkpoint kept goes back in first
            # (D may have come back without it, or empty: learner/experience.py).
            self.experience.ensure_server(self.t, cfg.peer_timeout, stop)
            while True:
                while self.t < self.t_stop and not stop.is_set() and not self.guides.exit_requested.is_set():
                    obs = self._time_step(obs)
                if stop.is_set():
                    return
                self._end_of_share()
                if not self._more_to_do():
                    return
                log.info("t_stop moved to %d: going on from t = %d", self.t_stop, self.t)
                self.phase = "run"
        except Stopped:
            return

    def _end_of_share(self) -> None:
        """At t_stop (or the chief's exit): the curve's last point, every evaluation owed published, "done"."""
        cfg = self.cfg
        if self.evals is not None and self.t >= self.t_stop and (cfg.learners * self.t) % cfg.eval_every:
            self.evals.evaluate(self.t, self.evals.index + 1)  # the curve's last point: the end of the budget
        if self.evals is not None:
            self.evals.collect(wait=cfg.peer_timeout)  # every evaluation owed is published before "done"
        self.phase = "done"
        self.status.maybe(force=True)

    def _more_to_do(self) -> bool:
        """At t_stop, stay reachable (policy queries) and say "done" until the chief says exit (False) or
        moves t_stop past t (True): a learner that died meanwhile left budget for those still here
        (docs/design.md, "Budget"). A chief gone for --peer-timeout ends the wait (False)."""
        g = self.guides
        nudged = [time.monotonic()]

        def tick() -> None:
            self.status.maybe()
            if time.monotonic() - nudged[0] >= NUDGE_S:  # a guide lost in a lapse of the link
                nudged[0] = time.monotonic()
                g.ask_current()

        try:
            g.wait(lambda: g.newest is not None and g.newest.t_stop > self.t, math.inf, tick)
        except PeerLost as exc:
            log.warning("%s; leaving at t_stop", exc)
            return False
        if g.exit_requested.is_set() or self.stop.is_set():
            return False
        self._apply_newest()
        return self.t < self.t_stop

    def close(self) -> None:
        self.experience.close()
        self.guides.close()
        self.method.close()
        self.links.close()
        if self.envproc is not None:
            self.envproc.close()
        self.env.close()
        self.eval_env.close()
        if self.evals is not None:
            self.evals.close()
