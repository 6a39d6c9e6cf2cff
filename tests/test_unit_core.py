"""learner/core.py's time step with acting overlapped: when D has nothing to sample (one learner whose
restarted replay server lost D), the step's own transition goes into D first and its updates follow,
instead of the update waiting for a mini-batch that only that transition could give; and a step whose
env process ended before it answered is not counted."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

import numpy as np
import pytest
import torch

from experiments.serial import LocalD
from learner.acting import TD3Acting
from learner.core import LearnerCore, Parts
from learner.envproc import ActingSpec, EnvProcess, EnvProcessError
from learner.loop import algorithm1, run_alone
from learner.methods import METHODS
from learner.methods.base import MethodContext
from learner.shared import SharedPolicy
from learner.stops import NoBatchYet
from proto import LearnerConfig, RunConfig


class EnvInLine:
    """What the core uses of an EnvProcess, stepping the core's own env copy when collected."""

    def __init__(self, core_env, scale):
        self.env, self.scale, self.pending = core_env, scale, None

    def reset(self, seed: int) -> np.ndarray:
        return self.env.reset(seed=seed)[0]

    def act(self, explore: bool, version=None, t: int = 0) -> None:
        self.pending = self.env.action_space.sample()

    def collect(self):
        a = np.asarray(self.pending, np.float32)
        next_obs, r, term, trunc, _ = self.env.step(a)
        return a, next_obs, float(r), bool(term), bool(trunc), (self.env.reset()[0] if term or trunc else None)


class Patient:
    """D's mini-batches as the replay server gives them: none while D is empty, NoBatchYet after the
    patience asked for; the size of D at each request recorded."""

    def __init__(self, d: LocalD):
        self.d, self.sizes = d, []

    def next(self, patience=None):
        self.sizes.append(self.d.buffer.size)
        if self.d.buffer.size == 0:
            if patience is None:
                raise AssertionError("waiting for a mini-batch from an empty D with nothing to put in it")
            raise NoBatchYet
        return self.d.next()

    def states(self, batches):
        return self.d.states(batches)


class _Alone:
    """The loop's ports for `steps` time steps (learner/loop.py), with `kept` for a transition cut off."""

    incarnation = ""

    def __init__(self, steps: int, kept):
        self.left, self.kept = steps, kept

    def going_on(self) -> bool:
        self.left -= 1
        return self.left >= 0

    def take_guide(self) -> None:
        pass

    def after_step(self, t: int) -> None:
        pass


def _steps(core, obs, n: int, kept=lambda *a: None):
    """n time steps of Algorithm 1's loop, as the distributed learner drives it; the state after them."""
    return run_alone(algorithm1(core, obs, _Alone(n, kept)), lambda period: None)


def _core(make_envproc):
    """A one-learner core (TD3, D local) acting through `make_envproc(parts)`; (core, D, its batches)."""
    cfg = RunConfig(learners=1, env="InvertedPendulum-v5", hidden=(16, 16), t_initial=1, batch_size=4,
                    eval_every=0, period=1000)
    lcfg = LearnerConfig(**dataclasses.asdict(cfg), id=0)
    parts = Parts.build(lcfg, torch.device("cpu"))
    core_ref: list[LearnerCore] = []
    d = LocalD(lcfg, parts, torch.device("cpu"), clock=lambda: core_ref[0].t)
    batches = Patient(d)
    method = METHODS[cfg.method](MethodContext(0, lcfg, parts.algo, SharedPolicy(), lambda: None))
    core = LearnerCore(lcfg, parts, method, d.store_of(0, lambda i, m: None), batches, None, torch.device("cpu"),
                       make_envproc(parts), snapshot=lambda: None)
    core_ref.append(core)
    return core, d, batches


def test_an_overlapped_step_with_an_empty_d_stores_its_transition_first():
    core, d, batches = _core(lambda parts: EnvInLine(parts.env, parts.scale))
    core.t = 5  # resumed past T_initial, D lost
    obs = core.reset()
    kept: list = []
    _steps(core, obs, 1, kept=lambda *a: kept.append(a))
    # The first request found D empty and gave up; the transition went in; the update then sampled it.
    assert batches.sizes == [0, 1] and d.buffer.size == 1 and core.algo.updates == 1 and kept == []
    _steps(core, obs, 1, kept=lambda *a: kept.append(a))
    assert batches.sizes == [0, 1, 1] and d.buffer.size == 2 and core.algo.updates == 2  # overlapped again


@pytest.mark.parametrize("when", ["before the step", "during the step"])
def test_a_step_whose_env_process_ended_is_not_taken(when):
    """The env process ends (a SIGTERM to the whole process group reaches it too) before it answers time
    step t: t stays at the last step whose transition D holds, so that the checkpoint written on the way
    out, and the budget, count only steps taken, and a successor takes step t again."""
    core, d, _ = _core(lambda parts: EnvProcess(ActingSpec("InvertedPendulum-v5", 1, 2, TD3Acting(4, 1, (16, 16), 0.1)),
                                                parts.algo.policy))
    envproc = core.envproc
    assert envproc is not None
    try:
        obs = core.reset()
        obs = _steps(core, obs, 5)
        assert core.t == 5 and d.buffer.size == 5
        pid = envproc.proc.pid
        if when == "before the step":  # gone before a_t is asked for: the request fails
            os.kill(pid, signal.SIGKILL)
            envproc.proc.join(10)
        else:  # asked for a_t, frozen, killed before it answers: the reply fails
            os.kill(pid, signal.SIGSTOP)
            threading.Timer(0.5, os.kill, (pid, signal.SIGKILL)).start()
        with pytest.raises(EnvProcessError, match="env process ended"):
            _steps(core, obs, 1)
        assert core.t == 5 and d.buffer.size == 5
    finally:
        envproc.close()
