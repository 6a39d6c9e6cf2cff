"""A whole run on this machine (what deploy/local.sh runs): the replay server (the run's Zenoh router),
the chief and N learners, each a separate process, logs under <run-dir>/<run>/. Ctrl-C stops every
process. The exit code is the chief's: 0 only if the run spent its environment-step budget.

The run's flags are parsed once here, with every process's defaults and presets (proto/config.py),
and passed unchanged to every process, so that all of them agree on the run.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import NoReturn

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from proto import RunConfig, events  # noqa: E402
from proto.runtime import (  # noqa: E402
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_LOST,
    EXIT_TRANSPORT,
    STACKS_SIGNAL,
    fail,
    parse,
)
from proto.waiting import until  # noqa: E402

DESCRIPTION = """Run a whole IPE job on this machine: the replay server, the chief and N learners.

With no flags: IPE-TD3 on Hopper-v5, N = 4 learners, the paper's values (section 4.1; README
"Presets"). Every flag below goes to every process; learner i gets --id i.
Watch the newest run from another terminal: .venv/bin/ipe-watch (or ipe-watch runs/NAME)."""


class Interrupted(Exception):
    """SIGINT or SIGTERM: stop every process of the run."""


class StoppedOutside(Interrupted):
    """A process of the run was stopped by a signal from outside (Run.stopped_from_outside): the run stops."""


NAME = "local.sh"  # who speaks on the terminal (deploy/slurm.py: ipe-slurm)


def _say(msg: str) -> None:
    print(f"{NAME}: {msg}", file=sys.stderr, flush=True)


@dataclass
class Role:
    """One process of the run, as the launcher keeps it going."""

    name: str  # "replay", "chief", "learner3"
    module: str
    extra: tuple[str, ...] = ()
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_at: float | None = None  # when a restart is due (after the backoff)

    @property
    def log(self) -> str:
        return f"{self.name}.log"


class Run:
    def __init__(self, cfg: RunConfig, argv: list[str]):
        self.cfg = cfg
        self.argv = argv
        self.logs = cfg.run_path()
        self.roles: list[Role] = []
        self.chose_endpoint = False  # the endpoint (argv's last value) is ours to move: the user did not give it

    @property
    def procs(self) -> list[subprocess.Popen]:
        return [r.proc for r in self.roles if r.proc is not None]

    def start(self, role: Role, resume: bool = False) -> subprocess.Popen:
        """Start `role`'s process (with --resume when it is started again from its checkpoint)."""
        args = [sys.executable, "-m", role.module, *self.argv, *role.extra]
        if resume and "--resume" not in self.argv:
            args.append("--resume")
        args = self.command(role, args)
        again = resume or self.cfg.resume
        p: subprocess.Popen
        if role.module == "chief":
            err = open(self.logs / "chief.log", "a" if again else "w")
            p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                                 text=True)
            err.close()
            threading.Thread(target=self._tee, args=(p, again), daemon=True).start()
        else:
            out = open(self.logs / role.log, "a" if again else "w")
            p = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            out.close()
        role.proc = p
        if role not in self.roles:
            self.roles.append(role)
        return p

    def other_endpoint(self) -> str:
        """The endpoint to try after the chosen one was taken between the check and the bind."""
        return free_endpoint(self.cfg.endpoint, taken=True)

    def command(self, role: Role, args: list[str]) -> list[str]:
        """How `role`'s process is started: here, as it is (deploy/slurm.py: as an srun step)."""
        return args

    def tick(self) -> None:
        """Called on every turn of the supervisor's loop (deploy/slurm.py: lost nodes)."""

    def stopped_from_outside(self, role: Role, code: int) -> bool:
        """Whether `role` ending with `code` means the whole run is being stopped from outside (on one
        machine never: a process killed alone is started again)."""
        return False

    def _tee(self, p: subprocess.Popen, append: bool) -> None:
        """The chief's one line per period into chief.out and onto this terminal."""
        assert p.stdout is not None
        with open(self.logs / "chief.out", "a" if append else "w") as out:
            for line in p.stdout:
                out.write(line)
                out.flush()
                sys.stdout.write(line)
                sys.stdout.flush()

    def alive(self) -> list[subprocess.Popen]:
        return [p for p in self.procs if p.poll() is None]

    def stop(self, grace: float = 5.0, replay_grace: float = 60.0) -> None:
        """TERM every process, KILL what is left after `grace` s (the replay server, which writes its last
        snapshot of D at a stop, after `replay_grace` s), reap them all."""
        for p in self.alive():
            p.terminate()
        start = time.monotonic()
        for role in self.roles:
            if role.proc is None:
                continue
            p = role.proc
            limit = replay_grace if role.module == "replay" else grace
            if until(partial(_ended, p), start + limit - time.monotonic(), every=0.1) is None:
                _say(f"{role.name} did not stop within {limit:.0f} s of SIGTERM: killing it (its threads' "
                     f"stacks are in its log)")
                log = self.logs / role.log
                before = _size(log)
                p.send_signal(STACKS_SIGNAL)
                _await_stacks(log, p, before)
                p.kill()
        for p in self.procs:
            p.wait()

    def wait_replay(self, replay: subprocess.Popen) -> int | None:
        """Until the replay server's liveliness token is there (it listens and serves D), asked of the run
        through a session of the watcher's role; its exit code if it ended instead."""
        import threading
        from types import SimpleNamespace

        import zenoh

        from proto import Keys
        from proto.transport import TransportError, close_session, open_session

        up = threading.Event()
        sessions: list[zenoh.Session] = []
        where = SimpleNamespace(zenoh_config=self.cfg.zenoh_config, listen=None, connect=None,
                                endpoint=self.cfg.endpoint)

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                up.set()

        def settled() -> bool:
            if replay.poll() is not None or up.is_set():
                return True
            if not sessions:
                try:
                    sessions.append(open_session(where, role="watch"))
                except TransportError:
                    return False  # not listening yet
                sessions[0].liveliness().declare_subscriber(Keys(self.cfg.run).alive("replay", 0), on_token,
                                                            history=True)
            return False

        try:
            until(settled, float("inf"), every=0.1, pause=up.wait)
        finally:
            for session in sessions:
                close_session(session)
        return None if up.is_set() else replay.returncode


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _await_stacks(log: Path, p: subprocess.Popen, before: int, timeout: float = 5.0) -> None:
    """Until the stacks STACKS_SIGNAL asked for are in `log`: it grew past `before` bytes and then stayed
    0.2 s the same (the process writes them at once, from its signal handler), or the process ended; at
    most `timeout` s."""
    seen = {"size": before, "at": time.monotonic()}

    def written() -> bool:
        size, now = _size(log), time.monotonic()
        if size != seen["size"]:
            seen.update(size=size, at=now)
        return _ended(p) or (size > before and now - seen["at"] >= 0.2)

    until(written, timeout, every=0.05)


