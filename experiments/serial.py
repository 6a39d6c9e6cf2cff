"""A run in one process, in lock-step: the same learners, the same chief decisions, no transport.

    deploy/local.sh --serial ...      (or: python -m experiments.serial ...; the same flags)

Algorithm 1 (2, 3) as printed: at each time step every learner acts and stores its transition into
one buffer D, then every learner does its N updates on mini-batches drawn from D as it is at that
instant, and at t = kM the chief's step (eq. 2, 3, the best learner) runs on the learners' current
policies. The algorithms, their acting, the buffer, the chief's rules and the run folder's files are
the system's own (learner/, replay/buffer.py, chief/logic.py, chief/methods/, chief/records.py);
what differs from the distributed run is only the timing: no mini-batch is older than its time step,
no report or guide is in flight, and a run is deterministic (the same seed, the same run).

It tells an effect of the algorithm from one of the distributed system. It runs the N learners one
after the other on one core, so it is N times slower than the distributed run on N cores.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import deque

import numpy as np
import torch

from chief.logic import period_distances, select_best, stop_time_step
from chief.methods import METHODS as CHIEF_METHODS
from chief.records import RunRecords
from chief.status import period_line
from learner.acting import Acting
from learner.algorithm import Algorithm, build_acting, build_algorithm
from learner.batches import ToBatches
from learner.device import configure_torch, resolve_device
from learner.envproc import choose_action
from learner.envs import action_scale, env_dims, make_env
from learner.evaluator import run_episodes
from learner.seeds import LearnerSeeds
from proto import RunConfig
from replay.buffer import RingBuffer

log = logging.getLogger("serial")


class SerialRun:
    def __init__(self, cfg: RunConfig, out=print):
        self.cfg, self.out, n = cfg, out, cfg.learners
        configure_torch(cfg.torch_threads)
        device = resolve_device(cfg.device)
        self.envs = [make_env(cfg.env, cfg.algo) for _ in range(n)]
        self.eval_env = make_env(cfg.env, cfg.algo)
        self.scale = action_scale(self.envs[0].action_space)
        dims = env_dims(self.envs[0])
        self.seeds = [LearnerSeeds.of(cfg.seed, i) for i in range(n)]
        self.acting: Acting = build_acting(cfg, dims)
        self.algos: list[Algorithm] = [build_algorithm(cfg, dims, device, s.update_noise) for s in self.seeds]
        self.rngs = [np.random.default_rng(s.acting_noise) for s in self.seeds]
        for env, s in zip(self.envs, self.seeds, strict=True):
            env.action_space.seed(s.actions)
        self.obs = [env.reset(seed=s.env)[0] for env, s in zip(self.envs, self.seeds, strict=True)]
        # The replay server's buffer and sampling stream (replay/server.py).
        self.buffer = RingBuffer(cfg.capacity, seed=cfg.seed + 7919, obs_dim=dims.obs_dim, act_dim=dims.act_dim)
        self.to_batches = ToBatches(device, self.scale)
        self.chief = CHIEF_METHODS[cfg.method]()
        self.drl = cfg.method == "drl"  # learner 0 updates and is evaluated; the others act with its policy
        self.updating = [not self.drl or i == 0 for i in range(n)]
        self.evaluated = sorted(self.chief.evaluators(n))
        # Guide 0 (Algorithm 1, line 1): the common initialisation, no best learner, beta = 1.
        self.beta, self.best = cfg.beta_init, -1
        self.ref = self.algos[0].policy_params()
        for a in self.algos:
            a.set_reference(self.ref)
        self.recent: list[deque[float]] = [deque(maxlen=cfg.recent_episodes) for _ in range(n)]
        self.last_eval: float | None = None
        self.returns = [0.0] * n
        self.env_steps = 0
        self.records = RunRecords(cfg.run_path(), n)

    def _step(self, i: int, t: int) -> None:
        """Learner i's lines 6-11: act, step E^i, store into D."""
        policy = self.algos[0 if self.drl else i].policy
        a = choose_action(self.acting, policy, self.obs[i], t < self.cfg.t_initial, self.envs[i].action_space,
                          self.rngs[i], t, self.scale)
        nxt, r, term, trunc, _ = self.envs[i].step(self.scale.step_action(a))
        self.buffer.add(np.asarray(self.obs[i], np.float32), a, float(r), np.asarray(nxt, np.float32), bool(term))
        self.env_steps += 1
        self.returns[i] += float(r)
        if term or trunc:
            self.recent[i].append(self.returns[i])
            self.returns[i] = 0.0
            nxt = self.envs[i].reset()[0]
        self.obs[i] = nxt

    def _update(self, i: int, t: int) -> None:
        """Learner i's lines 16-24, each update on its own mini-batch from D as it is now."""
        algo = self.algos[i]
        guided = self.cfg.method == "ipe" and i != self.best  # eq. (1): 1{i != b}
        for _ in range(algo.updates_at(t, self.cfg.n_updates)):
            (batch,) = self.to_batches(**self.buffer.sample(1, self.cfg.batch_size))
            algo.update(batch, self.beta, guided)
        algo.end_of_step(t)

    def _period(self, k: int) -> None:
        """The chief's step at t = kM (chief/periods.py), on the learners' policies as they are."""
        cfg = self.cfg
        states = self.buffer.sample(cfg.distance_batches, cfg.batch_size)["obs"]
        obs = torch.from_numpy(states.reshape(-1, states.shape[-1]))
        reports = {i: a.distance_to_ref(obs) for i, a in enumerate(self.algos)}
        d_best, d_change = period_distances(reports, self.best)
        if d_best is not None:
            self.beta = self.chief.next_beta(self.beta, d_best, d_change or 0.0, cfg)
        everyone = set(range(cfg.learners))
        fallback = self.best if self.best in everyone else 0
        b = select_best(dict(enumerate(self.recent)), everyone, cfg.recent_episodes, fallback)
        self.best, self.ref = b, self.algos[b].policy_params()
        self.chief.on_best(k, b, {key: v.numpy() for key, v in self.ref.items()})
        for i, a in enumerate(self.algos):
            a.set_reference(self.ref)
            if cfg.method == "reload" and i != b:  # Re-TD3 (section 4.3): phi^i <- phi^b
                a.load_policy(self.ref, reset_optimizer=cfg.reload_reset_optimizer)
        means = {i: (sum(r) / len(r) if r else None) for i, r in enumerate(self.recent)}
        row = {"period": k, "t": k * cfg.period, "env_steps": self.env_steps, "beta": self.beta, "best": b,
               "d_best": d_best, "d_change": d_change, "reports": reports, "mean_rewards": means}
        self.records.period_row(row)
        self.out(period_line(row, self.last_eval))

    def _evaluate(self, index: int) -> None:
        """Section 4.2: every evaluated learner's policy as it is, deterministic, on a separate env copy."""
        returns = {}
        for i in self.evaluated:
            policy = self.acting.make_policy()
            policy.load_state_dict(self.algos[i].policy_params())
            eps = run_episodes(self.eval_env, self.acting, policy, self.scale, self.seeds[i].evaluation + 1000 * index,
                               self.cfg.eval_episodes)
            returns[i] = float(np.mean(eps))
        self.records.curve_row(index, self.env_steps, returns)
        self.last_eval = max(returns.values())

    def run(self) -> int:
        cfg, n = self.cfg, self.cfg.learners
        t_stop = stop_time_step(0, 0, cfg.env_steps, n)
        index = 0
        t0 = time.monotonic()
        for t in range(1, t_stop + 1):
            for i in range(n):
                self._step(i, t)
            if t >= cfg.t_initial:  # line 13: no update in the random phase
                for i in range(n):
                    if self.updating[i]:
                        self._update(i, t)
            if cfg.eval_every and (n * t) // cfg.eval_every > index:
                index = (n * t) // cfg.eval_every
                self._evaluate(index)
            if self.chief.periods and t % cfg.period == 0 and t // cfg.period >= cfg.first_period:
                self._period(t // cfg.period)
        if cfg.eval_every and (n * t_stop) % cfg.eval_every:
            self._evaluate(index + 1)  # the curve's last point: the end of the budget
        if not self.chief.periods:  # eso, drl, single: the best learner, named once at the end
            self.best = select_best(dict(enumerate(self.recent)), set(range(n)), cfg.recent_episodes, 0)
        secs = time.monotonic() - t0
        self.out(f"done: {self.env_steps} of {cfg.env_steps} env steps in {secs:.1f} s "
                 f"({1e4 * secs / max(self.env_steps, 1):.2f} s per 10k env steps), best eval {self.last_eval}, "
                 f"best learner {self.best} (serial)")
        self.records.close()
        return 0 if self.env_steps >= cfg.env_steps else 1


def main(argv: list[str] | None = None) -> int:
    from proto.runtime import parse, setup_logging

    cfg = parse(RunConfig, __doc__ or "", argv)
    setup_logging("serial")
    cfg.write(cfg.run_path() / "config.json")
    return SerialRun(cfg, out=lambda line: print(line, flush=True)).run()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
