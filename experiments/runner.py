"""Run a grid a few runs at a time, resumably: every run is `deploy/local.sh` in its own folder.

A run's folder is `<out>/runs/<variant>__<env>__s<seed>/`. When its local.sh exits 0 the runner writes
`complete.json` there (the command, exit code, wall time and commit); a run with that marker is never
run again. A folder without it is an interrupted or failed run: the next pass goes on from its
checkpoints (`--resume`) where its chief left one, and starts it afresh otherwise (its old files move
to `<out>/attempts/`). So a grid stopped anywhere, on any machine, is finished by running the same
command again where its files are.

Runs share the machine by cores: a run needs as many cores as it has learners doing updates (capped
at the machine's), and runs start while their needs fit (`--jobs` caps how many at once). Each run
gets a free loopback port of its own.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from experiments.grid import MARKER, Grid, GridError, RunSpec, counts_as_complete, marker_of
from proto.events import Events
from proto.runinfo import commit_of, degraded_fields, log_audit

ROOT = Path(__file__).resolve().parent.parent
EXIT_TRANSPORT = 4  # local.sh: the endpoint could not be bound (the port was taken meanwhile)
EXIT_LOST = 5  # the run ended, but D lost transitions (proto/runtime.py)


def machine_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child before exec: SIGINT when the runner dies, so that local.sh stops its run
    (PR_SET_PDEATHSIG survives exec; local.sh traps INT and stops every process it started).

    Its new session takes the runner's nice value: with Linux's autogroup scheduling a session is a
    scheduling group of its own, which competes with the others at its group's nice (0 when new), so
    `nice -n 19` on the runner alone would leave its runs level with everything else on the machine."""
    os.setsid()
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(os.nice(0)))
    except OSError:  # no autogroup in this kernel (or not Linux): nice alone is what counts there
        pass
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGINT)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def check_flags(grid: Grid) -> None:
    """Every run's flags parse, before anything starts (a typo would otherwise fail hours in)."""
    for spec in grid.runs():
        check_run_flags(spec.args(), f"variant {spec.variant.name} on {spec.env}")


def check_run_flags(args: list[str], where: str) -> None:
    """`args` parse as a run's flags (as a learner's: every process parses them), or one GridError
    naming `where` (the parser has printed what it refused)."""
    from proto import LearnerConfig
    from proto.runtime import parse

    try:
        parse(LearnerConfig, "flags check", [*args, "--id", "0"])
    except SystemExit as exc:
        raise GridError(f"{where}: its flags are refused (exit {exc.code}; the message is above)") from None


@dataclass
class Active:
    spec: RunSpec
    proc: subprocess.Popen
    started: float
    command: list[str]
    need: int
    port: int