def _ended(p: subprocess.Popen) -> bool:
    return p.poll() is not None


def main(argv: list[str], prog: str = "deploy/local.sh") -> int:
    if _on_command_line(argv, "--id"):
        fail(f"--id is chosen by {prog} (0..N-1)", EXIT_BAD_INPUT)
    cfg = parse(RunConfig, DESCRIPTION, argv, prog=prog)
    from learner.checks import refuse_bad_input

    refuse_bad_input(cfg)  # bad flags or an unusable env: one clear message, nothing started
    argv, chose_endpoint = place(cfg, argv)
    if cfg.serial:
        _say(f"run {cfg.run}: {cfg.learners} learners and the chief in this process, in lock-step; "
             f"files in {cfg.run_path()}/")
        serial(argv)
    events.configure(cfg.run_path(), "launch")
    run = Run(cfg, argv)
    run.chose_endpoint = chose_endpoint

    def interrupted(signum, _frame) -> None:
        raise Interrupted  # unwinds whatever wait the main thread is in; main() stops the run

    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        return supervise(run)
    except Interrupted:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C does not cut the cleanup short
        _say(f"stopping every process of run {cfg.run}")
        events.emit("stopping", reason="signal")
        run.stop()
        return EXIT_INTERRUPTED


def _on_command_line(argv: list[str], flag: str) -> bool:
    return any(a == flag or a.startswith(flag + "=") for a in argv)


def _given(argv: list[str], cfg: RunConfig, key: str) -> bool:
    """Whether the run's `key` was chosen by the user: a flag on the command line or a key of its --config."""
    if _on_command_line(argv, "--" + key.replace("_", "-")):
        return True
    if cfg.config is None:
        return False
    from proto.configfile import read_table

    return any(str(k).replace("-", "_") == key for k in read_table(cfg.config))


