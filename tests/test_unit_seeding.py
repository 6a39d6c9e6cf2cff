"""Seeding is one function: the same run seed gives the same initial networks, env starts and
exploration for learner i; different learners explore differently (section 3: each learner has its
own environment copy) while starting from the same parameters (Algorithm 1, line 1)."""

from __future__ import annotations

import numpy as np
import torch

from learner import td3
from learner.envs import EnvDims, make_env
from learner.seeds import derived_seed
from proto import RunConfig


def _episode_start(seed: int, i: int, steps: int = 20):
    env = make_env("InvertedPendulum-v5")
    env.action_space.seed(derived_seed(seed, i, 3))
    obs, _ = env.reset(seed=derived_seed(seed, i, 0) % 2**31)
    actions = [env.action_space.sample() for _ in range(steps)]
    rng = np.random.default_rng(derived_seed(seed, i, 2))
    noise = rng.normal(0.0, 0.1, size=steps)
    env.close()
    return obs, np.array(actions), noise


def test_same_seed_same_learner_is_reproducible():
    a, b = _episode_start(3, 1), _episode_start(3, 1)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_learners_explore_differently():
    a, b = _episode_start(3, 0), _episode_start(3, 1)
    assert not np.array_equal(a[0], b[0])
    assert not np.array_equal(a[1], b[1])
    assert not np.array_equal(a[2], b[2])
    assert derived_seed(3, 0, 0) != derived_seed(4, 0, 0)


def test_same_seed_same_actions_from_the_policy():
    dims, cpu = EnvDims(4, 1, 0), torch.device("cpu")
    obs = torch.randn(5, 4)
    acts = [td3.from_config(RunConfig(hidden=(32, 32), seed=7), dims, cpu, derived_seed(7, i, 1)).act(obs)
            for i in range(3)]
    for a in acts[1:]:
        torch.testing.assert_close(a, acts[0], rtol=0, atol=0)
    other = td3.from_config(RunConfig(hidden=(32, 32), seed=8), dims, cpu, 0).act(obs)
    assert not torch.equal(other, acts[0])
