"""A run in one process, in lock-step (deploy/local.sh --serial ...): the learner and chief cores
with no transport. Algorithm 1 as printed: at each time step every learner acts into one D, then
every learner updates on D as it is then, and at t = kM the chief's period step runs on that
instant's reports and snapshots. Unlike the distributed run, no mini-batch is older than its time
step, no message is in flight and a period's distance reports share one draw of states (eq. 3).
A run is deterministic; its N learners share one core. D is the replay server's store (replay/store.py):
the lock-step run inserts by the server's own code."""

from __future__ import annotations

import dataclasses
import logging
import sys
from collections.abc import Callable

import numpy as np
import torch

from chief.core import ChiefCore, Everyone
from chief.status import done_line, period_line
from learner.batches import ToBatches
from learner.core import EpisodeBooks, LearnerCore, Parts
from learner.device import configure_torch, resolve_device
from learner.loop import ACTED, BEGUN, FINISHED, UPDATED, Period, algorithm1
from learner.methods import METHODS
from learner.methods.base import MethodContext
from learner.nets import Batch
from learner.shared import SharedPolicy
from learner.steps import StepsSender
from proto import (
    EpisodeReward,
    EvalAck,
    EvalResult,
    LearnerConfig,
    PolicyReply,
    RejectCounter,
    RunConfig,
    Steps,
    StepsAck,
)
from proto.rows import row_of
from proto.transport import Handover
from replay.store import Store


class LocalD:
    """D in the same process as its learners (the lock-step run): the replay server's own store
    (replay/store.py, in memory), so that a step goes into D by the server's insert path; mini-batches
    drawn from it as it is, and one draw of its states per instant `clock()`, so that every learner's
    distance report of a period (eq. 3) is measured on the same states."""

    def __init__(self, cfg: LearnerConfig, parts: Parts, device: torch.device, clock: Callable[[], int]):
        self.store = Store(cfg, RejectCounter(logging.getLogger("serial")), disk=False)
        self.buffer = self.store.buffer
        self.to_batches, self.batch_size, self.clock = ToBatches(device, parts.scale), cfg.batch_size, clock
        self._states: tuple[int, np.ndarray] | None = None

    def next(self, patience: float | None = None) -> Batch:
        return next(self.to_batches(**self.buffer.sample(1, self.batch_size)))

    def states(self, batches: int) -> np.ndarray:
        if self._states is None or self._states[0] != self.clock():
            self._states = (self.clock(), self.buffer.sample(batches, self.batch_size)["obs"])
        return self._states[1]

    def store_of(self, i: int, episode: Callable[[int, EpisodeReward], None]) -> LocalStore:
        return LocalStore(self.store, EpisodeBooks(i), episode)


@dataclasses.dataclass
class LocalStore:
    """Learner i's inserts into a LocalD; `episode(i, msg)` takes each episodic reward."""

    d: Store
    books: EpisodeBooks
    episode: Callable[[int, EpisodeReward], None]
    env_steps: int = 0

    def store(self, t: int, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, reward: float,
              terminated: bool, truncated: bool) -> bool:
        row = row_of(obs, action, float(reward), next_obs, bool(terminated))
        self.d.insert([(self.books.i, "serial", t, row[None], "")])  # what a group of one step brings the server
        self.env_steps += 1
        ended = self.books.add(t, reward, terminated or truncated)
        if ended is not None:
            self.episode(self.books.i, ended)
        return ended is not None

    def flush(self) -> None:
        """Each insert is in D at once."""


class _InProcess:
    """The loop's ports in one process: the guide is applied as the chief sends it (SerialRun._take), no
    checkpoint is written, and the step accounts go once every learner has finished the time step
    (SerialRun._tell_chief)."""

    incarnation = "serial"

    def going_on(self) -> bool:
        return True

    def kept(self, *transition) -> None:
        raise AssertionError("no env process and no stop in a lock-step run")

    def take_guide(self) -> None:
        pass

    def after_step(self, t: int) -> None:
        pass