def place(cfg: RunConfig, argv: list[str]) -> tuple[list[str], bool]:
    """Give the run a folder of its own and an endpoint that is free: the argv every process gets, and
    whether the endpoint (its last value) was chosen here rather than by the user.

    - A run without --run is named <env>__<algo>-<method>__s<seed>__<date>-<time> (RunConfig.default_run_name
      and the start time; -2, -3, ... if that folder exists), so a new run never lands in an old one's
      folder. A run named by the user whose folder already holds a run (its config.json) starts only
      with --resume.
    - `<run-dir>/latest` links to the newest run's folder (the watcher's and the play command's default).
    - An endpoint on this machine that the user did not give on the command line (the default, or a
      --config file's) is moved to a free port when its own is taken; it is written into the folder's
      config.json, where the watcher and the play command find it.
    """
    taken = lambda: (cfg.run_path() / "config.json").exists() and not cfg.resume  # noqa: E731
    named = _given(argv, cfg, "run")  # on the command line or in the --config file
    if taken() and _on_command_line(argv, "--run"):
        fail(f"{cfg.run_path()} holds run {cfg.run} already: --resume to go on with it, or another --run "
             f"(a new name, or none for a fresh one)", EXIT_BAD_INPUT)
    if cfg.resume and not named:
        fail("--resume goes on with a run: name it (--run NAME, or --config <run-dir>/NAME/config.json)",
             EXIT_BAD_INPUT)
    if not named or taken():
        # No name given, or a --config file's (a run's config.json repeated): a fresh folder.
        old = cfg.run
        stem = cfg.run if named else f"{cfg.default_run_name()}__{time.strftime('%Y%m%d-%H%M%S')}"
        cfg.run, n = stem, 1
        while taken():
            n += 1
            cfg.run = f"{stem}-{n}"
        if named and cfg.run != old:
            _say(f"{Path(cfg.run_dir) / old} holds run {old} already: this run is {cfg.run} "
                 f"(--resume goes on with {old})")
    ours = not _on_command_line(argv, "--endpoint") and cfg.listen is None
    if ours:
        cfg.endpoint = free_endpoint(cfg.endpoint)
    cfg.run_path().mkdir(parents=True, exist_ok=True)
    cfg.write(cfg.run_path() / "config.json")
    link_latest(cfg)
    return [*argv, "--run", cfg.run, "--endpoint", cfg.endpoint], ours


LOOPBACK = ("127.0.0.1", "localhost", "[::1]")


def free_endpoint(endpoint: str, taken: bool = False) -> str:
    """`endpoint` if it is not a loopback TCP endpoint or its port can be bound now (and is not known to be
    `taken`); else the same host on a port the system hands out as free."""
    import socket

    proto, _, hostport = endpoint.partition("/")
    host, _, port = hostport.rpartition(":")
    if proto != "tcp" or host not in LOOPBACK or not port.isdigit():
        return endpoint
    addr = "127.0.0.1" if host == "localhost" else host.strip("[]")
    family = socket.AF_INET6 if ":" in addr else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            if not taken:
                s.bind((addr, int(port)))
                return endpoint
        except OSError:
            pass
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((addr, 0))
        free = s.getsockname()[1]
    _say(f"{endpoint} is taken (another run?): this run listens on port {free}")
    return f"{proto}/{host}:{free}"


def link_latest(cfg: RunConfig) -> None:
    """`<run-dir>/latest` -> this run's folder, replaced atomically (a relative link: the folder may move)."""
    import os

    link = Path(cfg.run_dir) / "latest"
    tmp = Path(cfg.run_dir) / f".latest.{os.getpid()}"
    try:
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(cfg.run, target_is_directory=True)
        os.replace(tmp, link)
    except OSError as exc:  # a file system without links: only the default of watch and play is lost
        _say(f"cannot link {link} to the run ({exc})")


def serial(argv: list[str]) -> NoReturn:
    """--serial: the whole run in one process, the lock-step program of experiments/serial.py, which takes
    this process's place (this module imports nothing of experiments/: that one builds on it)."""
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, "-m", "experiments.serial", *argv])


# Exit codes after which a process is not started again: done (0), bad input (2), or (the chief) a run that
# ended short of its budget (1) or was stopped (130).
FINAL = {"replay": {0, 2, EXIT_LOST}, "chief": {0, 1, 2, EXIT_LOST, 130}, "learner": {0, 2}}


