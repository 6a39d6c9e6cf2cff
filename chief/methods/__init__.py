"""The chief's side of each parallel method (section 4.3): --method -> its ChiefMethod."""

from __future__ import annotations

from chief.methods.base import ChiefMethod
from chief.methods.drl import DRL
from chief.methods.eso import ESO
from chief.methods.ipe import IPE
from chief.methods.reload import Reload
from chief.methods.single import Single

METHODS: dict[str, type[ChiefMethod]] = {"ipe": IPE, "reload": Reload, "eso": ESO, "drl": DRL, "single": Single}

__all__ = ["METHODS", "ChiefMethod"]
