"""Every seed of learner i, derived from the run seed (docs/design.md, "Decisions where the paper is
silent"): the networks come from the run seed itself (identical in every learner: Algorithm 1-3,
line 1); each stream below is learner i's own."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


def derived_seed(seed: int, i: int, stream: int) -> int:
    """Learner i's seed for one purpose (env, noise, eval), derived from the run seed."""
    return int(np.random.SeedSequence([seed, i, stream]).generate_state(1)[0])


class LearnerSeeds(NamedTuple):
    env: int  # E^i's first reset
    update_noise: int  # the algorithm's own draws in its update (TD3's target noise, SAC's samples)
    acting_noise: int  # the exploration stream (TD3's noise, SAC's samples, DQN's epsilon draws)
    actions: int  # env.action_space.seed: the uniform actions before T_initial
    evaluation: int  # evaluation e's first episode resets with evaluation + 1000 e

    @classmethod
    def of(cls, seed: int, i: int) -> LearnerSeeds:
        return cls(env=derived_seed(seed, i, 0) % (2**31), update_noise=derived_seed(seed, i, 1),
                   acting_noise=derived_seed(seed, i, 2), actions=derived_seed(seed, i, 3),
                   evaluation=derived_seed(seed, i, 4) % (2**31))