class SerialRun:
    def __init__(self, cfg: RunConfig, out=print):
        self.cfg, self.out = cfg, out
        configure_torch(cfg.torch_threads)
        device = resolve_device(cfg.device)
        self.snapshots: dict[int, PolicyReply] = {}  # what a policy query of learner i answers
        self.chief = chief = ChiefCore(cfg, Everyone(cfg.learners), lambda i, k: self.snapshots.get(i),
                                       self._take, self._take_budget)
        configs = [LearnerConfig(**dataclasses.asdict(cfg), id=i) for i in range(cfg.learners)]
        parts = [Parts.build(c, device) for c in configs]
        self.d = LocalD(configs[0], parts[0], device, clock=lambda: self.cores[0].t)
        shared = SharedPolicy()  # the drl method's channel (learner/shared.py)
        self.cores: list[LearnerCore] = []
        for i, (lcfg, p) in enumerate(zip(configs, parts, strict=True)):
            snap = lambda i=i: self.snapshots.__setitem__(i, self.cores[i].policy_reply())  # noqa: E731
            method = METHODS[cfg.method](MethodContext(i, lcfg, p.algo, shared, snap))
            evals = p.evaluations(lcfg, method.evaluates(), Handover(EvalResult, self._eval, i), None)
            self.cores.append(LearnerCore(lcfg, p, method, self.d.store_of(i, chief.learners.episode), self.d,
                                          evals, device, snapshot=snap))
            snap()
        self.obs = [c.reset() for c in self.cores]
        self.accounts = [StepsSender(Handover(Steps, self._steps, i).put, i, "serial", 0.0)
                         for i in range(cfg.learners)]

    def _take(self, guide) -> None:
        for c in self.cores:
            c.take(guide)

    def _take_budget(self, budget) -> None:
        for c in self.cores:
            c.take_budget(budget)

    def _tell_chief(self, phase: str) -> None:
        """Each learner's status and step account, as the distributed learners send theirs (the chief
        counts steps by the accounts: learner/steps.py, its sender, acknowledged at once here)."""
        for i, c in enumerate(self.cores):
            self.chief.learners.status(i, c.status(phase, "serial"))
            self.accounts[i].note(c.account(phase == "done", c.d.env_steps))
            self.accounts[i].maybe()

    def _eval(self, i: int, msg: EvalResult) -> None:
        self.chief.curve.add(i, msg)
        evals = self.cores[i].evals
        if evals is not None:  # held for good here at once: nothing to keep for a chief's return
            evals.on_ack(EvalAck(learner=i, index=msg.index))

    def _steps(self, i: int, msg: Steps) -> None:
        self.chief.learners.steps(i, msg)
        self.accounts[i].on_ack(StepsAck(learner=i, incarnation=msg.incarnation, seq=msg.seq))

    def run(self) -> int:
        """The N learners' loops (learner/loop.py) in lock-step: each part of a time step done by every
        learner before any goes on; at t = kM every report in before the chief's period step."""
        chief, cores, lead = self.chief, self.cores, self.cores[0]
        chief.start()  # guide 0: phi^init and t_stop, taken by every core
        loops = [algorithm1(c, o, _InProcess()) for c, o in zip(cores, self.obs, strict=True)]
        while lead.t < lead.t_stop:
            for part in (BEGUN, ACTED, UPDATED, FINISHED):
                for loop in loops:
                    assert next(loop) == part
            self._tell_chief("run")
            if lead.t % self.cfg.period == 0:
                for i, (c, loop) in enumerate(zip(cores, loops, strict=True)):
                    period = next(loop)
                    assert isinstance(period, Period)
                    if (stats := c.train_stats("serial")) is not None:
                        self.chief.train_stats(i, stats)
                    if period.report is not None:
                        self.chief.report(i, period.report)
            for row in chief.period_steps():
                self.out(period_line(row, chief.curve.best_eval()))
            chief.curve.write()
        for c in cores:
            c.end_of_share(wait=0.0)
        self._tell_chief("done")
        code, reason = chief.conclude()
        finished = sorted(i for i, v in chief.learners.view.items() if v.done)
        chief.records.end({"exit": code, "reason": reason, "env_steps": chief.learners.env_steps(),
                           "env_steps_budget": self.cfg.env_steps, "learners": self.cfg.learners,
                           "learners_finished": finished, "degraded": len(finished) < self.cfg.learners,
                           "serial": True})
        self.out(done_line(chief) + " (serial)")
        chief.close()
        return code


def main(argv: list[str] | None = None) -> int:
    """`python -m experiments.serial RUN FLAGS` (what deploy/local.sh --serial becomes): the run, its lines
    on the terminal and in chief.out, as a distributed run's chief writes them."""
    from proto.runtime import parse, setup_logging

    cfg = parse(RunConfig, __doc__ or "", argv)
    setup_logging("serial")
    cfg.run_path().mkdir(parents=True, exist_ok=True)
    cfg.write(cfg.run_path() / "config.json")
    with open(cfg.run_path() / "chief.out", "w") as out:
        def say(line: str) -> None:
            print(line, flush=True)
            out.write(line + "\n")
            out.flush()

        return SerialRun(cfg, out=say).run()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
