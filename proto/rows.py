"""D's row: one transition as the replay buffer stores it, the learners send it and the samples bring it.

    [obs (obs_dim) | action (act_dim) | reward | next_obs (obs_dim) | terminated (0 or 1)], float32

One row per transition, so that a mini-batch is one gather of whole rows (one numpy call, adjacent cache
lines) instead of one per field. Transitions, SampleReply (proto/messages.py) and the replay buffer
(replay/buffer.py) all hold rows of this layout.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Fields(NamedTuple):
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray


class RowLayout(NamedTuple):
    obs_dim: int
    act_dim: int

    @property
    def width(self) -> int:
        return 2 * self.obs_dim + self.act_dim + 2

    @classmethod
    def of_width(cls, width: int, obs_dim: int) -> RowLayout:
        return cls(obs_dim, width - 2 * obs_dim - 2)

    def fields(self, rows: np.ndarray) -> Fields:
        """Views of each field in rows [..., width]."""
        o, a = self.obs_dim, self.act_dim
        return Fields(rows[..., :o], rows[..., o:o + a], rows[..., o + a], rows[..., o + a + 1:2 * o + a + 1],
                      rows[..., 2 * o + a + 1])


def row_of(obs, action, reward: float, next_obs, terminated: bool) -> np.ndarray:
    """One transition as a row, float32."""
    return np.concatenate([np.asarray(obs, np.float32).ravel(), np.asarray(action, np.float32).ravel(), [reward],
                           np.asarray(next_obs, np.float32).ravel(), [float(terminated)]], dtype=np.float32)
