"""The acting half of each base algorithm (Algorithm 1-3, lines 6-10, and the evaluation's action of
section 4.2): small, picklable and torch-free at import, so that the env and evaluation child
processes rebuild it from a pickle and name themselves before torch loads.

Each class holds what acting needs from the run's flags (built by `from_config`) and implements
`Acting`: the policy module to load phi into, the exploring action a_t after T_initial, and the
deterministic action of an evaluation. Actions are in the policy's space ([-1, 1]^act_dim; a
discrete action as its index in a float32 vector [a]); learner/envs.py maps them to the env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

    from learner.envs import EnvDims
    from proto import RunConfig


class Acting(Protocol):
    algo: ClassVar[str]  # the --algo it belongs to (make_env checks the action space by it)

    def make_policy(self) -> torch.nn.Module:
        """An (untrained) policy module of the algorithm's shape, to load phi^i into."""
        ...

    def explore(self, policy: torch.nn.Module, obs: np.ndarray, rng: np.random.Generator, t: int) -> np.ndarray:
        """a_t after T_initial for one state, the exploration noise drawn from `rng`."""
        ...

    def greedy(self, policy: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
        """The evaluation's action: no exploration."""
        ...


def _state(policy: torch.nn.Module, obs: np.ndarray) -> torch.Tensor:
    """One state as a float32 tensor where the policy lives (a CUDA learner acts in-process on its GPU)."""
    import torch

    return torch.as_tensor(obs, dtype=torch.float32, device=next(policy.parameters()).device)


@dataclass(frozen=True)
class TD3Acting:
    """TD3: a = clip(pi(s) + N(0, sigma^2), -1, 1) (Algorithm 1, line 9); evaluation a = pi(s)."""

    algo: ClassVar[str] = "td3"
    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]
    expl_noise: float  # sigma

    @classmethod
    def from_config(cls, cfg: RunConfig, dims: EnvDims) -> TD3Acting:
        return cls(dims.obs_dim, dims.act_dim, tuple(cfg.hidden), cfg.expl_noise)

    def make_policy(self) -> torch.nn.Module:
        from learner.td3 import Actor

        return Actor(self.obs_dim, self.act_dim, self.hidden)

    def explore(self, policy: torch.nn.Module, obs: np.ndarray, rng: np.random.Generator, t: int) -> np.ndarray:
        a = self.greedy(policy, obs)
        return np.clip(a + rng.normal(0.0, self.expl_noise, size=a.shape[-1]), -1.0, 1.0).astype(np.float32)

    def greedy(self, policy: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return policy(_state(policy, obs)).cpu().numpy()


@dataclass(frozen=True)
class SACActing:
    """SAC: a ~ pi(.|s), the squashed Gaussian (Algorithm 2, line 9); evaluation a = tanh(mean(s))."""

    algo: ClassVar[str] = "sac"
    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]

    @classmethod
    def from_config(cls, cfg: RunConfig, dims: EnvDims) -> SACActing:
        return cls(dims.obs_dim, dims.act_dim, tuple(cfg.hidden))

    def make_policy(self) -> torch.nn.Module:
        from learner.sac import GaussianPolicy

        return GaussianPolicy(self.obs_dim, self.act_dim, self.hidden)

    def explore(self, policy: torch.nn.Module, obs: np.ndarray, rng: np.random.Generator, t: int) -> np.ndarray:
        from learner.sac import explore_action

        return explore_action(policy, obs, rng)  # type: ignore[arg-type]

    def greedy(self, policy: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
        from learner.sac import greedy_action

        return greedy_action(policy, obs)  # type: ignore[arg-type]


@dataclass(frozen=True)
class DQNActing:
    """DQN: epsilon-greedy on Q(s, .) (Algorithm 3, line 9), epsilon linear from T_initial on;
    evaluation a = argmax_a Q(s, a)."""

    algo: ClassVar[str] = "dqn"
    obs_dim: int
    n_actions: int
    hidden: tuple[int, ...]
    eps_start: float
    eps_end: float
    eps_decay: int
    t_initial: int

    @classmethod
    def from_config(cls, cfg: RunConfig, dims: EnvDims) -> DQNActing:
        return cls(dims.obs_dim, dims.n_actions, tuple(cfg.hidden), cfg.eps_start, cfg.eps_end, cfg.eps_decay,
                   cfg.t_initial)

    def make_policy(self) -> torch.nn.Module:
        from learner.dqn import QNet

        return QNet(self.obs_dim, self.n_actions, self.hidden)

    def epsilon(self, t: int) -> float:
        from learner.dqn import epsilon_at

        return epsilon_at(max(t - self.t_initial, 0), self.eps_start, self.eps_end, self.eps_decay)

    def explore(self, policy: torch.nn.Module, obs: np.ndarray, rng: np.random.Generator, t: int) -> np.ndarray:
        from learner.dqn import explore_action

        return explore_action(policy, obs, rng, self.epsilon(t), self.n_actions)  # type: ignore[arg-type]

    def greedy(self, policy: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
        from learner.dqn import greedy_action

        return greedy_action(policy, obs)  # type: ignore[arg-type]
