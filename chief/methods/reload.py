"""Re-TD3 (section 4.3): every M' time steps the chief picks b and the guide carries phi^b, which
every other learner copies; no augmented loss, so beta stays at its initial value."""

from __future__ import annotations

import logging

from chief.methods.base import ChiefMethod
from proto import params_digest

log = logging.getLogger("chief")


class Reload(ChiefMethod):
    periods = True

    def on_best(self, period: int, best: int, params: dict) -> None:
        log.info("period %d: phi^b from learner %d (phi %s)", period, best, params_digest(params))
