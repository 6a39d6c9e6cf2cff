"""Distributed RL (section 4.3): learner 0 updates the one policy and publishes it every --actor-sync
time steps; learners 1..N-1 are actors that act with it and never update; only learner 0 evaluates."""

from __future__ import annotations

import logging

from learner.methods.base import LearnerMethod, MethodContext
from learner.nets import numpy_params, torch_params
from proto import params_digest
from proto.events import said

log = logging.getLogger("learner")


class DRL(LearnerMethod):
    def __init__(self, ctx: MethodContext):
        super().__init__(ctx)
        self.actor = ctx.i != 0
        self._loaded_t = -1  # the time step of the shared policy loaded last (actors)
        if self.actor:
            ctx.shared.subscribe()

    @property
    def role(self) -> str:
        return "actor" if self.actor else "learner"

    def updates(self) -> bool:
        return not self.actor

    def evaluates(self) -> bool:
        return not self.actor  # one policy, evaluated once

    def before_act(self, t: int) -> None:
        """An actor, before acting at time step t: the newest shared policy, waiting (at most
        --barrier-timeout s) for one of time step t - --actor-sync or later."""
        if not self.actor:
            return
        ctx = self.ctx
        need = t - ctx.cfg.actor_sync
        pol = ctx.shared.wait(need, ctx.cfg.barrier_timeout)
        if pol is None or pol.t < need:
            log.warning("t = %d: no policy of time step %d from learner 0 after %.0f s; acting with "
                        "time step %d's", t, need, ctx.cfg.barrier_timeout, self._loaded_t)
        if pol is not None and pol.t > self._loaded_t:
            ctx.algo.load_policy(torch_params(pol.params), reset_optimizer=False)
            self._loaded_t = pol.t
            if t % ctx.cfg.period == 0:  # now and then, what it acts with (tests/test_integration_methods.py)
                digest = params_digest(numpy_params(ctx.algo))
                said(log, "acting_with", "t = {t}: acting with learner 0's policy of t = {policy_t} (phi {phi})",
                     t=t, policy_t=pol.t, phi=digest)

    def after_step(self, t: int) -> None:
        ctx = self.ctx
        if not self.actor and t % ctx.cfg.actor_sync == 0:
            ctx.shared.publish(ctx.i, t, t // ctx.cfg.period, numpy_params(ctx.algo))
