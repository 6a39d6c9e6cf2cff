"""The learner's input checks, shared by `python -m learner` and deploy/launch.py (before it starts anything)."""

from __future__ import annotations

from proto import RunConfig
from proto.runtime import EXIT_BAD_INPUT, fail


def refuse_bad_input(cfg: RunConfig) -> None:
    """One clear message and exit 2 for an env or a device this learner cannot use."""
    from learner.envs import EnvError, make_env

    try:
        make_env(cfg.env, cfg.algo).close()
        if cfg.device == "cuda":
            # Only --device cuda can be refused (auto falls back to the CPU), and only it needs torch:
            # importing torch costs seconds of CPU that deploy/launch.py would spend before starting
            # anything, and the learner process imports it on a thread while it waits for its chief.
            from learner.device import resolve_device

            resolve_device(cfg.device)
    except (EnvError, ValueError) as exc:
        fail(str(exc), EXIT_BAD_INPUT)
