"""Algorithm 1 of the paper (appendix A) for one learner i, top to bottom: the one loop both runners
drive. The distributed learner (learner/agent.py) runs one over Zenoh; the lock-step run
(experiments/serial.py) runs N in one process, interleaved at the points where this loop yields.

Each time step t: t <- t + 1 and the method's word before a_t (line 4); a_t from pi^i with exploration
noise, the env copy's step and (s, a, r, s', d) into the shared D (lines 6-11); the updates, each on
its own mini-batch from D, with the IPE term towards pi^b (lines 16-24: TD3 eq. 5-6, SAC eq. 18-19);
the method's word after the step and the evaluation every R_eval environment steps (section 4.2). At
t = kM (lines 25-29): phi^i's snapshot and the distance report of eq. (3) go to the chief, which picks
b and beta and sends guide k (the runner brings it back: the distributed learner waits at the
barrier). Then the newest guide (pi^b, beta, b) and budget (t_stop) are applied, and the runner's
business after a time step is done (a checkpoint when due, the step account).

Where the env copy runs in a process of its own (learner/envproc.py), lines 6-11 run there while the
updates of the same time step run here; transition t then reaches D after those updates, not before
them (learner/envproc.py says what that changes: one transition of the learner's own, later).

The yields: BEGUN, ACTED, UPDATED, FINISHED within each time step. A lock-step runner brings every
learner to each before any goes on, so that D holds all N transitions of step t before any update of
step t samples it, as N learners in parallel would have it. Period(k, report) at t = kM.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import NamedTuple, Protocol

import numpy as np

from learner.core import LearnerCore
from proto import DistanceReport

BEGUN, ACTED, UPDATED, FINISHED = "begun", "acted", "updated", "finished"


class Period(NamedTuple):
    """t = kM: the report of eq. (3) (None where the method exchanges no periods, or before T_initial)."""

    k: int
    report: DistanceReport | None


class Ports(Protocol):
    """What the loop reaches beyond the learner's core: its runner."""

    incarnation: str

    def going_on(self) -> bool:
        """Another time step (False: a stop, the run's exit). Asked between time steps only."""

    def kept(self, t: int, obs, action, next_obs, reward: float, terminated: bool, truncated: bool) -> None:
        """Transition t, taken but cut off from D by a stop during its updates: kept for the checkpoint."""

    def take_guide(self) -> None:
        """The newest guide and budget, if one came since the last time step, applied (LearnerCore.take)."""

    def after_step(self, t: int) -> None:
        """The runner's business after time step t: a checkpoint when due, the step account."""


Steps = Generator[str | Period, None, np.ndarray]


def algorithm1(core: LearnerCore, obs: np.ndarray, ports: Ports) -> Steps:
    """Learner i's time steps from core.t on, up to its t_stop; returns the state it stops in."""
    cfg = core.cfg
    while core.t < core.t_stop and ports.going_on():
        core.begin()  # line 4: t <- t + 1; the method's word before a_t
        yield BEGUN
        if core.envproc is not None:  # lines 6-11 in the env process, lines 16-24 here meanwhile
            obs = core.act_overlapped(obs, ports.kept)
            yield ACTED
        else:
            obs = core.act(obs)  # lines 6-11: a_t, the env copy's step, the transition into D
            yield ACTED
            core.update()  # lines 16-24: the updates with the IPE term
        yield UPDATED
        core.finish()  # the method's word after t; the evaluation every R_eval environment steps
        yield FINISHED
        if core.t % cfg.period == 0:  # lines 25-29: phi^i's snapshot and the report; guide k back
            k = core.t // cfg.period
            yield Period(k, core.period_end(k, ports.incarnation))
        ports.take_guide()
        ports.after_step(core.t)
    return obs


def run_alone(steps: Steps, on_period: Callable[[Period], None]) -> np.ndarray:
    """One learner's loop driven through: `on_period` at each t = kM (the distributed learner sends the
    report and waits there for guide k); the state it stopped in."""
    while True:
        try:
            y = next(steps)
        except StopIteration as end:
            return end.value
        if isinstance(y, Period):
            on_period(y)
