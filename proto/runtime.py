"""What every process of a run does the same way: parse flags, log, stop on signals, exit codes."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import typing
from typing import Any, NoReturn, TypeVar, cast

import tyro

# Exit codes shared by every process (README "Exit codes").
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_PEER_MISSING = 3
EXIT_TRANSPORT = 4
EXIT_INTERRUPTED = 130

C = TypeVar("C")


def parse(cls: type[C], description: str, args: list[str] | None = None, prog: str | None = None) -> C:
    """Parse flags into `cls`; a bad value gets one clear message and exit code 2."""
    cfg = cast(C, tyro.cli(cls, description=description, args=args, default=preset_defaults(cls, args), prog=prog))
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            fail(str(exc), EXIT_BAD_INPUT)
    return cfg


def _preset_keys(args: list[str]) -> argparse.Namespace | None:
    """--algo, --method and --env as given on the command line (None where not given), read before the
    full parse so that their presets become the defaults the full parse (and --help) shows."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    for name in ("--algo", "--method", "--env"):
        pre.add_argument(name)
    try:
        return pre.parse_known_args(args)[0]
    except argparse.ArgumentError:
        return None  # e.g. --algo without a value: the full parse says so


def preset_defaults(cls: type[C], args: list[str] | None) -> C | None:
    """A run config whose defaults are the presets of its --algo, --method and --env (proto/config.py
    PRESETS); flags given still override them. None for other configs or unknown names (tyro then
    reports the bad choice)."""
    from proto.config import RunConfig, preset_values

    if not (isinstance(cls, type) and issubclass(cls, RunConfig)):
        return None
    given = _preset_keys(sys.argv[1:] if args is None else list(args))
    if given is None:
        return None
    algo, method = given.algo or RunConfig.algo, given.method or RunConfig.method
    hints = typing.get_type_hints(RunConfig)
    if algo not in typing.get_args(hints["algo"]) or method not in typing.get_args(hints["method"]):
        return None
    return cls(**preset_values(algo, method, given.env))


def fail(message: str, code: int) -> NoReturn:
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def join_run(cfg: Any) -> Any:
    """Open a client session of the run, waiting up to --peer-timeout for its router (the replay server)."""
    from proto.transport import TransportError, open_session

    try:
        return open_session(cfg, wait_s=cfg.peer_timeout)
    except TransportError as exc:
        fail(f"{exc} (after waiting {cfg.peer_timeout:.0f} s; is the replay server of run {cfg.run} up?)",
             EXIT_PEER_MISSING)


def refuse_if_alive(session: Any, key: str, what: str) -> None:
    """Exit 2 if a process already holds the liveliness token `key` (a second chief, or learner i twice)."""
    if any(r.ok is not None for r in session.liveliness().get(key, timeout=2.0)):
        fail(f"{what} is already running", EXIT_BAD_INPUT)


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
