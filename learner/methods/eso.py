"""Experience sharing only (section 4.3): N learners, one shared buffer, nothing else exchanged until
the end, when the chief names the best learner. Everything is the shared loop's defaults."""

from __future__ import annotations

from learner.methods.base import LearnerMethod


class ESO(LearnerMethod):
    pass
