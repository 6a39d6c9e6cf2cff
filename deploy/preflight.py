"""Check a run's flags and env before deploy/local.sh starts any process (exit 2 on bad input)."""

from __future__ import annotations

import sys

from proto import LearnerConfig
from proto.runtime import parse


def main() -> int:
    cfg = parse(LearnerConfig, "Check the flags of a run (used by deploy/local.sh).", sys.argv[1:])
    from learner.checks import refuse_bad_input

    refuse_bad_input(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