@dataclass
class Runner:
    grid: Grid
    out: Path
    cores: int
    jobs: int
    retries: int = 1
    local_sh: Path = ROOT / "deploy" / "local.sh"
    active: list[Active] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)
    log_lines: list[str] = field(default_factory=list)
    started_at: float = field(default_factory=time.monotonic)

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs"

    def folder(self, spec: RunSpec) -> Path:
        return self.runs_dir / spec.name

    def complete(self, spec: RunSpec) -> bool:
        return counts_as_complete(self.folder(spec), self.grid)

    def degraded(self, spec: RunSpec) -> bool:
        """Ended with exit 0 but not every learner at its end, and the grid does not count such a run."""
        m = marker_of(self.folder(spec))
        return m is not None and not self.complete(spec)

    def need(self, spec: RunSpec) -> int:
        return max(1, min(self.cores, spec.variant.updating_learners))

    def say(self, line: str, event: str | None = None, **fields) -> None:
        """A line of runner.log (and the terminal's table); with `event`, also an event of the grid
        (`<out>/events/runner.jsonl`: what tools and tests read)."""
        stamp = time.strftime("%H:%M:%S")
        self.log_lines.append(f"{stamp} {line}")
        with open(self.out / "runner.log", "a") as f:
            f.write(f"{time.strftime('%Y-%m-%d')} {stamp} {line}\n")
        if event is not None:
            Events(self.out, "runner").emit(event, **fields)

    # --- one run ---------------------------------------------------------------------------------
    def _clear_interrupted(self, spec: RunSpec) -> None:
        folder = self.folder(spec)
        if folder.exists():
            dest = self.out / "attempts" / f"{spec.name}.{time.strftime('%Y%m%d-%H%M%S')}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(folder), str(dest))
            self.say(f"{spec.name}: an earlier attempt did not complete; its files moved to "
                     f"{dest.relative_to(self.out)}")

    def resumable(self, spec: RunSpec) -> bool:
        """An interrupted run whose chief left a complete checkpoint goes on from the run's checkpoints."""
        from proto import checkpoint

        folder = self.folder(spec)
        return (folder / "config.json").is_file() and checkpoint.find(folder / "checkpoints" / "chief") is not None

    def start(self, spec: RunSpec) -> Active:
        if self.degraded(spec):  # its run is over: a run of this variant with every learner takes its place
            self.say(f"{spec.name}: ended degraded (fewer learners than it asked); running it again afresh")
        resume = self.resumable(spec) and not self.degraded(spec)
        if resume:
            self.say(f"{spec.name}: an earlier attempt did not complete; going on from its checkpoints", "resumed",
                     run=spec.name)
        else:
            self._clear_interrupted(spec)
        self.folder(spec).mkdir(parents=True, exist_ok=resume)
        port = free_port()
        cmd = ["bash", str(self.local_sh), "--run", spec.name, "--run-dir", str(self.runs_dir),
               "--endpoint", f"tcp/127.0.0.1:{port}", *spec.args(), *(["--resume"] if resume else [])]
        log = open(self.folder(spec) / "local.out", "a" if resume else "w")
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                preexec_fn=_die_with_parent)
        log.close()
        (self.folder(spec) / "attempt.json").write_text(json.dumps(
            {"command": cmd, "port": port, "commit": commit_of(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")},
            indent=2) + "\n")
        self.say(f"{spec.name}: started (port {port})", "started", run=spec.name, port=port)
        return Active(spec, proc, time.monotonic(), cmd, self.need(spec), port)

    def finished(self, a: Active, code: int) -> None:
        wall = time.monotonic() - a.started
        folder = self.folder(a.spec)
        if code == 0:
            (folder / MARKER).write_text(json.dumps(
                {"run": a.spec.name, "variant": a.spec.variant.name, "env": a.spec.env, "seed": a.spec.seed,
                 "env_steps": a.spec.env_steps, "exit": code, "wall_s": round(wall, 1), "command": a.command,
                 "commit": json.loads((folder / "attempt.json").read_text())["commit"],
                 "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **degraded_fields(folder), **log_audit(folder)},
                indent=2) + "\n")
            if self.degraded(a.spec):
                self.failures[a.spec.name] = self.failures.get(a.spec.name, 0) + 1
                self.say(f"{a.spec.name}: ended degraded in {wall / 60:.1f} min (fewer learners at its end than it "
                         f"asked): not counted as a run of {a.spec.variant.name} (count_degraded = true counts it)")
            else:
                self.say(f"{a.spec.name}: complete in {wall / 60:.1f} min", "complete", run=a.spec.name,
                         wall_s=round(wall, 1))
        elif code == EXIT_LOST:  # the run ended; going on from its checkpoints cannot bring D's loss back
            self.failures[a.spec.name] = self.retries + 1
            self.say(f"{a.spec.name}: D lost transitions (exit {code}, see {folder.relative_to(self.out)}/end.json); "
                     f"not complete, not run again")
        else:
            self.failures[a.spec.name] = self.failures.get(a.spec.name, 0) + (code != EXIT_TRANSPORT)
            self.say(f"{a.spec.name}: exit {code} after {wall / 60:.1f} min (see {folder.relative_to(self.out)}/)")

    # --- the grid --------------------------------------------------------------------------------
    def pending(self) -> list[RunSpec]:
        running = {a.spec.name for a in self.active}
        return [s for s in self.grid.runs() if not self.complete(s) and s.name not in running
                and self.failures.get(s.name, 0) <= self.retries]

    def step(self) -> None:
        """Reap finished runs, then start what fits."""
        for a in list(self.active):
            code = a.proc.poll()
            if code is not None:
                self.active.remove(a)
                self.finished(a, code)
        for spec in self.pending():  # in grid order; a run that does not fit now lets later ones by
            used = sum(a.need for a in self.active)
            if len(self.active) >= self.jobs:
                break
            if not self.active or used + self.need(spec) <= self.cores:
                self.active.append(self.start(spec))

    def stop(self) -> None:
        """Stop every run (local.sh stops its processes on SIGINT); they stay incomplete."""
        for a in self.active:
            try:
                os.killpg(a.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 20
        for a in self.active:
            try:
                a.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(a.proc.pid, signal.SIGKILL)
                a.proc.wait()
        for a in self.active:
            self.say(f"{a.spec.name}: stopped; the next pass starts it again")
        self.active.clear()

    def run(self, display) -> int:
        """Until every run is complete or has failed more than --retries times. 0 when all are complete."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "grid.toml").write_text(self.grid.source)
        done = sum(self.complete(s) for s in self.grid.runs())
        self.say(f"grid {self.grid.name}: {len(self.grid.runs())} runs, {done} already complete; "
                 f"{self.cores} cores, at most {self.jobs} at once", "pass", runs=len(self.grid.runs()), complete=done)
        stop = {"sig": 0}

        def handler(signum, _frame):
            stop["sig"] = signum

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not stop["sig"]:
                self.step()
                display(self)
                if not self.active:
                    break
                time.sleep(1.0)  # the runs are minutes long; a second's latency costs nothing
        finally:
            if self.active:
                self.stop()
            for s, h in old.items():
                signal.signal(s, h)
            display(self, final=True)
        if stop["sig"]:
            return 130
        left = [s.name for s in self.grid.runs() if not self.complete(s)]
        if left:
            self.say(f"{len(left)} runs did not complete: {', '.join(left)}")
            return 1
        self.say("every run is complete")
        return 0


# --- progress ------------------------------------------------------------------------------------

def run_progress(folder: Path) -> tuple[int, float | None]:
    """(environment steps of the last curve row, its max return) of a run, from its curve.csv."""
    try:
        lines = (folder / "curve.csv").read_text().splitlines()
    except OSError:
        return 0, None
    if len(lines) < 2:
        return 0, None
    cells = lines[-1].split(",")
    try:
        return int(cells[1]), float(cells[2])
    except (IndexError, ValueError):
        return 0, None


def estimate_left(r: Runner) -> float | None:
    """Seconds until the grid is done. A run's cost is core-seconds per environment step: its variant's
    own, from its completed runs (or a running one's progress), else the grid's median cost per update
    times the variant's updates per environment step. The sum over what is left, over the cores."""
    own: dict[str, list[float]] = {}  # core-seconds per env step, per variant
    per_update: list[float] = []

    def seen(spec: RunSpec, wall: float, steps: int) -> None:
        c = wall * r.need(spec) / steps
        own.setdefault(spec.variant.name, []).append(c)
        per_update.append(c / max(spec.variant.updates_per_env_step, 1e-9))

    for spec in r.grid.runs():
        marker = r.folder(spec) / MARKER
        if marker.is_file():
            try:
                seen(spec, json.loads(marker.read_text())["wall_s"], spec.env_steps)
            except (OSError, ValueError, KeyError):
                pass
    progress = {a.spec.name: run_progress(r.folder(a.spec))[0] for a in r.active}
    for a in r.active:
        if a.spec.variant.name not in own and progress[a.spec.name] > 0.05 * a.spec.env_steps:
            seen(a.spec, time.monotonic() - a.started, progress[a.spec.name])
    if not per_update:
        return None

    def cost(spec: RunSpec) -> float:
        if spec.variant.name in own:
            return statistics.median(own[spec.variant.name])
        return statistics.median(per_update) * spec.variant.updates_per_env_step

    core_s = sum(cost(a.spec) * max(0, a.spec.env_steps - progress[a.spec.name]) for a in r.active)
    core_s += sum(cost(spec) * spec.env_steps for spec in r.pending())
    return core_s / r.cores


def _hms(s: float | None) -> str:
    if s is None:
        return "?"
    s = int(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def summary(r: Runner) -> str:
    runs = r.grid.runs()
    done = sum(r.complete(s) for s in runs)
    failed = sum(1 for s in runs if not r.complete(s) and r.failures.get(s.name, 0) > r.retries)
    left = len(runs) - done - len(r.active) - failed
    return (f"grid {r.grid.name}: {done} done, {len(r.active)} running, {left} left"
            + (f", {failed} failed" if failed else "")
            + f"; elapsed {_hms(time.monotonic() - r.started_at)}, about {_hms(estimate_left(r))} left")


class PlainDisplay:
    """For a log file: a line when something happens, and a summary every `every` seconds."""

    def __init__(self, every: float = 600.0):
        self.every = every
        self.seen = 0
        self.next = 0.0

    def __call__(self, r: Runner, final: bool = False) -> None:
        for line in r.log_lines[self.seen:]:
            print(line, flush=True)
        self.seen = len(r.log_lines)
        if final or time.monotonic() >= self.next:
            print(summary(r), flush=True)
            self.next = time.monotonic() + self.every


class LiveDisplay:
    """On a terminal: a table of the runs in progress under the grid's summary line (rich)."""

    def __init__(self):
        from rich.console import Console
        from rich.live import Live

        self.console = Console()
        # No refresh thread (auto_refresh off): the runner forks local.sh with a preexec_fn, which a
        # second thread would make unsafe; __call__ refreshes once a second instead.
        self.live = Live(console=self.console, auto_refresh=False, transient=False)
        self.live.start()
        self.seen = 0

    def __call__(self, r: Runner, final: bool = False) -> None:
        from rich.table import Table

        for line in r.log_lines[self.seen:]:
            self.live.console.print(line)
        self.seen = len(r.log_lines)
        table = Table(title=summary(r), title_justify="left")
        for col in ("run", "env steps", "of", "last max return", "elapsed"):
            table.add_column(col, justify="left" if col == "run" else "right")
        for a in r.active:
            steps, ret = run_progress(r.folder(a.spec))
            table.add_row(a.spec.name, f"{steps:,}", f"{a.spec.env_steps:,}", "-" if ret is None else f"{ret:.1f}",
                          _hms(time.monotonic() - a.started))
        self.live.update(table, refresh=True)
        if final:
            self.live.stop()


def main_run(grid: Grid, out: Path, jobs: int | None, retries: int) -> int:
    check_flags(grid)
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / ".runner.lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise GridError(f"another runner is working on {out}") from None
    cores = machine_cores()
    r = Runner(grid, out, cores=cores, jobs=jobs or cores, retries=retries)
    display = LiveDisplay() if sys.stdout.isatty() else PlainDisplay()
    try:
        return r.run(display)
    finally:
        lock.close()
