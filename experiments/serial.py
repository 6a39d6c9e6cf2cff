"""A run in one process, in lock-step (deploy/local.sh --serial ...): the learner and chief cores
with no transport. Algorithm 1 as printed: at each time step every learner acts into one D, then
every learner updates on D as it is then, and at t = kM the chief's period step runs on that
instant's reports and snapshots. Unlike the distributed run, no mini-batch is older than its time
step, no message is in flight and a period's distance reports share one draw of states (eq. 3).
A run is deterministic; its N learners share one core."""

from __future__ import annotations

import dataclasses
import sys

from chief.core import ChiefCore, Everyone
from chief.status import done_line, period_line
from learner.core import LearnerCore, LocalD, Parts
from learner.device import configure_torch, resolve_device
from learner.methods import METHODS
from learner.methods.base import MethodContext
from learner.shared import SharedPolicy
from proto import EvalResult, LearnerConfig, PolicyReply, RunConfig
from proto.transport import Handover


class SerialRun:
    def __init__(self, cfg: RunConfig, out=print):
        self.cfg, self.out = cfg, out
        configure_torch(cfg.torch_threads)
        device = resolve_device(cfg.device)
        self.snapshots: dict[int, PolicyReply] = {}  # what a policy query of learner i answers
        self.chief = chief = ChiefCore(cfg, Everyone(cfg.learners), lambda i, k: self.snapshots.get(i),
                                       lambda g, announce: self._take(g))
        configs = [LearnerConfig(**dataclasses.asdict(cfg), id=i) for i in range(cfg.learners)]
        parts = [Parts.build(c, device) for c in configs]
        self.d = LocalD(configs[0], parts[0], device, clock=lambda: self.cores[0].t)
        shared = SharedPolicy()  # the drl method's channel (learner/shared.py)
        self.cores: list[LearnerCore] = []
        for i, (lcfg, p) in enumerate(zip(configs, parts, strict=True)):
            snap = lambda i=i: self.snapshots.__setitem__(i, self.cores[i].policy_reply())  # noqa: E731
            method = METHODS[cfg.method](MethodContext(i, lcfg, p.algo, shared, snap))
            evals = p.evaluations(lcfg, method.evaluates(), Handover(EvalResult, chief.curve.add, i), None)
            self.cores.append(LearnerCore(lcfg, p, method, self.d.store_of(i, chief.learners.episode), self.d,
                                          evals, device, snapshot=snap))
            snap()
        self.obs = [c.reset() for c in self.cores]

    def _take(self, guide) -> None:
        for c in self.cores:
            c.take(guide)

    def _tell_chief(self, phase: str) -> None:
        """Each learner's status, as the distributed learners send theirs (the chief counts steps by them)."""
        for i, c in enumerate(self.cores):
            self.chief.learners.status(i, c.status(phase, "serial"))

    def _period_end(self, k: int) -> None:
        for i, c in enumerate(self.cores):
            report, stats = c.period_end(k, "serial"), c.train_stats("serial")
            if stats is not None:
                self.chief.train_stats(i, stats)
            if report is not None:
                self.chief.report(i, report)

    def run(self) -> int:
        chief, cores, lead = self.chief, self.cores, self.cores[0]
        chief.start()  # guide 0: phi^init and t_stop, taken by every core
        while lead.t < lead.t_stop:
            for c in cores:
                c.begin()
            self.obs = [c.act(o) for c, o in zip(cores, self.obs, strict=True)]
            for step in (LearnerCore.update, LearnerCore.finish):
                for c in cores:
                    step(c)
            self._tell_chief("run")
            if lead.t % self.cfg.period == 0:
                self._period_end(lead.t // self.cfg.period)
            for row in chief.period_steps():
                self.out(period_line(row, chief.curve.best_eval()))
            chief.curve.write()
        for c in cores:
            c.end_of_share(wait=0.0)
        self._tell_chief("done")
        code, _ = chief.conclude()
        self.out(done_line(chief) + " (serial)")
        chief.close()
        return code


def main(argv: list[str] | None = None) -> int:
    from proto.runtime import parse, setup_logging

    cfg = parse(RunConfig, __doc__ or "", argv)
    setup_logging("serial")
    cfg.write(cfg.run_path() / "config.json")
    return SerialRun(cfg, out=lambda line: print(line, flush=True)).run()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
