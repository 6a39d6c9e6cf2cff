"""The learner's input checks, shared by `python -m learner` and deploy/launch.py (before it starts anything)."""

from __future__ import annotations

from proto import RunConfig
from proto.runtime import EXIT_BAD_INPUT, fail


def bad_input(cfg: RunConfig, device: bool = True) -> str | None:
    """Why this learner cannot run (an env or, with `device`, a device it cannot use), or None."""
    from learner.device import check_device
    from learner.envs import EnvError, make_env

    try:
        make_env(cfg.env, cfg.algo).close()
        if device:
            check_device(cfg.device)  # without torch unless --device cuda: the launcher never needs it
    except (EnvError, ValueError) as exc:
        return str(exc)
    return None


def refuse_bad_input(cfg: RunConfig, device: bool = True) -> None:
    """One clear message and exit 2 for an env or (with `device`) a device this learner cannot use.
    ipe-slurm leaves the device out: it is checked where each learner runs, not on the login node."""
    why = bad_input(cfg, device)
    if why is not None:
        fail(why, EXIT_BAD_INPUT)
