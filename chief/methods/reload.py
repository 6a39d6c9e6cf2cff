"""Re-TD3 (section 4.3): every M' time steps the chief picks b and the guide carries phi^b, which
every other learner copies; no augmented loss, so beta stays at its initial value."""

from __future__ import annotations

import logging

from chief.methods.base import ChiefMethod
from proto import params_digest
from proto.events import said

log = logging.getLogger("chief")


class Reload(ChiefMethod):
    periods = True

    def on_best(self, period: int, best: int, params: dict) -> None:
        digest = params_digest(params)
        said(log, "phi_b", "period {period}: phi^b from learner {best} (phi {phi})", period=period, best=best,
             phi=digest)
