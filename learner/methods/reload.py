"""Re-TD3 (section 4.3): every M' time steps the chief picks b, and every other learner copies phi^b
into its policy (and TD3's target policy); no IPE term."""

from __future__ import annotations

import logging

from learner.methods.base import LearnerMethod
from learner.nets import numpy_params, torch_params
from proto import Guide, params_digest
from proto.events import said

log = logging.getLogger("learner")


class Reload(LearnerMethod):
    exchanges_periods = True

    def on_guide(self, guide: Guide) -> None:
        ctx = self.ctx
        if guide.period > 0 and 0 <= guide.best != ctx.i:
            ctx.algo.load_policy(torch_params(guide.params), reset_optimizer=ctx.cfg.reload_reset_optimizer)
            ctx.snapshot()  # what it holds now: phi^b, bit for bit
            digest = params_digest(numpy_params(ctx.algo))
            said(log, "reloaded", "period {period}: policy reloaded from learner {source} (phi {phi})",
                 period=guide.period, source=guide.best, phi=digest)
