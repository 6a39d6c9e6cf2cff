"""Check a run's flags and env before deploy/local.sh starts any process (exit 2 on bad input)."""

from __future__ import annotations

import sys

from proto import LearnerConfig
from proto.runtime import EXIT_BAD_INPUT, fail, parse


def main() -> int:
    cfg = parse(LearnerConfig, "Check the flags of a run (used by deploy/local.sh).", sys.argv[1:])
    from learner.envs import EnvError, make_env

    try:
        make_env(cfg.env).close()
    except EnvError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
