"""What a learner adds to the run's experience: each transition into the shared buffer D (Algorithm 1,
line 11) and each episode's return to the chief (the best learner is chosen on them, section 3)."""

from __future__ import annotations

import numpy as np
import zenoh

from proto import EpisodeReward, Keys, Transition
from proto.transport import BLOCK


class Experience:
    def __init__(self, session: zenoh.Session, keys: Keys, i: int):
        self.i = i
        self._transition = session.declare_publisher(keys.transitions(i), congestion_control=BLOCK)
        self._episode = session.declare_publisher(keys.episode(i), congestion_control=BLOCK)
        self.env_steps = 0  # steps this process has taken (a late joiner starts from the guide's t)
        self.transitions_sent = 0
        self.episodes = 0
        self.last_reward: float | None = None
        self._return, self._length = 0.0, 0

    def store(self, t: int, obs: np.ndarray, env_action: np.ndarray, next_obs: np.ndarray, reward: float,
              terminated: bool, truncated: bool) -> bool:
        """Publish transition t and keep the episode's books; True when the episode ended."""
        # Both flags travel: the TD target bootstraps through a truncation (eq. 5).
        self._transition.put(Transition(
            learner=self.i, t=t, obs=np.asarray(obs, np.float32), action=np.asarray(env_action, np.float32),
            reward=float(reward), next_obs=np.asarray(next_obs, np.float32), terminated=bool(terminated),
            truncated=bool(truncated)).encode())
        self.transitions_sent += 1
        self.env_steps += 1
        self._return += float(reward)
        self._length += 1
        if not (terminated or truncated):
            return False
        self.episodes += 1
        self.last_reward = self._return
        self._episode.put(EpisodeReward(learner=self.i, t=t, episode=self.episodes, reward=self._return,
                                        length=self._length).encode())
        self._return, self._length = 0.0, 0
        return True
