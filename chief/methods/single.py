"""The base algorithm alone (section 4.3's TD3): one learner, nothing exchanged. The defaults."""

from __future__ import annotations

from chief.methods.base import ChiefMethod


class Single(ChiefMethod):
    pass
