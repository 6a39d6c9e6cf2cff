"""Distributed RL (section 4.3): learner 0 updates the one policy and publishes it every --actor-sync
time steps; learners 1..N-1 are actors that act with it and never update; only learner 0 evaluates."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import zenoh

from learner.methods.base import LearnerMethod
from proto import PolicyReply, layout_mismatch, params_digest
from proto.transport import BLOCK

if TYPE_CHECKING:
    from learner.agent import Learner

log = logging.getLogger("learner")


class DRL(LearnerMethod):
    def __init__(self, learner: Learner):
        super().__init__(learner)
        me = learner
        self.actor = me.i != 0
        self._shared: PolicyReply | None = None  # newest policy of learner 0 (actors)
        self._loaded_t = -1  # its time step, once loaded
        if self.actor:
            self._sub = me.session.declare_subscriber(me.keys.drl_policy, self._on_shared_policy)
        else:
            self._pub = me.session.declare_publisher(me.keys.drl_policy, congestion_control=BLOCK)

    @property
    def role(self) -> str:
        return "actor" if self.actor else "learner"

    def updates(self) -> bool:
        return not self.actor

    def evaluates(self) -> bool:
        return not self.actor  # one policy, evaluated once

    def _on_shared_policy(self, sample: zenoh.Sample) -> None:
        me = self.learner
        pol = me.rejects.decode(PolicyReply, sample.payload.to_bytes(), str(sample.key_expr))
        if pol is None:
            return
        bad = layout_mismatch(pol.params, me.param_shapes)
        if bad:
            me.rejects.reject(PolicyReply.KIND, f"the shared policy does not fit this one: {bad}")
            return
        with me.guides.cond:
            if self._shared is None or pol.t > self._shared.t:
                self._shared = pol
                me.guides.cond.notify_all()

    def before_act(self, t: int) -> None:
        """An actor, before acting at time step t: take the newest shared policy, waiting (at most
        --barrier-timeout s) for one of time step t - --actor-sync or later."""
        if not self.actor:
            return
        me = self.learner
        need = t - me.cfg.actor_sync
        if not me.guides.wait(lambda: self._shared is not None and self._shared.t >= need, me.cfg.barrier_timeout,
                              tick=lambda: None):
            log.warning("t = %d: no policy of time step %d from learner 0 after %.0f s; acting with "
                        "time step %d's", t, need, me.cfg.barrier_timeout, self._loaded_t)
        pol = self._shared
        if pol is not None and pol.t > self._loaded_t:
            me.algo.load_policy(me.torch_params(pol.params), reset_optimizer=False)
            self._loaded_t = pol.t
            if t % me.cfg.period == 0:  # now and then, what it acts with (tests/test_integration_methods.py)
                log.info("t = %d: acting with learner 0's policy of t = %d (phi %s)", t, pol.t,
                         params_digest(me.numpy_params()))

    def after_step(self, t: int) -> None:
        me = self.learner
        if not self.actor and t % me.cfg.actor_sync == 0:
            self._pub.put(PolicyReply(learner=me.i, t=t, period=t // me.cfg.period, params=me.numpy_params()).encode())

    def close(self) -> None:
        (self._sub if self.actor else self._pub).undeclare()