def supervise(run: Run) -> int:
    """Start the run, keep its processes going (a process that dies abnormally is started again from its
    checkpoint, with a backoff, at most --restarts times), and return the chief's exit code."""
    cfg = run.cfg
    replay = Role("replay", "replay")
    code = run.wait_replay(run.start(replay))
    for _ in range(3):  # a port we chose, taken between our check and the bind (two runs started at once)
        if code != EXIT_TRANSPORT or not run.chose_endpoint:
            break
        cfg.endpoint = run.other_endpoint()
        run.argv[-1] = cfg.endpoint
        cfg.write(cfg.run_path() / "config.json")
        code = run.wait_replay(run.start(replay))
    if code is not None:  # it cannot listen (the endpoint is taken, ...): stop here with its code
        log = run.logs / "replay.log"
        last = log.read_text().strip().splitlines()[-1:] if log.exists() else []
        print(f"error: the replay server did not start (exit {code}):", *last, sep="\n", file=sys.stderr)
        return code
    chief = Role("chief", "chief")
    run.start(chief)
    here = cfg.learners if cfg.local_learners is None else cfg.local_learners
    for i in range(here):
        run.start(Role(f"learner{i}", "learner", ("--id", str(i))))
    others = f" (learners {here}..{cfg.learners - 1} join from elsewhere)" if here < cfg.learners else ""
    _say(f"run {cfg.run}: replay server, chief and {here} learners started{others}; logs in {run.logs}/")
    _say(f"watch it with: {Path(sys.executable).parent / 'ipe-watch'} {cfg.run_path()}")
    while True:
        run.tick()
        now = time.monotonic()
        for role in run.roles:
            p = role.proc
            if role.restart_at is not None and now >= role.restart_at:
                role.restart_at = None
                run.start(role, resume=True)
                _say(f"{role.name} started again from its checkpoint")
                events.emit("restarted", role=role.name, restarts=role.restarts)
            elif p is not None and role.restart_at is None and p.poll() is not None:
                if run.stopped_from_outside(role, p.returncode):
                    raise StoppedOutside(role.name)
                if role is chief and p.returncode in FINAL["chief"]:
                    return _finish(run, p.returncode)
                kind = "learner" if role.module == "learner" else role.module
                if p.returncode in FINAL[kind]:
                    continue
                events.emit("exited", role=role.name, code=p.returncode)
                if role.restarts >= cfg.restarts:
                    _say(f"{role.name} exited with {p.returncode}; it was started again {role.restarts} times "
                         f"(--restarts {cfg.restarts}): leaving it down")
                    events.emit("left_down", role=role.name, code=p.returncode)
                    if role is chief:
                        return _finish(run, p.returncode)
                    role.proc = None
                    continue
                role.restarts += 1
                delay = 2.0 ** (role.restarts - 1)
                role.restart_at = now + delay
                _say(f"{role.name} exited with {p.returncode}; starting it again from its checkpoint in "
                     f"{delay:.0f} s ({role.restarts} of {cfg.restarts})")
        if here == cfg.learners and (code := _no_learner_left(run)) is not None:
            _say(f"no learner of run {cfg.run} is left running, and none finished: stopping the run (exit {code})")
            run.stop()
            return code
        time.sleep(0.2)  # polling the processes: the supervisor's tick, not synchronisation


def _no_learner_left(run: Run) -> int | None:
    """When every learner process has ended for good without finishing (each refused its input, or was
    left down after its restarts): the run's exit code (2 if one refused its input), else None."""
    learners = [r for r in run.roles if r.module == "learner"]
    if not learners or any(r.restart_at is not None or (r.proc is not None and r.proc.poll() is None)
                           for r in learners):
        return None
    codes = [r.proc.returncode for r in learners if r.proc is not None]
    if 0 in codes:
        return None
    return EXIT_BAD_INPUT if EXIT_BAD_INPUT in codes else 1


def _finish(run: Run, code: int) -> int:
    """The chief is done: the others exit on its exit message; whatever is left after a grace period is
    stopped."""
    if code != 0:
        _say(f"the chief exited with {code}; last lines of its log:")
        print("\n".join((run.logs / "chief.log").read_text().splitlines()[-5:]), file=sys.stderr)
    until(lambda: not run.alive(), 15.0, every=0.1)
    run.stop()
    return code


def cli() -> int:
    """The `ipe-run` console command: deploy/local.sh without its set-up step."""
    return main(sys.argv[1:], prog="ipe-run")


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
