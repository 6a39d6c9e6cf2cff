"""The base-algorithm interface (--algo) and the registry from --algo to each algorithm.

The learner loop, its env process and its evaluation process use an algorithm only through
`Algorithm` (the learning half, here) and `learner.acting.Acting` (the acting half); mypy checks
that TD3, SAC, SAC2 and DQN implement them. The IPE part that belongs to an algorithm (the distance
D and its policy term: eq. 4 and 6 for TD3, the mean action in eq. 18 for SAC, the KL of eq. 19 for
DQN) lives in its module; the chief's beta rule and best selection never look inside.

A new base algorithm: a module with its update and a `from_config`, an `Acting` class in
learner/acting.py, and one line in ALGORITHMS (docs/design.md, "Adding a base algorithm").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from learner import dqn, sac, td3
from learner.acting import Acting, DQNActing, SACActing, TD3Acting

if TYPE_CHECKING:
    import torch

    from learner.envs import EnvDims
    from learner.nets import Batch
    from proto import RunConfig


class Algorithm(Protocol):
    """One learner's networks, targets and optimisers, with the IPE reference pi^b."""

    @property
    def policy(self) -> torch.nn.Module:
        """phi: what the learner acts and evaluates with, and shares as phi^b (its state dict)."""
        ...

    @property
    def updates(self) -> int:
        """Gradient updates done."""
        ...

    @property
    def policy_steps(self) -> int:
        """A count that changes whenever phi does (the env process copies phi only then)."""
        ...

    def update(self, batch: Batch, beta: float, guided: bool) -> dict[str, torch.Tensor]:
        """One gradient update on one mini-batch; `guided` (i != b) adds the IPE term with weight beta.
        Returns slash-named 0-d tensors (losses, Q, ipe/distance), read by the learner once a period."""
        ...

    def updates_at(self, t: int, n: int) -> int:
        """How many of time step t's n update opportunities update (Algorithm 1-3, lines 16-24)."""
        ...

    def end_of_step(self, t: int) -> None:
        """Per-time-step work after the updates (DQN: the hard target copy every d time steps)."""
        ...

    def distance_to_ref(self, obs: torch.Tensor) -> float:
        """E_{s~D}[D(pi^i(s), pi^b(s))] over the given states: the distance report of eq. (3)."""
        ...

    def policy_params(self) -> dict[str, torch.Tensor]:
        """A CPU copy of phi's state dict."""
        ...

    def set_reference(self, params: dict[str, torch.Tensor]) -> None:
        """pi^b <- params (a guide's phi^b)."""
        ...

    def load_policy(self, params: dict[str, torch.Tensor], reset_optimizer: bool) -> None:
        """phi <- params (the reloading method; a learner joining a running run)."""
        ...

    def state_dict(self) -> dict:
        """Everything the next update depends on, copied (learner/nets.py Checkpointed)."""
        ...

    def load_state_dict(self, state: dict) -> None:
        """A state_dict of an algorithm built with the same flags, in place."""
        ...


@dataclass(frozen=True)
class AlgoEntry:
    build: Callable[[RunConfig, EnvDims, torch.device, int], Algorithm]
    """(run config, env dims, device, noise seed) -> learner i's algorithm, every learner of a run from
    the same parameters (drawn from the run seed: Algorithm 1-3, line 1)."""
    acting: Callable[[RunConfig, EnvDims], Acting]


ALGORITHMS: dict[str, AlgoEntry] = {
    "td3": AlgoEntry(td3.from_config, TD3Acting.from_config),
    "sac": AlgoEntry(sac.from_config, SACActing.from_config),
    "dqn": AlgoEntry(dqn.from_config, DQNActing.from_config),
}


def build_algorithm(cfg: RunConfig, dims: EnvDims, device: torch.device, noise_seed: int) -> Algorithm:
    return ALGORITHMS[cfg.algo].build(cfg, dims, device, noise_seed)


def build_acting(cfg: RunConfig, dims: EnvDims) -> Acting:
    return ALGORITHMS[cfg.algo].acting(cfg, dims)
