"""The base algorithm alone (section 4.3's TD3): one learner (N = 1, checked by the config), nothing
exchanged; the shared loop's defaults."""

from __future__ import annotations

from learner.methods.base import LearnerMethod


class Single(LearnerMethod):
    pass
