"""What every process of a run does the same way: parse flags, log, stop on signals, exit codes."""

from __future__ import annotations

import logging
import signal
import sys
import threading
from typing import TypeVar

import tyro

# Exit codes shared by every process (README "Exit codes").
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_PEER_MISSING = 3
EXIT_TRANSPORT = 4
EXIT_INTERRUPTED = 130

C = TypeVar("C")


def parse(cls: type[C], description: str, args: list[str] | None = None) -> C:
    """Parse flags into `cls`; a bad value gets one clear message and exit code 2."""
    cfg = tyro.cli(cls, description=description, args=args)
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            fail(str(exc), EXIT_BAD_INPUT)
    return cfg


def fail(message: str, code: int) -> None:
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def setup_logging(role: str) -> logging.Logger:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    return logging.getLogger(role)


def stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so that main loops end cleanly and close their sessions."""
    ev = threading.Event()

    def handler(signum, _frame):
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev
