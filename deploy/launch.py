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
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from proto import RunConfig  # noqa: E402
from proto.runtime import EXIT_BAD_INPUT, EXIT_INTERRUPTED, fail, parse  # noqa: E402

DESCRIPTION = """Run a whole IPE job on this machine: the replay server, the chief and N learners.

With no flags: IPE-TD3 on Hopper-v5, N = 4 learners, the paper's values (section 4.1; README
"Presets"). Every flag below goes to every process; learner i gets --id i.
Watch a run from another terminal: .venv/bin/python -m chief.watch --run NAME"""


class Interrupted(Exception):
    """SIGINT or SIGTERM: stop every process of the run."""


def _say(msg: str) -> None:
    print(f"local.sh: {msg}", file=sys.stderr, flush=True)


class Run:
    def __init__(self, cfg: RunConfig, argv: list[str]):
        self.cfg = cfg
        self.argv = argv
        self.logs = cfg.run_path()
        self.procs: list[subprocess.Popen] = []

    def start(self, module: str, *extra: str, log: str) -> subprocess.Popen:
        out = open(self.logs / log, "w")
        p = subprocess.Popen([sys.executable, "-m", module, *self.argv, *extra], cwd=ROOT, stdout=out,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        out.close()
        self.procs.append(p)
        return p

    def alive(self) -> list[subprocess.Popen]:
        return [p for p in self.procs if p.poll() is None]

    def stop(self, grace: float = 5.0) -> None:
        """TERM every process, KILL what is left after `grace` s, reap them all."""
        for p in self.alive():
            p.terminate()
        deadline = time.monotonic() + grace
        while self.alive() and time.monotonic() < deadline:
            time.sleep(0.1)  # polling child exits: a short grace period, not synchronisation
        for p in self.alive():
            p.kill()
        for p in self.procs:
            p.wait()

    def wait_replay(self, replay: subprocess.Popen) -> int | None:
        """Until the replay server listens (its log says so); its exit code if it ended instead."""
        log = self.logs / "replay.log"
        while "replay server for run" not in (log.read_text() if log.exists() else ""):
            if replay.poll() is not None:
                return replay.returncode
            time.sleep(0.1)  # the log line is the signal; nothing else to block on
        return None

    def chief(self) -> subprocess.Popen:
        """The chief, its one line per period into chief.out and onto this terminal."""
        err = open(self.logs / "chief.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "chief", *self.argv], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=err, stdin=subprocess.DEVNULL, text=True)
        err.close()
        self.procs.append(p)

        def tee() -> None:
            assert p.stdout is not None
            with open(self.logs / "chief.out", "w") as out:
                for line in p.stdout:
                    out.write(line)
                    out.flush()
                    sys.stdout.write(line)
                    sys.stdout.flush()

        threading.Thread(target=tee, daemon=True).start()
        return p


def main(argv: list[str]) -> int:
    if any(a == "--id" or a.startswith("--id=") for a in argv):
        fail("--id is chosen by local.sh (0..N-1)", EXIT_BAD_INPUT)
    cfg = parse(RunConfig, DESCRIPTION, argv, prog="deploy/local.sh")
    from learner.checks import refuse_bad_input

    refuse_bad_input(cfg)  # bad flags or an unusable env: one clear message, nothing started
    if cfg.serial:
        return serial(cfg)
    run = Run(cfg, argv)
    run.logs.mkdir(parents=True, exist_ok=True)

    def interrupted(signum, _frame) -> None:
        raise Interrupted  # unwinds whatever wait the main thread is in; main() stops the run

    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        return supervise(run)
    except Interrupted:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C does not cut the cleanup short
        _say(f"stopping every process of run {cfg.run}")
        run.stop()
        return EXIT_INTERRUPTED


def serial(cfg: RunConfig) -> int:
    """--serial: the whole run in this process (experiments/serial.py); chief.out as a run's."""
    from experiments.serial import SerialRun

    cfg.write(cfg.run_path() / "config.json")
    with open(cfg.run_path() / "chief.out", "w") as out:
        def say(line: str) -> None:
            print(line, flush=True)
            out.write(line + "\n")
            out.flush()

        _say(f"run {cfg.run}: {cfg.learners} learners and the chief in this process, in lock-step; "
             f"files in {cfg.run_path()}/")
        return SerialRun(cfg, out=say).run()


def supervise(run: Run) -> int:
    cfg = run.cfg
    replay = run.start("replay", log="replay.log")
    code = run.wait_replay(replay)
    if code is not None:  # it cannot listen (the endpoint is taken, ...): stop here with its code
        log = run.logs / "replay.log"
        last = log.read_text().strip().splitlines()[-1:] if log.exists() else []
        print(f"error: the replay server did not start (exit {code}):", *last, sep="\n", file=sys.stderr)
        return code
    chief = run.chief()
    for i in range(cfg.learners):
        run.start("learner", "--id", str(i), log=f"learner{i}.log")
    _say(f"run {cfg.run}: replay server, chief and {cfg.learners} learners started; logs in {run.logs}/")
    _say(f"watch it with: {sys.executable} -m chief.watch --run {cfg.run} --endpoint {cfg.endpoint}")
    code = chief.wait()  # the chief decides when the run is over; its exit code is the run's
    if code != 0:
        _say(f"the chief exited with {code}; last lines of its log:")
        print("\n".join((run.logs / "chief.log").read_text().splitlines()[-5:]), file=sys.stderr)
    # The others exit on the chief's exit message; whatever is left after a grace period is stopped.
    deadline = time.monotonic() + 15.0
    while run.alive() and time.monotonic() < deadline:
        time.sleep(0.1)  # polling child exits: the grace period, not synchronisation
    run.stop()
    return code


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
