"""Learner i of an IPE run: its env copy E^i, its TD3, and its side of the protocol.

The time-step loop follows Algorithm 1 (Appendix B) for one i: act (uniform random while
t < T_initial, else pi^i(s) + N(0, sigma^2)), publish the transition, N updates on mini-batches
from D, and at t = kM the distance report and the period barrier (DESIGN step 3-5).
"""

from __future__ import annotations

import collections
import copy
import logging
import os
import threading
import time
import uuid
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import zenoh

from learner.algos import acting_from_config, algo_from_config, updates_at
from learner.device import configure_torch, resolve_device
from learner.envproc import ActingSpec, EnvProcess, choose_action
from learner.envs import action_scale, make_env
from learner.evaluator import EvalDone, EvalJob, Evaluator, run_episodes
from learner.nets import Batch
from learner.td3 import TD3
from proto import (
    Control,
    DistanceReport,
    EpisodeReward,
    EvalResult,
    Guide,
    Keys,
    LearnerConfig,
    LearnerStatus,
    PolicyReply,
    RejectCounter,
    SampleReply,
    SampleRequest,
    TrainStats,
    Transition,
    layout_mismatch,
    params_digest,
)
from proto.transport import BLOCK

log = logging.getLogger("learner")


MIN_REPLY_BATCHES = 4


class PeerLost(RuntimeError):
    """The replay server or the chief is gone for longer than --peer-timeout."""


def derived_seed(seed: int, i: int, stream: int) -> int:
    """Learner i's seed for one purpose (env, noise, eval), derived from the run seed."""
    return int(np.random.SeedSequence([seed, i, stream]).generate_state(1)[0])


def td3_from_config(cfg: LearnerConfig, obs_dim: int, act_dim: int, device: torch.device) -> TD3:
    """Learner i's TD3 as the run's flags define it (also the benchmark's tight loop: the same update)."""
    return algo_from_config(cfg, obs_dim, act_dim, 0, device, noise_seed=derived_seed(cfg.seed, cfg.id, 1))


def env_process_wanted(cfg: LearnerConfig) -> bool:
    """--env-process auto: on where this machine has two cores for every learner of the run (the
    learner's updates and its acting half each get one); on a box that already runs more learners
    than that, a second process per learner only adds switches (bench/NOTES.md)."""
    if cfg.env_process != "auto":
        return cfg.env_process == "on"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return cores >= 2 * cfg.learners


def to_numpy_params(params: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in params.items()}


def to_torch_params(params: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in params.items()}


class Sampler:
    """Keeps `depth` sample queries in flight so that an update never waits on the network."""

    def __init__(self, session: zenoh.Session, keys: Keys, learner: int, batches: int, batch_size: int,
                 depth: int, timeout: float):
        self.session = session
        self.key = keys.replay_sample
        self.request = SampleRequest(learner=learner, batches=batches, batch_size=batch_size).encode()
        self.depth = depth
        self.timeout = timeout
        self.pending: collections.deque = collections.deque()
        self.rejects = RejectCounter(log)

    def _issue(self) -> None:
        self.pending.append(self.session.get(self.key, payload=self.request, timeout=self.timeout))

    def next(self, give_up_at: float) -> SampleReply:
        """The next reply; re-asks while the buffer is empty or a reply is lost."""
        while True:
            while len(self.pending) < self.depth:
                self._issue()
            handler = self.pending.popleft()
            self._issue()
            got = None
            for reply in handler:
                if reply.ok is not None:
                    got = self.rejects.decode(SampleReply, reply.ok.payload.to_bytes(), self.key)
                break
            if got is not None:
                return got
            if time.monotonic() > give_up_at:
                raise PeerLost("no sample reply from the replay server")
            time.sleep(0.01)  # pacing while the buffer fills or the server restarts


