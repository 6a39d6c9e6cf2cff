"""Environment creation and the action-space mapping between env units and the policy's [-1, 1]."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from proto.envspec import EnvDims, env_dims

__all__ = ["EnvDims", "env_dims", "EnvError", "make_env", "action_scale", "ActionScale", "DiscreteActions"]


class EnvError(ValueError):
    """The env cannot be used for this algorithm (unknown id, discrete actions, ...)."""


def make_env(env_id: str, algo: str = "td3", render_mode: str | None = None) -> gym.Env:
    """The env for `algo`: td3 and sac need a bounded continuous (Box) action space, dqn a discrete one."""
    try:
        env = gym.make(env_id, render_mode=render_mode)
    except gym.error.Error as exc:
        raise EnvError(f"gymnasium does not know env {env_id!r}: {exc}") from None
    except Exception as exc:  # missing optional dependencies surface as other errors
        raise EnvError(f"cannot create env {env_id!r}: {type(exc).__name__}: {exc}") from None
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise EnvError(f"{algo} needs a flat Box observation space; {env_id} has {env.observation_space}")
    if algo == "dqn":
        if not isinstance(env.action_space, gym.spaces.Discrete):
            env.close()
            raise EnvError(f"dqn needs a discrete action space (e.g. CartPole-v1); {env_id} has {env.action_space}")
        return env
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise EnvError(f"{algo} needs a continuous (Box) action space; {env_id} has {env.action_space} "
                       f"(--algo dqn for discrete actions)")
    if not (np.all(np.isfinite(env.action_space.low)) and np.all(np.isfinite(env.action_space.high))):
        env.close()
        raise EnvError(f"{algo} needs a bounded action space; {env_id} has {env.action_space}")
    return env


def action_scale(space: gym.Space) -> ActionScale | DiscreteActions:
    return DiscreteActions(space) if isinstance(space, gym.spaces.Discrete) else ActionScale(space)  # type: ignore[arg-type]


class ActionScale:
    """Affine map between env actions [low, high] and the tanh policy's [-1, 1]."""

    def __init__(self, space: gym.spaces.Box):
        self.low = space.low.astype(np.float32)
        self.high = space.high.astype(np.float32)
        self.center = (self.high + self.low) / 2
        self.half = (self.high - self.low) / 2
        self.identity = bool(np.all(self.center == 0) and np.all(self.half == 1))

    def to_env(self, a: np.ndarray) -> np.ndarray:
        return a if self.identity else self.center + self.half * a

    def to_policy(self, a):
        """Works on numpy arrays and torch tensors alike (broadcast over the last axis)."""
        if self.identity:
            return a
        return (a - self.center) / self.half

    def store(self, env_action) -> np.ndarray:
        """The action as D stores it (float32, env units)."""
        return np.asarray(env_action, dtype=np.float32)

    def step_action(self, stored: np.ndarray) -> np.ndarray:
        """What env.step takes, from the stored action."""
        return stored


class DiscreteActions:
    """Discrete actions: D stores the index as a float32 vector [a] (one layout for every algorithm);
    the DQN policy's "action" is that vector already, so there is nothing to scale."""

    identity = True

    def __init__(self, space: gym.spaces.Discrete):
        self.n = int(space.n)
        self.start = int(space.start)

    def to_env(self, a: np.ndarray) -> np.ndarray:
        return a

    def to_policy(self, a):
        return a

    def store(self, env_action) -> np.ndarray:
        return np.asarray([float(np.asarray(env_action).reshape(-1)[0]) - self.start], dtype=np.float32)

    def step_action(self, stored: np.ndarray) -> int:
        return int(stored[0]) + self.start
