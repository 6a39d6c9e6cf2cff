"""Algorithm 1 (2 for SAC, 3 for DQN) for one learner i, with no transport in it.

The core holds the parts of a time step (act, store into D, N updates on mini-batches from D), the
period end (phi^i's snapshot and the distance report of eq. 3), a guide's application, and the
evaluation schedule with its final evaluation at the end of the budget; learner/loop.py calls them
in Algorithm 1's order. What it reaches beyond itself it is given, as small ports: D as this learner
adds to it and samples it (`Store`, `Batches`), the evaluations (learner/evaluator.py) and a hook for
phi's snapshot. Two runners drive that loop: the learner process over Zenoh (learner/agent.py) and
the lock-step serial run (experiments/serial.py).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from learner.algorithm import build_acting, build_algorithm
from learner.envproc import EnvProcessError, choose_action
from learner.envs import action_scale, env_dims, make_env
from learner.evaluator import Evaluations, crosses_eval
from learner.nets import numpy_params, torch_params
from learner.seeds import LearnerSeeds
from learner.steps import Account
from learner.stops import NoBatchYet
from proto import Budget, DistanceReport, EpisodeReward, Guide, LearnerStatus, PolicyReply, TrainStats
from proto.events import said

if TYPE_CHECKING:
    from collections.abc import Callable

    from learner.acting import Acting
    from learner.algorithm import Algorithm
    from learner.envproc import EnvProcess
    from learner.envs import ActionScale, DiscreteActions, EnvDims
    from learner.evaluator import Evaluator
    from learner.methods import LearnerMethod
    from learner.nets import Batch
    from proto import LearnerConfig

log = logging.getLogger("learner")
FIRST_BATCH_PATIENCE_S = 0.5
"""With acting overlapped, how long a time step's first update waits for a mini-batch before its own
transition goes into D first (act_overlapped)."""


class Store(Protocol):
    """D as this learner adds to it (line 11), with the episode's books."""

    def store(self, t: int, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, reward: float,
              terminated: bool, truncated: bool) -> bool:
        """Transition t into D; True when the episode ended."""
        ...

    @property
    def env_steps(self) -> int:
        """The transitions this process stored."""
        ...

    @property
    def books(self) -> EpisodeBooks: ...

    def flush(self) -> None:
        """What `store` has gathered and not sent yet, into D now (the learner is about to wait)."""
        ...


class Batches(Protocol):
    """Mini-batches from D (lines 17-18) and states for the distance report (eq. 3)."""

    def next(self, patience: float | None = None) -> Batch:
        """The next mini-batch; `patience`: NoBatchYet (learner/stops.py) if none comes that soon."""
        ...

    def states(self, batches: int) -> np.ndarray: ...


class EpisodeBooks:
    """The episode's return and length as its rewards come (line 11), and the episodic rewards the chief's
    E_r rule takes (section 3)."""

    def __init__(self, i: int):
        self.i = i
        self.episodes = 0
        self.last_reward: float | None = None
        self._return, self._length = 0.0, 0

    def add(self, t: int, reward: float, ended: bool) -> EpisodeReward | None:
        """Time step t's reward; the episode's message when it ended with it."""
        self._return += float(reward)
        self._length += 1
        if not ended:
            return None
        self.episodes += 1
        self.last_reward = self._return
        msg = EpisodeReward(learner=self.i, t=t, episode=self.episodes, reward=self._return, length=self._length)
        self._return, self._length = 0.0, 0
        return msg


@dataclasses.dataclass
class Parts:
    """What learner i is built of from the run's config alone, with the seeds of learner/seeds.py."""

    env: Any
    eval_env: Any
    scale: ActionScale | DiscreteActions
    dims: EnvDims
    seeds: LearnerSeeds
    acting: Acting
    algo: Algorithm
    rng: np.random.Generator  # the acting stream (here or in the env process: the same seed)

    @classmethod
    def build(cls, cfg: LearnerConfig, device: torch.device) -> Parts:
        env, eval_env = make_env(cfg.env, cfg.algo), make_env(cfg.env, cfg.algo)
        dims, seeds = env_dims(env), LearnerSeeds.of(cfg.seed, cfg.id)
        env.action_space.seed(seeds.actions)
        acting = build_acting(cfg, dims)
        return cls(env, eval_env, action_scale(env.action_space), dims, seeds, acting,
                   build_algorithm(cfg, dims, device, seeds.update_noise), np.random.default_rng(seeds.acting_noise))

    def evaluations(self, cfg: LearnerConfig, evaluates: bool, publisher,
                    process: Evaluator | None) -> Evaluations | None:
        """Section 4.2's evaluations of this learner, if it has any; results go to `publisher.put`."""
        if not (cfg.eval_every and evaluates):
            return None
        return Evaluations(cfg, self.acting, self.algo.policy_params, self.eval_env, self.scale,
                           self.seeds.evaluation, publisher, process)

    def close(self) -> None:
        self.env.close()
        self.eval_env.close()