class Learner:
    def __init__(self, cfg: LearnerConfig, session: zenoh.Session):
        self.cfg = cfg
        self.i = cfg.id
        self.session = session
        self.keys = Keys(cfg.run)
        self.rejects = RejectCounter(log)
        configure_torch(cfg.torch_threads)
        self.device = resolve_device(cfg.device)

        self.env = make_env(cfg.env, cfg.algo)
        self.eval_env = make_env(cfg.env, cfg.algo)
        assert isinstance(self.env.observation_space, gym.spaces.Box)  # make_env refuses anything else
        self.scale = action_scale(self.env.action_space)
        obs_dim = self.env.observation_space.shape[0]
        space = self.env.action_space
        discrete = isinstance(space, gym.spaces.Discrete)
        # A discrete action travels as its index in a float32 vector of length 1 (envs.DiscreteActions).
        act_dim = 1 if discrete else space.shape[0]  # type: ignore[index]
        n_actions = int(space.n) if isinstance(space, gym.spaces.Discrete) else 0
        if not self.scale.identity:
            self._center = torch.as_tensor(self.scale.center, device=self.device)  # type: ignore[union-attr]
            self._half = torch.as_tensor(self.scale.half, device=self.device)  # type: ignore[union-attr]
        self.acting = acting_from_config(cfg, obs_dim, act_dim, n_actions)
        self.algo = algo_from_config(cfg, obs_dim, act_dim, n_actions, self.device,
                                     noise_seed=derived_seed(cfg.seed, cfg.id, 1))  # as td3_from_config
        self._param_shapes = {k: tuple(v.shape) for k, v in self.algo.policy.state_dict().items()}
        # --method drl: learner 0 is the one learner; the others are actors that act with its policy
        # (pulled over Zenoh) and never update.
        self.actor_role = cfg.method == "drl" and self.i != 0
        self.n_updates = 0 if self.actor_role else cfg.n_updates
        # The acting streams (here, or in the env process: the same seeds, envproc.py).
        self.noise_seed = derived_seed(cfg.seed, self.i, 2)
        self.action_seed = derived_seed(cfg.seed, self.i, 3)
        self.rng = np.random.default_rng(self.noise_seed)
        self.env.action_space.seed(self.action_seed)
        self.env_seed = derived_seed(cfg.seed, self.i, 0) % (2**31)
        self.eval_seed = derived_seed(cfg.seed, self.i, 4) % (2**31)

        # Run state.
        self.incarnation = uuid.uuid4().hex[:12]
        self.t = 0
        self.env_steps = 0  # steps this process has taken (a late joiner starts from the guide's t)
        self.episodes = 0
        self.transitions_sent = 0
        self.last_reward: float | None = None
        self.last_eval: float | None = None
        self.eval_index = 0
        self.guide: Guide | None = None
        self.beta = cfg.beta_init
        self.best = -1
        self.t_stop = cfg.time_steps
        self.phase = "wait"
        self.exit_requested = threading.Event()

        # Guides arrive on a Zenoh thread; the loop takes the newest under this condition.
        self._cond = threading.Condition()
        self._newest: Guide | None = None
        self._chief_alive = threading.Event()
        self._chief_lost_at: float | None = None

        self.pub_transition = session.declare_publisher(self.keys.transitions(self.i), congestion_control=BLOCK)
        self.pub_episode = session.declare_publisher(self.keys.episode(self.i), congestion_control=BLOCK)
        self.pub_report = session.declare_publisher(self.keys.report(self.i), congestion_control=BLOCK)
        self.pub_eval = session.declare_publisher(self.keys.evaluation(self.i), congestion_control=BLOCK)
        self.pub_status = session.declare_publisher(self.keys.learner_status(self.i), congestion_control=BLOCK)
        self.pub_stats = session.declare_publisher(self.keys.train_stats(self.i), congestion_control=BLOCK)
        # Sums and counts of what each update returns (0-d tensors: no device sync per update),
        # read and sent once a period as TrainStats (the chief's TensorBoard scalars).
        self._stat_sum: dict[str, torch.Tensor] = {}
        self._stat_n: dict[str, int] = {}
        self._policy_reply = self._snapshot_policy()
        self.decls: list[Any] = [
            session.declare_subscriber(self.keys.guide, self._on_guide),
            session.declare_subscriber(self.keys.control, self._on_control),
            session.declare_queryable(self.keys.policy(self.i), self._on_policy_query),
            session.liveliness().declare_subscriber(self.keys.alive("chief", 0), self._on_chief_alive, history=True),
        ]
        # A reply carries the mini-batches of at least MIN_REPLY_BATCHES updates: at 1 update per
        # time step a query per step cost ~5% of the step (bench/NOTES.md). Each is still drawn
        # uniformly from D when the server answers, a few time steps before it is used.
        self.per_reply = max(self.n_updates, MIN_REPLY_BATCHES)
        self.sampler = Sampler(session, self.keys, self.i, self.per_reply, cfg.batch_size,
                               cfg.prefetch, timeout=10.0)
        self._queued: collections.deque[Batch] = collections.deque()
        self._rate = (time.monotonic(), 0, 0)
        self.updates_per_s = 0.0
        self.steps_per_s = 0.0
        self._next_status = 0.0
        self._first_update_at: float | None = None
        self._last_update_at = 0.0
        self._ep_return, self._ep_len = 0.0, 0
        # Acting and the env copy in a child process (envproc.py); seeds and streams are the same.
        self.envproc = EnvProcess(ActingSpec(cfg.env, self.env_seed, self.action_seed, self.noise_seed, self.acting),
                                  self.algo.policy) if env_process_wanted(cfg) else None
        self.evals_published = 0
        self.update_s = 0.0  # wall time inside TD3.update (status: the learner's busy share)
        self.barrier_s = 0.0  # time spent waiting for guides at period ends (reported at the end)
        # drl: one policy, evaluated once (by learner 0), not once per actor.
        self.evaluates = bool(cfg.eval_every) and not self.actor_role
        self.evaluator = (Evaluator(cfg.env, self.acting, cfg.eval_episodes)
                          if self.evaluates and not cfg.eval_inline else None)
        # drl: learner 0 publishes phi every --actor-sync time steps; actors take the newest.
        self._shared: PolicyReply | None = None
        self._shared_t = -1  # time step of the shared policy loaded here (actors)
        self.pub_shared = (session.declare_publisher(self.keys.drl_policy, congestion_control=BLOCK)
                           if cfg.method == "drl" and not self.actor_role else None)
        if self.actor_role:
            self.decls.append(session.declare_subscriber(self.keys.drl_policy, self._on_shared_policy))

    # --- Zenoh callbacks (decode and hand over; no work here) ------------------------------------
    def _on_guide(self, sample: zenoh.Sample) -> None:
        g = self.rejects.decode(Guide, sample.payload.to_bytes(), str(sample.key_expr))
        if g is not None:
            self._offer_guide(g)

    def _offer_guide(self, g: Guide) -> None:
        if not -1 <= g.best < self.cfg.learners:
            self.rejects.reject(Guide.KIND, f"best learner {g.best} outside the run")
            return
        bad = layout_mismatch(g.params, self._param_shapes)
        if bad:
            self.rejects.reject(Guide.KIND, f"phi^b does not fit this policy: {bad}")
            return
        if self.guide is not None and g.period > self.t // self.cfg.period + 1:
            # A running learner is never behind the chief's latest period end; such a guide is stray.
            self.rejects.reject(Guide.KIND, f"guide {g.period} is ahead of this learner's period "
                                f"{self.t // self.cfg.period}")
            return
        with self._cond:
            if self._newest is None or g.period > self._newest.period or (
                    g.period == self._newest.period and g.t_stop != self._newest.t_stop):
                self._newest = g
                self._cond.notify_all()

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = self.rejects.decode(Control, sample.payload.to_bytes(), str(sample.key_expr))
        if msg is not None and msg.command == "exit":
            self.exit_requested.set()
            with self._cond:
                self._cond.notify_all()

    def _on_policy_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.policy(self.i), self._policy_reply)

    def _on_shared_policy(self, sample: zenoh.Sample) -> None:
        pol = self.rejects.decode(PolicyReply, sample.payload.to_bytes(), str(sample.key_expr))
        if pol is None:
            return
        bad = layout_mismatch(pol.params, self._param_shapes)
        if bad:
            self.rejects.reject(PolicyReply.KIND, f"the shared policy does not fit this one: {bad}")
            return
        with self._cond:
            if self._shared is None or pol.t > self._shared.t:
                self._shared = pol
                self._cond.notify_all()

    def _follow_learner(self, t: int) -> None:
        """drl actor, before acting at time step t: take the newest shared policy, waiting (at most
        --barrier-timeout s) for one of time step t - --actor-sync or later."""
        need = t - self.cfg.actor_sync
        deadline = time.monotonic() + self.cfg.barrier_timeout
        with self._cond:
            while (self._shared is None or self._shared.t < need) and not self.exit_requested.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("t = %d: no policy of time step %d from learner 0 after %.0f s; acting with "
                                "time step %d's", t, need, self.cfg.barrier_timeout, self._shared_t)
                    break
                self._check_chief()
                self._cond.wait(min(left, 0.5))
            pol = self._shared
        if pol is not None and pol.t > self._shared_t:
            self.algo.load_policy(to_torch_params(pol.params), reset_optimizer=False)
            self._shared_t = pol.t
            if t % self.cfg.period == 0:  # now and then, what it acts with (tests/test_integration_methods.py)
                log.info("t = %d: acting with learner 0's policy of t = %d (phi %s)", t, pol.t,
                         params_digest(to_numpy_params(self.algo.policy_params())))

    def _on_chief_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._chief_alive.set()
            self._chief_lost_at = None
        else:
            self._chief_alive.clear()
            self._chief_lost_at = time.monotonic()
            with self._cond:
                self._cond.notify_all()

    # --- protocol pieces -------------------------------------------------------------------------
    def _snapshot_policy(self) -> bytes:
        period = self.t // self.cfg.period
        return PolicyReply(learner=self.i, t=self.t, period=period,
                           params=to_numpy_params(self.algo.policy_params())).encode()

    def _check_chief(self) -> None:
        lost = self._chief_lost_at
        if lost is not None and time.monotonic() - lost > self.cfg.peer_timeout:
            raise PeerLost(f"the chief of run {self.cfg.run} has been gone for {self.cfg.peer_timeout:.0f} s")

    def fetch_initial_guide(self, timeout: float) -> None:
        """Ask the chief for its current guide (a late joiner gets the run's current one)."""
        deadline = time.monotonic() + timeout
        while self._newest is None and not self.exit_requested.is_set():
            for reply in self.session.get(self.keys.guide, timeout=2.0):
                if reply.ok is not None:
                    g = self.rejects.decode(Guide, reply.ok.payload.to_bytes(), self.keys.guide)
                    if g is not None:
                        self._offer_guide(g)
            if self._newest is not None:
                break
            self._check_chief()
            if time.monotonic() > deadline:
                raise PeerLost(f"the chief of run {self.cfg.run} gave no guide within {timeout:.0f} s")
            with self._cond:
                self._cond.wait(0.5)  # a published guide wakes us earlier
        g = self._newest
        if g is not None and g.period > 0:
            # A learner joining a running run: take the run's clock and start from phi^b.
            self.t = g.t
            self.algo.load_policy(to_torch_params(g.params), reset_optimizer=False)
            log.info("joined run %s at period %d (t = %d), policy initialised from learner %d",
                     self.cfg.run, g.period, g.t, g.best)
        self._apply_newest()

    def _apply_newest(self) -> None:
        with self._cond:
            g = self._newest
        if g is None or g is self.guide:
            return
        self.algo.set_reference(to_torch_params(g.params))
        self.guide, self.beta, self.best, self.t_stop = g, g.beta, g.best, g.t_stop
        if self.cfg.method == "reload" and g.period > 0 and 0 <= g.best != self.i:
            # Re-TD3 (section 4.3): every M' time steps phi^b replaces this learner's policy.
            self.algo.load_policy(to_torch_params(g.params), reset_optimizer=self.cfg.reload_reset_optimizer)
            self._policy_reply = self._snapshot_policy()  # what it holds now: phi^b, bit for bit
            log.info("period %d: policy reloaded from learner %d (phi %s)", g.period, g.best,
                     params_digest(to_numpy_params(self.algo.policy_params())))

    def _wait_for_guide(self, period: int) -> None:
        """The period barrier: wait for guide `period` (or newer), at most --barrier-timeout s."""
        t0 = time.monotonic()
        deadline = t0 + self.cfg.barrier_timeout
        self.phase = "wait"
        with self._cond:
            while (self._newest is None or self._newest.period < period) and not self.exit_requested.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("no guide %d after %.0f s: going on with guide %d", period,
                                self.cfg.barrier_timeout, self._newest.period if self._newest else -1)
                    break
                self._check_chief()
                self._cond.wait(min(left, 0.5))
                self._maybe_status()
        self.phase = "run"
        self.barrier_s += time.monotonic() - t0
        self._apply_newest()

    def _distance_report(self, period: int) -> None:
        """Eq. (3): E_{s~D}[D(pi^i(s), pi^b(s))] on fresh mini-batches from D."""
        k = -(-self.cfg.distance_batches // self.per_reply)  # replies for --distance-batches mini-batches
        states = np.concatenate([self.sampler.next(self._give_up()).obs for _ in range(k)])
        states = states[:self.cfg.distance_batches]
        obs = torch.from_numpy(states.reshape(-1, states.shape[-1])).to(self.device)
        d = self.algo.distance_to_ref(obs)
        ref_period = self.guide.period if self.guide is not None else 0
        self.pub_report.put(DistanceReport(learner=self.i, period=period, t=self.t, ref_period=ref_period,
                                           distance=d, env_steps=self.env_steps, updates=self.algo.updates,
                                           incarnation=self.incarnation).encode())

    def _give_up(self) -> float:
        return time.monotonic() + self.cfg.peer_timeout

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        # The decoded arrays are read-only views of the reply's bytes; torch wants a writable
        # buffer, so one copy per field of the reply (all k mini-batches at once), then the device.
        return torch.from_numpy(a.copy()).to(self.device, non_blocking=True)

    def _batches(self, reply: SampleReply):
        obs = self._tensor(reply.obs)
        act = self._tensor(reply.action)
        if not self.scale.identity:
            act = (act - self._center) / self._half
        rew = self._tensor(reply.reward)
        nxt = self._tensor(reply.next_obs)
        term = self._tensor(reply.terminated)
        for k in range(reply.reward.shape[0]):
            yield Batch(obs[k], act[k], rew[k], nxt[k], term[k])

    def _publish_stats(self) -> None:
        """The means of the update's values since the last call (nothing if no update ran)."""
        if not self._stat_n:
            return
        means = {k: float(v.item()) / self._stat_n[k] for k, v in self._stat_sum.items()}
        self._stat_sum, self._stat_n = {}, {}
        self.pub_stats.put(TrainStats(learner=self.i, t=self.t, updates=self.algo.updates,
                                      updates_per_s=self.updates_per_s, means=means,
                                      incarnation=self.incarnation).encode())

    def evaluate(self) -> None:
        """Section 4.2: the policy as it is now, deterministic, on a separate env copy.

        Runs in the evaluation process (learner/evaluator.py) unless --eval-inline or that process
        is gone; the result is published when it is back.
        """
        job = EvalJob(index=self.eval_index, t=self.t, env_steps=self.cfg.learners * self.t,
                      params=to_numpy_params(self.algo.policy_params()),
                      seed=self.eval_seed + 1000 * self.eval_index)
        if self.evaluator is not None and self.evaluator.alive:
            self.evaluator.submit(job)
        else:
            self._evaluate_inline(job)

    def _evaluate_inline(self, job: EvalJob) -> None:
        policy = copy.deepcopy(self.algo.policy).cpu()  # phi^i as it was at the job's t
        policy.load_state_dict(to_torch_params(job.params))
        returns = run_episodes(self.eval_env, self.acting, policy, self.scale, job.seed, self.cfg.eval_episodes)
        self._publish_eval(EvalDone(job.index, job.t, job.env_steps, returns))

    def _publish_eval(self, done: EvalDone) -> None:
        mean = float(np.mean(done.returns))
        self.pub_eval.put(EvalResult(learner=self.i, index=done.index, t=done.t, env_steps=done.env_steps,
                                     mean_return=mean, returns=done.returns).encode())
        self.last_eval = mean
        self.evals_published += 1
        log.info("evaluation %d at t = %d: mean return %.1f over %d episodes", done.index, done.t, mean,
                 len(done.returns))

    def _collect_evals(self, wait: float = 0.0) -> None:
        if self.evaluator is not None:
            for done in (self.evaluator.drain(wait) if wait else self.evaluator.poll()):
                self._publish_eval(done)
            for job in self.evaluator.orphans():
                self._evaluate_inline(job)

    def _maybe_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_status:
            return
        self._collect_evals()
        t0, u0, s0 = self._rate
        if now - t0 >= 1.0:
            self.updates_per_s = (self.algo.updates - u0) / (now - t0)
            self.steps_per_s = (self.env_steps - s0) / (now - t0)
            self._rate = (now, self.algo.updates, self.env_steps)
        self.pub_status.put(LearnerStatus(
            learner=self.i, t=self.t, env_steps=self.env_steps, episodes=self.episodes,
            updates=self.algo.updates, updates_per_s=self.updates_per_s, steps_per_s=self.steps_per_s,
            transitions_sent=self.transitions_sent, guide_period=self.guide.period if self.guide else -1,
            rejected={**self.rejects.counts, **{f"sample/{k}": n for k, n in self.sampler.rejects.counts.items()}},
            last_reward=self.last_reward, last_eval=self.last_eval, phase=self.phase,
            incarnation=self.incarnation, evals=self.evals_published, update_s=self.update_s).encode())
        self._next_status = now + self.cfg.status_period

    def mean_update_rate(self) -> float:
        if self._first_update_at is None:
            return 0.0
        return self.algo.updates / max(self._last_update_at - self._first_update_at, 1e-9)

    # --- the time-step loop ----------------------------------------------------------------------
    def _store(self, t: int, obs: np.ndarray, env_action: np.ndarray, next_obs: np.ndarray, reward: float,
               terminated: bool, truncated: bool, reset_obs: np.ndarray | None) -> np.ndarray:
        """Publish transition t to the shared D (line 11) and keep the episode's books; the next state."""
        # Both flags travel: the TD target bootstraps through a truncation (eq. 5).
        self.pub_transition.put(Transition(
            learner=self.i, t=t, obs=np.asarray(obs, np.float32), action=np.asarray(env_action, np.float32),
            reward=float(reward), next_obs=np.asarray(next_obs, np.float32), terminated=bool(terminated),
            truncated=bool(truncated)).encode())
        self.transitions_sent += 1
        self.env_steps += 1
        self._ep_return += float(reward)
        self._ep_len += 1
        if terminated or truncated:
            self.episodes += 1
            self.last_reward = self._ep_return
            self.pub_episode.put(EpisodeReward(learner=self.i, t=t, episode=self.episodes, reward=self._ep_return,
                                               length=self._ep_len).encode())
            self._ep_return, self._ep_len = 0.0, 0
            return reset_obs if reset_obs is not None else self.env.reset()[0]
        return next_obs

    def _update(self, t: int) -> None:
        """N updates, each on its own mini-batch from D (lines 16-24; dqn: every f-th, Algorithm 3)."""
        # The IPE term only in IPE, and never for the best learner (eq. 6, 18, 19: 1{i != b}).
        guided = self.cfg.method == "ipe" and self.i != self.best
        if self._first_update_at is None:
            self._first_update_at = time.monotonic()
        for _ in range(updates_at(self.cfg, t, self.n_updates)):
            if not self._queued:
                self._queued.extend(self._batches(self.sampler.next(self._give_up())))
            batch = self._queued.popleft()
            t0 = time.perf_counter()
            out = self.algo.update(batch, self.beta, guided)
            self.update_s += time.perf_counter() - t0
            for k, v in out.items():
                if k in self._stat_sum:
                    self._stat_sum[k].add_(v)
                    self._stat_n[k] += 1
                else:
                    self._stat_sum[k], self._stat_n[k] = v.clone(), 1
        self.algo.end_of_step(t)
        self._last_update_at = time.monotonic()

    def run(self, stop: threading.Event) -> None:
        cfg = self.cfg
        obs = self.envproc.initial if self.envproc is not None else self.env.reset(seed=self.env_seed)[0]
        self._ep_return, self._ep_len = 0.0, 0
        self.eval_index = (cfg.learners * self.t) // cfg.eval_every if cfg.eval_every else 0
        self.phase = "run"
        log.info("%s %d of run %s (%s, %s) on %s: t_stop %d, %d update opportunities per time step",
                 "actor" if self.actor_role else "learner", self.i, cfg.run, cfg.algo, cfg.method, cfg.env,
                 self.t_stop, self.n_updates)
        while self.t < self.t_stop and not stop.is_set() and not self.exit_requested.is_set():
            self.t += 1
            t = self.t
            updating = t >= cfg.t_initial and self.n_updates > 0
            if self.actor_role and t >= cfg.t_initial:
                self._follow_learner(t)
            if self.envproc is not None:
                # Lines 6-10 in the env process while this one runs the time step's updates (envproc.py).
                self.envproc.act(explore=t < cfg.t_initial, version=self.algo.policy_steps, t=t)
                if updating:
                    self._update(t)
                env_action, s_next, r, term, trunc, reset_obs = self.envproc.collect()
                obs = self._store(t, obs, env_action, s_next, r, term, trunc, reset_obs)
            else:
                env_action = choose_action(self.acting, self.algo.policy, obs, t < cfg.t_initial,
                                           self.env.action_space, self.rng, t, self.scale)
                next_obs, reward, terminated, truncated, _ = self.env.step(self.scale.step_action(env_action))
                obs = self._store(t, obs, env_action, next_obs, float(reward), terminated, truncated, None)
                if updating:
                    self._update(t)
            if self.pub_shared is not None and t % cfg.actor_sync == 0:
                self.pub_shared.put(PolicyReply(learner=self.i, t=t, period=t // cfg.period,
                                                params=to_numpy_params(self.algo.policy_params())).encode())
            # Evaluation every R_eval environment steps (section 4.2; environment steps = N t).
            if self.evaluates and (cfg.learners * t) // cfg.eval_every > self.eval_index:
                self.eval_index = (cfg.learners * t) // cfg.eval_every
                self.evaluate()
            # Period end (DESIGN step 3): snapshot phi^i, report, wait for guide k.
            if t % cfg.period == 0:
                k = t // cfg.period
                self._policy_reply = self._snapshot_policy()
                self._publish_stats()
                # eso, drl, single: no interaction with the chief until the end; no period step
                # before the first kM >= T_initial (Algorithm 1, line 13: RunConfig.first_period).
                if cfg.guided and k >= cfg.first_period:
                    self._distance_report(k)
                    if cfg.barrier:
                        self._wait_for_guide(k)
            self._apply_newest()
            self._check_chief()
            self._maybe_status()
        if self.t >= self.t_stop and self.evaluates and (cfg.learners * self.t) % cfg.eval_every:
            self.eval_index += 1
            self.evaluate()  # the curve's last point is at the end of the budget
        self._collect_evals(wait=self.cfg.peer_timeout)  # every evaluation owed is published before "done"
        self.phase = "done"
        self._maybe_status(force=True)

    def wait_exit(self, timeout: float) -> None:
        """After the budget: stay reachable (policy queries) until the chief says exit."""
        deadline = time.monotonic() + timeout
        while not self.exit_requested.wait(0.5):
            self._maybe_status(force=True)
            if time.monotonic() > deadline or self._chief_lost_at is not None:
                break

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()
        if self.envproc is not None:
            self.envproc.close()
        self.env.close()
        self.eval_env.close()
        if self.evaluator is not None:
            self.evaluator.close()
