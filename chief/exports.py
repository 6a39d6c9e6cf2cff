"""The trained policies in the run folder (proto/policyfile.py), written by the chief from the policies
the learners evaluated (each evaluation result carries phi as it was evaluated):

- `policies/best`: the policy of the best evaluation so far (a curve row's max over learners, section
  4.2), written when a row beats it;
- `policies/learner<i>`: each learner's last evaluated policy, written at the end of the run.

Learners on other machines need no shared disk: the policies travel with their results."""

from __future__ import annotations

import json
import logging
import math

from proto import EvalResult, RunConfig, policyfile
from proto.envspec import action_bounds, dims_of

log = logging.getLogger("chief")


class Exports:
    def __init__(self, cfg: RunConfig):
        self.cfg = cfg
        self.folder = cfg.run_path() / "policies"
        self.last: dict[int, EvalResult] = {}
        self.best = -math.inf
        best = self.folder / "best.json"
        if cfg.resume and best.is_file():  # a restored chief: only a better evaluation replaces it
            self.best = float(json.loads(best.read_text()).get("eval_return", -math.inf))
        self._env: dict | None = None

    def _meta(self, e: EvalResult, env_steps: int) -> dict:
        if self._env is None:
            dims = dims_of(self.cfg.env)
            low, high = action_bounds(self.cfg.env)
            self._env = {"obs_dim": dims.obs_dim, "act_dim": dims.act_dim, "n_actions": dims.n_actions,
                         "action_low": low, "action_high": high}
        return {"env": self.cfg.env, "algo": self.cfg.algo, "method": self.cfg.method, "hidden": list(self.cfg.hidden),
                **self._env, "eval_return": e.mean_return, "eval_returns": list(e.returns), "eval_seed": e.seed,
                "eval_episodes": len(e.returns), "env_steps": env_steps, "t": e.t, "learner": e.learner,
                "evaluation": e.index, "config_digest": self.cfg.digest(), "config": self.cfg.run_fields()}

    def _write(self, name: str, e: EvalResult, env_steps: int) -> None:
        try:
            policyfile.write(self.folder / name, e.params, self._meta(e, env_steps))
        except Exception as exc:  # a full disk must not end the run; the curve goes on
            log.warning("could not write policies/%s: %s: %s", name, type(exc).__name__, exc)

    def row(self, ev: dict[int, EvalResult], env_steps: int) -> None:
        """A curve row was written: keep each learner's newest evaluated policy (dropping the older ones'
        tensors), and write policies/best if the row's best beats the best so far."""
        for i, e in ev.items():
            if not e.params:
                continue
            old = self.last.get(i)
            if old is not None and old is not e:
                old.params = {}
            self.last[i] = e
        with_params = {i: e for i, e in ev.items() if e.params}
        if not with_params:
            return
        b = max(with_params, key=lambda i: (with_params[i].mean_return, -i))  # ties: the lowest id
        if with_params[b].mean_return > self.best:
            self.best = with_params[b].mean_return
            self._write("best", with_params[b], env_steps)

    def final(self, steps_at) -> None:
        """At the end: every learner's last evaluated policy."""
        for i, e in sorted(self.last.items()):
            self._write(f"learner{i}", e, steps_at(e.t))
