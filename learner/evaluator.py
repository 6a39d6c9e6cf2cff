"""Evaluation (section 4.2) off the learner's critical path: a child process runs the episodes.

An evaluation of Hopper with a good policy is 10 episodes of 1000 steps, ~3 s of env stepping,
while the learner would otherwise stand still (bench/NOTES.md: ~8% of a learner's time late in a
run). The learner hands a copy of phi^i to the child and goes on updating; the result comes back
through a pipe and the learner publishes it. Where no spare core exists this moves the work rather
than saving it, and it never changes the result: the same policy, seeds and episodes as inline.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from learner.child import child_setup, start_child, stop_child
from proto.events import said
from proto.waiting import until

log = logging.getLogger("learner")


def crosses_eval(t: int, learners: int, eval_every: int) -> bool:
    """Time step t is where N t reaches or passes the next multiple of R_eval environment steps (section
    4.2, environment steps = N t): the step that takes a regular evaluation."""
    return (learners * t) // eval_every > (learners * (t - 1)) // eval_every


@dataclass
class EvalJob:
    index: int
    t: int
    env_steps: int
    params: dict[str, np.ndarray]
    seed: int  # first episode's reset seed; episode e uses seed + e


@dataclass
class EvalDone:
    index: int
    t: int
    env_steps: int
    returns: list[float]


def run_episodes(env, acting, policy, scale, seed: int, episodes: int) -> list[float]:
    """The policy as it is, deterministic (`acting.greedy`: no exploration), one reset seed per episode."""
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, total = False, 0.0
        while not done:
            a = scale.to_env(acting.greedy(policy, obs))
            obs, r, term, trunc, _ = env.step(scale.step_action(a))
            total += float(r)
            done = term or trunc
        returns.append(total)
    return returns


def _child(conn, env_id: str, acting, episodes: int) -> None:
    child_setup("ipe-evaluator")
    import torch

    from learner.device import configure_torch
    from learner.envs import action_scale, make_env

    configure_torch(1)
    env = make_env(env_id, acting.algo)
    scale = action_scale(env.action_space)
    policy = acting.make_policy()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        policy.load_state_dict({k: torch.from_numpy(v) for k, v in job.params.items()})
        returns = run_episodes(env, acting, policy, scale, job.seed, episodes)
        conn.send(EvalDone(job.index, job.t, job.env_steps, returns))


class Evaluator:
    """One evaluation process per learner; jobs run in the order given, results come back in order.

    The jobs not yet answered are kept: if the process dies they are handed back (`orphans`) so
    the learner evaluates them inline and no promised evaluation is lost.
    """

    def __init__(self, env_id: str, acting, episodes: int, start_method: str = "spawn"):
        # "fork" only from a learner with no thread yet (learner/child.py)
        self.proc, self.conn = start_child(_child, (env_id, acting, episodes), "evaluator", start_method)
        self.owed: collections.deque[EvalJob] = collections.deque()
        self.dead = False

    @property
    def alive(self) -> bool:
        self._check()
        return not self.dead

    def _check(self) -> None:
        if not self.dead and not self.proc.is_alive():
            self._died()

    def submit(self, job: EvalJob) -> None:
        self.owed.append(job)
        try:
            self.conn.send(job)
        except (OSError, ValueError):
            self._died()

    def _died(self) -> None:
        if not self.dead:
            said(log, "evals_inline", "the evaluation process ended (exit code {exit}); {owed} evaluations go inline",
                 level=30, exit=self.proc.exitcode, owed=len(self.owed))
        self.dead = True

    def poll(self) -> list[EvalDone]:
        done = []
        try:
            while self.owed and self.conn.poll():
                done.append(self.conn.recv())
                self.owed.popleft()
        except (EOFError, OSError):
            self._died()
        self._check()  # notices a process that ended without a word
        return done

    def orphans(self) -> list[EvalJob]:
        """Jobs a dead evaluation process will never answer (empty while it lives)."""
        if not self.dead:
            return []
        jobs = list(self.owed)
        self.owed.clear()
        return jobs

    def drain(self, timeout: float) -> list[EvalDone]:
        """Every result still owed, waiting at most `timeout` s (the end of a run)."""
        done: list[EvalDone] = []

        def all_back() -> bool:
            done.extend(self.poll())
            return not self.owed or self.dead

        until(all_back, timeout, every=0.5, pause=self.conn.poll)
        if self.owed and not self.dead:
            log.warning("%d evaluations did not finish within %.0f s", len(self.owed), timeout)
        return done

    def close(self) -> None:
        stop_child(self.proc, self.conn)


class Evaluations:
    """Section 4.2 for one learner: every R_eval environment steps (N t), the policy as it is at that
    instant, deterministic, `eval_episodes` episodes on a separate env copy; results published in
    order. They run in the evaluation process unless --eval-inline or that process is gone; an
    evaluation owed by a dead process runs inline, so none is lost."""

    def __init__(self, cfg, acting, policy_params, eval_env, scale, seed: int, publisher,
                 process: Evaluator | None):
        """`process`: the learner's evaluation process (learner/agent.py, fork_children), or None for
        --eval-inline."""
        self.cfg = cfg
        self.acting = acting
        self.policy_params = policy_params  # () -> phi^i now, a CPU copy of its state dict
        self.env = eval_env
        self.scale = scale
        self.seed = seed
        self.publisher = publisher  # learner/<i>/eval
        self.index = 0
        self.published = 0
        self.published_index = 0  # the newest index published, by this process or a predecessor it resumed
        self.begins_after = 0  # this process publishes the indices after this one, in order (`resume`)
        self.last: float | None = None  # the last published mean return
        self._jobs: dict[int, EvalJob] = {}  # evaluations in flight: their phi travels with the result
        # The results sent that the chief has not acknowledged (EvalAck: it holds them for good), by index:
        # published again when the chief comes back, whatever it missed while it was gone or lost in a crash.
        self.unacked: dict[int, bytes] = {}
        self.process = process
        self._restored: tuple[list[EvalJob], list[tuple[int, bytes]]] = ([], [])  # load_state_dict's, until resume()

    def publish(self, done: EvalDone) -> None:
        from proto import EvalResult

        mean = float(np.mean(done.returns))
        job = self._jobs.pop(done.index, None)
        payload = EvalResult(learner=self.cfg.id, index=done.index, t=done.t, env_steps=done.env_steps,
                             mean_return=mean, returns=done.returns, params=job.params if job else {},
                             seed=job.seed if job else 0).encode()
        self.publisher.put(payload)
        self.unacked[done.index] = payload
        self.last = mean
        self.published += 1
        self.published_index = max(self.published_index, done.index)
        log.info("evaluation %d at t = %d: mean return %.1f over %d episodes", done.index, done.t, mean,
                 len(done.returns))

    def publish_again(self) -> None:
        """The chief is back after it was gone: every result it has not acknowledged, again."""
        for _, payload in sorted(self.unacked.items()):  # in index order, as the chief's rows go
            self.publisher.put(payload)
        if self.unacked:
            log.info("the chief is back: sent %d evaluation results again", len(self.unacked))

    def on_ack(self, ack) -> None:
        """The chief's EvalAck (on Zenoh's thread): that result is safe."""
        self.unacked.pop(ack.index, None)

    def state_dict(self) -> dict:
        """What a checkpoint keeps: the counters, the evaluations in flight (their phi and seeds: a
        stop between an evaluation and its result must not lose it) and the last results published
        (the chief may have stopped before it wrote their row)."""
        return {"index": self.index, "last": self.last, "in_flight": [dataclasses.asdict(j) for j in
                                                                        self._jobs.values()],
                "unacked": list(self.unacked.items()), "published_index": self.published_index}

    def load_state_dict(self, state: dict) -> None:

        self.index, self.last = state["index"], state["last"]
        self._restored = ([EvalJob(**j) for j in state["in_flight"]], [(int(k), v) for k, v in state["unacked"]])
        self.published_index = state["published_index"]

    def resume(self) -> None:
        """A restored learner, once its chief is there: the results its checkpoint had not seen
        acknowledged, again, and the evaluations that were in flight at the checkpoint, of the same phi and
        seeds (the chief ignores indices it has)."""
        jobs, unacked = self._restored
        self._restored = ([], [])
        self.begins_after = min([j.index for j in jobs], default=self.index + 1) - 1
        for index, payload in sorted(unacked):
            self.publisher.put(payload)
            self.unacked[index] = payload
        for job in jobs:
            said(log, "eval_in_flight", "evaluation {index} of t = {t} was in flight at the checkpoint: evaluating it "
                 "again", index=job.index, t=job.t)
            self._submit(job)

    def due(self, t: int) -> bool:  # crosses_eval(t), with this process's own count of evaluations
        """Time step t crosses the next multiple of R_eval environment steps (environment steps = N t)."""
        return (self.cfg.learners * t) // self.cfg.eval_every > self.index

    def evaluate(self, t: int, index: int) -> None:
        """Evaluation `index`: phi^i as it is now, frozen in the job."""
        self.index = index
        job = EvalJob(index=index, t=t, env_steps=self.cfg.learners * t, seed=self.seed + 1000 * index,
                      params={k: v.numpy() for k, v in self.policy_params().items()})
        self._submit(job)

    def _submit(self, job: EvalJob) -> None:
        self._jobs[job.index] = job
        if self.process is not None and self.process.alive:
            self.process.submit(job)
        else:
            self.collect()  # what a dead process still owed goes out first: results in index order
            self._inline(job)

    def _inline(self, job: EvalJob) -> None:
        import torch

        policy = self.acting.make_policy()
        policy.load_state_dict({k: torch.from_numpy(v) for k, v in job.params.items()})
        returns = run_episodes(self.env, self.acting, policy, self.scale, job.seed, self.cfg.eval_episodes)
        self.publish(EvalDone(job.index, job.t, job.env_steps, returns))

    def collect(self, wait: float = 0.0) -> None:
        """Publish the results that are back (waiting up to `wait` s for all owed); run orphans inline."""
        if self.process is None:
            return
        for done in (self.process.drain(wait) if wait else self.process.poll()):
            self.publish(done)
        for job in self.process.orphans():
            self._inline(job)

    def close(self) -> None:
        if self.process is not None:
            self.process.close()
