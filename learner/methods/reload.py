"""Re-TD3 (section 4.3): every M' time steps the chief picks b, and every other learner copies phi^b
into its policy (and TD3's target policy); no IPE term."""

from __future__ import annotations

import logging

from learner.methods.base import LearnerMethod
from proto import Guide, params_digest

log = logging.getLogger("learner")


class Reload(LearnerMethod):
    exchanges_periods = True

    def on_guide(self, guide: Guide) -> None:
        me = self.learner
        if guide.period > 0 and 0 <= guide.best != me.i:
            me.algo.load_policy(me.torch_params(guide.params), reset_optimizer=me.cfg.reload_reset_optimizer)
            me.snapshot_policy()  # what it holds now: phi^b, bit for bit
            log.info("period %d: policy reloaded from learner %d (phi %s)", guide.period, guide.best,
                     params_digest(me.numpy_params()))
