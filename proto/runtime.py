"""What every process of a run does the same way: parse flags, log, stop on signals, exit codes."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import logging
import os
import signal
import sys
import threading
import typing
from typing import Any, NoReturn, TypeVar, cast

import tyro

from proto.waiting import until

# Exit codes shared by every process (docs/faults.md ("Exit codes")).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_PEER_MISSING = 3
EXIT_TRANSPORT = 4
EXIT_LOST = 5  # the chief: the budget was spent, but D lost transitions the learners had sent
EXIT_INTERRUPTED = 130

C = TypeVar("C")


def parse(cls: type[C], description: str, args: list[str] | None = None, prog: str | None = None) -> C:
    """Parse flags into `cls`; a bad value gets one clear message and exit code 2.

    A run config's defaults are, from the bottom up: RunConfig's own (the paper's IPE-TD3), the presets
    of its --algo, --method and --env (PRESETS), a --config file's values; the flags given win over all.
    A run without --run gets RunConfig.default_run_name()."""
    args = list(sys.argv[1:] if args is None else args)
    try:
        default = preset_defaults(cls, args)
    except ValueError as exc:  # the --config file: one line naming the key
        fail(str(exc), EXIT_BAD_INPUT)
    cfg = cast(C, tyro.cli(cls, description=description, args=args, default=default, prog=prog))
    from proto.config import RunConfig

    if isinstance(cfg, RunConfig) and not cfg.run:
        cfg.run = cfg.default_run_name()
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            fail(str(exc), EXIT_BAD_INPUT)
    return cfg


def _preset_keys(args: list[str]) -> argparse.Namespace | None:
    """--algo, --method, --env and --config as given on the command line (None where not given), read
    before the full parse so that their presets and the file become the defaults the full parse (and
    --help) shows."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    for name in ("--algo", "--method", "--env", "--config"):
        pre.add_argument(name)
    try:
        return pre.parse_known_args(args)[0]
    except argparse.ArgumentError:
        return None  # e.g. --algo without a value: the full parse says so


def preset_defaults(cls: type[C], args: list[str] | None) -> C | None:
    """A run config whose defaults are the presets of its --algo, --method and --env (proto/config.py
    PRESETS) under the values of its --config file; flags given still override them. None for other
    configs or unknown names (tyro then reports the bad choice). ValueError for a bad config file."""
    from proto import configfile
    from proto.config import RunConfig, preset_values

    if not (isinstance(cls, type) and issubclass(cls, RunConfig)):
        return None
    given = _preset_keys(sys.argv[1:] if args is None else list(args))
    if given is None:
        return None
    from_file = configfile.load(given.config, cls) if given.config else {}
    algo = given.algo or from_file.get("algo") or RunConfig.algo
    method = given.method or from_file.get("method") or RunConfig.method
    hints = typing.get_type_hints(RunConfig)
    if algo not in typing.get_args(hints["algo"]) or method not in typing.get_args(hints["method"]):
        return None
    values = preset_values(algo, method, given.env or from_file.get("env"))
    values.update(from_file)
    try:
        return cls(**values)
    except TypeError as exc:  # cannot happen for a file load() accepted: its keys are cls's fields
        raise ValueError(f"--config {given.config}: {exc}") from None


def exit_now(code: int) -> NoReturn:
    """End the process with `code` once its own work is flushed, skipping the interpreter's teardown: with
    torch and Zenoh loaded that took ~2 s, and a signal must end a process within a second."""
    import os

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def fail(message: str, code: int) -> NoReturn:
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def join_run(cfg: Any, role: str) -> Any:
    """Open a client session of the run, waiting up to --peer-timeout for its router (the replay server)."""
    from proto.transport import TransportError, open_session

    try:
        return open_session(cfg, wait_s=cfg.peer_timeout, role=role)
    except TransportError as exc:
        fail(f"{exc} (after waiting {cfg.peer_timeout:.0f} s; is the replay server of run {cfg.run} up?)",
             EXIT_PEER_MISSING)


def refuse_if_alive(session: Any, key: str, what: str) -> None:
    """Exit 2 if a process already holds the liveliness token `key` (a second chief, or learner i twice)."""
    if any(r.ok is not None for r in session.liveliness().get(key, timeout=2.0)):
        fail(f"{what} is already running", EXIT_BAD_INPUT)


def refuse_if_foreign(session: Any, cfg: Any, timeout: float, stop: threading.Event | None = None) -> None:
    """Exit 2, naming the flags, if the run's chief runs another configuration than `cfg` (a learner
    started with other flags than its run would learn something else and skew the comparison)."""
    from proto.keys import Keys
    from proto.messages import DecodeError, RunIdentity

    key = Keys(cfg.run).identity

    def identity() -> RunIdentity | None:
        for r in session.get(key, timeout=1.0):  # short: a SIGTERM is never kept waiting
            if r.ok is None:
                continue
            try:
                return RunIdentity.decode(r.ok.payload.to_bytes())
            except DecodeError as exc:
                logging.getLogger("proto").warning("dropped a run identity: %s", exc)
        return None  # no queryable yet: a chief that is still starting

    ident = until(identity, timeout, stop, pause=stop.wait if stop is not None else None)
    if ident is None:
        if stop is not None and stop.is_set():
            raise SystemExit(EXIT_INTERRUPTED)
        fail(f"the chief of run {cfg.run} did not say its configuration within {timeout:.0f} s", EXIT_PEER_MISSING)
    if ident.digest != cfg.digest():
        diffs = cfg.differences(ident.config)
        fail(f"this process's flags differ from those of run {cfg.run}: " + "; ".join(diffs or ["(digest)"]),
             EXIT_BAD_INPUT)


STACKS_SIGNAL = signal.SIGUSR2


def setup_logging(role: str) -> logging.Logger:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    # `kill -USR2 PID` writes every thread's stack into the role's log, from C, so even a process whose
    # main thread hangs in native code says where (launch.py sends it before it kills one that hung).
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    log = logging.getLogger(role)
    if "SLURMD_NODENAME" in os.environ:  # a Slurm job step (deploy/slurm.py): where this process runs
        p = placement()
        log.info("on Slurm node %s (job %s, step %s; CUDA_VISIBLE_DEVICES %s; cores %s)", p["node"], p["job"],
                 p["step"], p["cuda_visible_devices"], ",".join(map(str, p["cores"])))
    return log


def placement() -> dict:
    """Where this process runs: its Slurm node, job and step (None outside Slurm), the GPUs it was given
    and the cores it is bound to."""
    env = os.environ
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = []
    return {"node": env.get("SLURMD_NODENAME"), "job": env.get("SLURM_JOB_ID"), "step": env.get("SLURM_STEP_ID"),
            "restart": int(env.get("SLURM_RESTART_COUNT", "0") or 0),
            "cuda_visible_devices": env.get("CUDA_VISIBLE_DEVICES"), "cores": cores}


def stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so that main loops end cleanly and close their sessions."""
    ev = threading.Event()

    def handler(signum, _frame):
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


EXIT_GRACE_S = 10.0  # a stopped role's own network goodbyes take well under a second; close_session 5 s


class ExitWatchdog:
    """After SIGINT or SIGTERM, the process ends within `grace` s of its own time, whatever hangs.

    A stopped role says goodbye over Zenoh (a last status put with congestion control BLOCK, undeclares,
    the session's close), and a wedged session can keep any of these from returning. Python runs a
    signal's handler on the main thread only, so a main thread stuck in native code never even sees the
    signal; here the interpreter's C-level handler writes a byte into a pipe (signal.set_wakeup_fd) and
    a thread waiting on it sets `stop` itself, then, `grace` s later, writes every thread's stack into
    the log and leaves with `code`. What must not be cut (a checkpoint, D's final snapshot) runs inside
    `paused()`, and the grace starts again when it ends. Started once the process may have threads (a
    learner forks its children first), from the main thread."""

    def __init__(self, stop: threading.Event, log: logging.Logger, code: int = EXIT_INTERRUPTED,
                 grace: float = EXIT_GRACE_S):
        self.stop, self.log, self.code, self.grace = stop, log, code, grace
        self._lock = threading.Lock()
        self._paused = 0
        self._since: float | None = None  # when the grace began: the signal, or the end of a pause
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self._r = r
        threading.Thread(target=self._watch, name="exit-watchdog", daemon=True).start()

    def _watch(self) -> None:
        import time

        if not self.stop.is_set():  # a signal before the watchdog started set `stop` only
            os.read(self._r, 1)  # the C-level handler's byte: SIGINT or SIGTERM
            self.stop.set()
        with self._lock:
            self._since = time.monotonic()
        while True:
            time.sleep(0.1)
            with self._lock:
                if self._paused or time.monotonic() - self._since < self.grace:
                    continue
            self.log.error("still running %g s after the signal (a hang in a network call?): every "
                           "thread's stack follows; leaving with code %d", self.grace, self.code)
            for h in logging.getLogger().handlers:
                h.flush()
            faulthandler.dump_traceback(sys.stderr, all_threads=True)
            sys.stderr.flush()
            os._exit(self.code)

    @contextlib.contextmanager
    def paused(self) -> typing.Iterator[None]:
        """Disk work of the stop that must be whole (a checkpoint, a snapshot): not cut, however long."""
        import time

        with self._lock:
            self._paused += 1
        try:
            yield
        finally:
            with self._lock:
                self._paused -= 1
                if self._since is not None:
                    self._since = time.monotonic()