class UpdateStats:
    """Sums of what the updates return (0-d tensors, so no device sync per update) and their wall time."""

    def __init__(self) -> None:
        self._sum: dict[str, torch.Tensor] = {}
        self._n: dict[str, int] = {}
        self.update_s = 0.0
        self.first_at: float | None = None
        self.last_at = 0.0

    def add(self, out: dict[str, torch.Tensor]) -> None:
        for k, v in out.items():
            if k in self._sum:
                self._sum[k].add_(v)
                self._n[k] += 1
            else:
                self._sum[k], self._n[k] = v.clone(), 1

    def means(self) -> dict[str, float]:
        """The means since the last call (empty if no update ran)."""
        out = {k: float(v.item()) / self._n[k] for k, v in self._sum.items()}
        self._sum, self._n = {}, {}
        return out

    def rate(self, updates: int) -> float:
        """Updates per second from the first update to the last."""
        if self.first_at is None:
            return 0.0
        return updates / max(self.last_at - self.first_at, 1e-9)


class LearnerCore:
    def __init__(self, cfg: LearnerConfig, parts: Parts, method: LearnerMethod, d: Store, batches: Batches,
                 evals: Evaluations | None, device: torch.device, envproc: EnvProcess | None = None,
                 snapshot: Callable[[], None] | None = None):
        """`snapshot()`: phi^i as it is now becomes what a policy query answers (each period end)."""
        self.cfg, self.i, self.parts = cfg, cfg.id, parts
        self.algo, self.acting, self.env, self.scale = parts.algo, parts.acting, parts.env, parts.scale
        self.rng = parts.rng
        self.method, self.d, self.batches, self.evals = method, d, batches, evals
        self.device, self.envproc = device, envproc
        self.snapshot = snapshot or (lambda: None)
        self.n_updates = cfg.n_updates if method.updates() else 0
        self.t = 0
        self.beta, self.best, self.t_stop = cfg.beta_init, -1, cfg.time_steps
        self.budget_seq = 0
        self.guide: Guide | None = None  # the guide applied last
        self.stats = UpdateStats()

    def reset(self) -> np.ndarray:
        """E^i's first state; a restored learner starts a new episode, not the first one again."""
        seed = self.parts.seeds.env + self.t
        return self.envproc.reset(seed) if self.envproc is not None else self.env.reset(seed=seed)[0]

    # --- one time step (lines 4-24; learner/loop.py runs them in order) ---------------------------
    def begin(self) -> int:
        """t <- t + 1, and the method's word before a_t is chosen (after T_initial)."""
        self.t += 1
        if self.t >= self.cfg.t_initial:
            self.method.before_act(self.t)
        return self.t

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Lines 6-11 here: a_t, the env copy's step, the transition into D; the next state."""
        t = self.t
        action = choose_action(self.acting, self.algo.policy, obs, t < self.cfg.t_initial, self.env.action_space,
                               self.rng, t, self.scale)
        next_obs, reward, terminated, truncated, _ = self.env.step(self.scale.step_action(action))
        return self._stored(obs, action, next_obs, float(reward), terminated, truncated, None)

    def act_overlapped(self, obs: np.ndarray, kept: Callable[..., None]) -> np.ndarray:
        """Lines 6-11 in the env process while the updates run here (learner/envproc.py); the next state.
        `kept(t, transition)`: where the transition goes if the updates are cut short by a stop.

        Where the env process ends before it replies (a SIGTERM to the whole process group, as Slurm's
        scancel and requeue send, reaches it too), time step t was not taken: t goes back to t - 1, so
        that the checkpoint written on the way out counts only the steps whose transition exists, and a
        successor takes step t again (the budget and D's count stay exact)."""
        assert self.envproc is not None
        try:
            return self._act_overlapped(obs, kept, self.envproc)
        except EnvProcessError:
            self.t -= 1
            raise

    def _act_overlapped(self, obs: np.ndarray, kept: Callable[..., None], envproc: EnvProcess) -> np.ndarray:
        t = self.t
        envproc.act(explore=t < self.cfg.t_initial, version=self.algo.policy_steps, t=t)
        try:
            self.update(patience=FIRST_BATCH_PATIENCE_S)
        except NoBatchYet:
            # D has nothing to sample yet (with one learner, a restart that lost D): this time step's
            # transition goes in first, then its updates, in Algorithm 1's order; none was done yet.
            action, next_obs, reward, terminated, truncated, reset_obs = envproc.collect()
            obs = self._stored(obs, action, next_obs, reward, terminated, truncated, reset_obs)
            self.update()
            return obs
        except BaseException:
            kept(t, obs, *envproc.collect()[:5])
            raise
        action, next_obs, reward, terminated, truncated, reset_obs = envproc.collect()
        return self._stored(obs, action, next_obs, reward, terminated, truncated, reset_obs)

    def _stored(self, obs, action, next_obs, reward, terminated, truncated, reset_obs) -> np.ndarray:
        if not self.d.store(self.t, obs, action, next_obs, reward, terminated, truncated):
            return next_obs
        return reset_obs if reset_obs is not None else self.env.reset()[0]

    def update(self, patience: float | None = None) -> None:
        """The time step's updates, each on its own mini-batch from D (lines 16-24). `patience`: the
        first mini-batch's, as Batches.next takes it (NoBatchYet before any update is done)."""
        t = self.t
        if t < self.cfg.t_initial or self.n_updates == 0:  # line 13: none in the random phase
            return
        guided = self.method.guided(self.best)
        if self.stats.first_at is None:
            self.stats.first_at = time.monotonic()
        for k in range(self.algo.updates_at(t, self.n_updates)):
            batch = self.batches.next(patience if k == 0 else None)
            t0 = time.perf_counter()
            out = self.algo.update(batch, self.beta, guided)
            self.stats.update_s += time.perf_counter() - t0
            self.stats.add(out)
        self.algo.end_of_step(t)
        self.stats.last_at = time.monotonic()

    def finish(self) -> None:
        """After time step t's transition and updates: the method's word, and the evaluation every
        R_eval environment steps (section 4.2; environment steps = N t)."""
        self.method.after_step(self.t)
        if self.evals is not None and self.evals.due(self.t):
            self.evals.evaluate(self.t, (self.cfg.learners * self.t) // self.cfg.eval_every)

    # --- the period end (lines 25-29) ------------------------------------------------------------
    def period_end(self, k: int, incarnation: str = "") -> DistanceReport | None:
        """t = kM: phi^i's snapshot (what the chief fetches if i is b); for the methods that exchange
        periods, from the first kM >= T_initial on (line 13: no period step in the random phase), the
        distance report of eq. (3) against the reference held during the period."""
        self.d.flush()  # before the barrier: no transition waits there unsent
        self.snapshot()
        if not (self.method.exchanges_periods and k >= self.cfg.first_period):
            return None
        states = self.batches.states(self.cfg.distance_batches)
        obs = torch.from_numpy(states.reshape(-1, states.shape[-1])).to(self.device)
        return DistanceReport(learner=self.i, period=k, t=self.t,
                              ref_period=self.guide.period if self.guide is not None else 0,
                              distance=self.algo.distance_to_ref(obs), env_steps=self.d.env_steps,
                              updates=self.algo.updates, incarnation=incarnation)

    def take(self, g: Guide) -> None:
        """Guide k applied: the reference pi^b, beta, b, and the method's word on it. Each guide comes once:
        the inbox takes only a later period (a guide heard again, from a query or a restored chief, is
        not handed over), so Re-TD3 copies phi^b once a guide."""
        self.guide = g
        if g.t > self.t:
            # The run went on without this learner (its link lapsed past the lease, or it missed the
            # barrier's timeout): it takes the run's clock from the guide and goes on from there.
            said(log, "behind", "behind the run: guide {period} is for t = {guide_t}, this learner is at t = {t}; "
                 "going on from there", level=30, period=g.period, guide_t=g.t, t=self.t)
            self.t = g.t
        self.algo.set_reference(torch_params(g.params))
        self.beta, self.best = g.beta, g.best
        self.method.on_guide(g)

    def take_budget(self, b: Budget) -> None:
        """The time step to stop at (the chief spreads what is left of the budget over who runs)."""
        self.t_stop, self.budget_seq = b.t_stop, b.seq

    def join(self, g: Guide) -> None:
        """A learner that joins a running run: the run's clock and phi^b as its policy."""
        self.t = g.t
        self.algo.load_policy(torch_params(g.params), reset_optimizer=False)

    # --- the end of its share of the budget -------------------------------------------------------
    def end_of_share(self, wait: float) -> None:
        """At t_stop: the curve's last point at the end of the budget, and every evaluation owed published
        (waiting at most `wait` s)."""
        cfg = self.cfg
        self.d.flush()  # before "done": the chief's count of what D owes includes every step
        if self.evals is None:
            return
        # The last point at the budget's end, unless time step t took one already (t_stop can be a step
        # where N t crosses a multiple of R_eval without being one).
        if self.t >= self.t_stop and not crosses_eval(self.t, cfg.learners, cfg.eval_every):
            self.evals.evaluate(self.t, self.evals.index + 1)
        self.evals.collect(wait=wait)

    def policy_reply(self) -> PolicyReply:
        """phi^i as it is now, as a policy query is answered."""
        return PolicyReply(learner=self.i, t=self.t, period=self.t // self.cfg.period, params=numpy_params(self.algo))

    # --- what it tells the chief ------------------------------------------------------------------
    def status(self, phase: str, incarnation: str, **more) -> LearnerStatus:
        """Its status message; `more`: the runner's own fields (rates, rejects, a resumed process's)."""
        evals = self.evals
        return LearnerStatus(learner=self.i, t=self.t, env_steps=self.d.env_steps, episodes=self.d.books.episodes,
                             updates=self.algo.updates, last_reward=self.d.books.last_reward,
                             guide_period=self.guide.period if self.guide is not None else -1,
                             last_eval=evals.last if evals else None, evals=evals.published if evals else 0,
                             update_s=self.stats.update_s, phase=phase, incarnation=incarnation,
                             **{"updates_per_s": 0.0, "steps_per_s": 0.0, "transitions_sent": self.d.env_steps, **more})

    def account(self, done: bool, transitions_sent: int, resumed: tuple[int, str, int] = (-1, "", -1),
                held: tuple[str, int] = ("", -1)) -> Account:
        """What its Steps say now (learner/steps.py); `resumed` (its checkpoint's t, writer and the t the
        writer began at), `held`: a resumed process's."""
        evals = self.evals
        return Account(self.t, self.d.env_steps, transitions_sent, evals.published_index if evals else 0,
                       evals.begins_after if evals else 0, done, *resumed, *held, self.budget_seq)

    def train_stats(self, incarnation: str, updates_per_s: float = 0.0) -> TrainStats | None:
        """The means of the update's values since the last call (None if no update ran)."""
        means = self.stats.means()
        if not means:
            return None
        return TrainStats(learner=self.i, t=self.t, updates=self.algo.updates, updates_per_s=updates_per_s,
                          means=means, incarnation=incarnation)

    # --- what a checkpoint keeps of it ------------------------------------------------------------
    def state_dict(self) -> dict:
        """The algorithm, t, the acting streams and the update time (the guide and the other parts are
        their own: learner/checkpoint.py composes them)."""
        return {"algorithm": self.algo.state_dict(), "t": self.t, "acting_rng": self.rng.bit_generator.state,
                "action_space_rng": self.env.action_space.np_random.bit_generator.state,
                "update_s": self.stats.update_s}

    def load_state_dict(self, state: dict) -> None:
        self.algo.load_state_dict(state["algorithm"])
        self.t = state["t"]
        self.rng.bit_generator.state = state["acting_rng"]
        self.env.action_space.np_random.bit_generator.state = state["action_space_rng"]
        self.stats.update_s = state["update_s"]
