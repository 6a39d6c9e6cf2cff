"""The learner's side of each parallel method (section 4.3): --method -> its LearnerMethod."""

from __future__ import annotations

from learner.methods.base import LearnerMethod
from learner.methods.drl import DRL
from learner.methods.eso import ESO
from learner.methods.ipe import IPE
from learner.methods.reload import Reload
from learner.methods.single import Single

METHODS: dict[str, type[LearnerMethod]] = {"ipe": IPE, "reload": Reload, "eso": ESO, "drl": DRL, "single": Single}

__all__ = ["METHODS", "LearnerMethod"]
