"""The learner's input checks, shared by `python -m learner` and deploy/launch.py (before it starts anything)."""

from __future__ import annotations

from proto import RunConfig
from proto.runtime import EXIT_BAD_INPUT, fail


def refuse_bad_input(cfg: RunConfig) -> None:
    """One clear message and exit 2 for an env or a device this learner cannot use."""
    from learner.device import check_device
    from learner.envs import EnvError, make_env

    try:
        make_env(cfg.env, cfg.algo).close()
        check_device(cfg.device)  # without torch unless --device cuda: the launcher never needs it
    except (EnvError, ValueError) as exc:
        fail(str(exc), EXIT_BAD_INPUT)
