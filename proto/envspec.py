"""What the env id fixes about the run's wire arrays: the dimensions of every transition (so the buffer
D is laid out from the run's config, not from whichever transition arrives first)."""

from __future__ import annotations

from typing import Any, NamedTuple


class EnvDims(NamedTuple):
    """What an algorithm's networks and the buffer need of an env."""

    obs_dim: int
    act_dim: int  # length of the action vector D stores: the Box's dimension, 1 for a discrete action's index
    n_actions: int  # discrete actions (dqn); 0 for a Box


def env_dims(env: Any) -> EnvDims:
    """The dimensions of a gymnasium env with a flat Box observation space."""
    import gymnasium as gym

    space = env.action_space
    obs_dim = int(env.observation_space.shape[0])
    if isinstance(space, gym.spaces.Discrete):
        return EnvDims(obs_dim, 1, int(space.n))
    return EnvDims(obs_dim, int(space.shape[0]), 0)


def action_bounds(env_id: str) -> tuple[list[float] | None, list[float] | None]:
    """The low and high bounds of env `env_id`'s Box action space, or (None, None) for a discrete one."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        space = env.action_space
        if isinstance(space, gym.spaces.Box):
            return [float(x) for x in space.low], [float(x) for x in space.high]
        return None, None
    finally:
        env.close()


def dims_of(env_id: str) -> EnvDims:
    """The dimensions of env `env_id` (made once, then closed); ValueError for an env gymnasium lacks."""
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception as exc:
        raise ValueError(f"cannot create env {env_id!r}: {type(exc).__name__}: {exc}") from None
    try:
        return env_dims(env)
    finally:
        env.close()
