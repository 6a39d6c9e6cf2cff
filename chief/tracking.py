"""Experiment tracking with Weights & Biases (`--wandb PROJECT`), beside TensorBoard, off by default.

The chief sends W&B what it writes to TensorBoard (chief/records.py), under the same slash-named keys
(`eval/max_return`, `guide/beta`, `learner0/critic_loss`, ...) with the run's environment steps as
every chart's x-axis (`env_steps`), the run's resolved config, its name, and at the end the saved
policies (`policies/`) as an artifact of type "model". wandb is imported only when asked. A restored
chief goes on in the same W&B run (its id is the run's name and config digest, `resume="allow"`).

W&B's own settings apply: `WANDB_MODE=offline` keeps everything in `<run folder>/wandb/` for a later
`wandb sync`; `WANDB_API_KEY` or `wandb login` for online. A tracker that fails (no network, a bad key)
is logged once and the run goes on without it: tracking never ends a run.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from proto import RunConfig

log = logging.getLogger("chief")


class WandbScalars:
    """One W&B run fed as TensorBoard is: add_scalar(tag, value, env_steps)."""

    def __init__(self, cfg: RunConfig, folder: Path):
        import wandb  # only when asked: most runs never load it

        self._wandb = wandb
        self.run: Any = wandb.init(
            project=cfg.wandb, entity=cfg.wandb_entity or None, group=cfg.wandb_group or None, name=cfg.run,
            id=f"{cfg.run}-{cfg.digest()[:8]}", resume="allow", dir=str(folder),
            config=json_config(cfg))
        self.run.define_metric("env_steps")
        self.run.define_metric("*", step_metric="env_steps")
        self._failed = False

    def _guard(self, what: str, fn, *args) -> None:
        if self._failed:
            return
        try:
            fn(*args)
        except Exception as exc:  # tracking never ends a run
            self._failed = True
            log.warning("W&B %s failed (%s: %s): the run goes on without it", what, type(exc).__name__, exc)

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self._guard("log", self.run.log, {tag: float(value), "env_steps": int(step)})

    def policies(self, folder: Path) -> None:
        """The saved policies as one artifact (the run's end)."""
        if not folder.is_dir() or not any(folder.iterdir()):
            return

        def log_it() -> None:
            art = self._wandb.Artifact(f"{self.run.name}-policies", type="model")
            art.add_dir(str(folder))
            self.run.log_artifact(art)
        self._guard("artifact", log_it)

    def close(self) -> None:
        self._guard("finish", self.run.finish)


def json_config(cfg: RunConfig) -> dict:
    """The resolved config, every flag, as W&B shows it."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


def tracker(cfg: RunConfig, folder: Path) -> WandbScalars | None:
    """The W&B tracker the flags ask for (None without --wandb, or where it cannot start)."""
    if not cfg.wandb:
        return None
    try:
        return WandbScalars(cfg, folder)
    except Exception as exc:
        log.warning("W&B could not start (%s: %s): the run goes on with TensorBoard alone", type(exc).__name__, exc)
        return None
