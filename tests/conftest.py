"""Shared helpers for the integration tests: free loopback ports, an independent Zenoh observer,
and running deploy/local.sh or single processes as real subprocesses. No fixed sleeps: every wait
is on something expected, with a deadline."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh

from proto import Budget, ChiefStatus, Guide, Keys, LearnerStatus, RejectCounter, ReplayStatus
from proto.transport import close_session, open_session

ROOT = Path(__file__).resolve().parent.parent
# A cheap run configuration for the integration tests: small networks, short periods, and one update
# per time step instead of Algorithm 1's N. What these tests check is the system (messages, counts,
# processes), and a run's updates are most of its time: with N = 2 learners, one per step halves them.
# The learning checks (test_learning*.py) keep Algorithm 1's N updates per time step.
SMALL_RUN = ["--env", "InvertedPendulum-v5", "--period", "50", "--t-initial", "50", "--eval-every", "1000",
             "--eval-episodes", "2", "--hidden", "64", "64", "--status-period", "0.2", "--updates-per-step", "1"]
PY = sys.executable


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A real filesystem of 256 KiB, a tmpfs mounted for the test: a write past it fails with ENOSPC."""
    where = tmp_path / "disk"
    where.mkdir()
    got = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)], capture_output=True,
                         text=True)
    if got.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {got.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


class Observer:
    """An independent Zenoh client that records what a run publishes."""

    def __init__(self, run: str, endpoint: str, wait_s: float = 60.0, zenoh_config: str | None = None):
        import logging

        self.keys = Keys(run)
        self.session = open_session(SimpleNamespace(zenoh_config=zenoh_config, listen=None, connect=None,
                                                    endpoint=endpoint), wait_s=wait_s, role="watch")
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)  # notified on every message recorded
        self.guides: dict[int, Guide] = {}
        self.guide_order: list[int] = []  # periods in arrival order
        self.budgets: list[Budget] = []  # in arrival order
        self.chief: list[ChiefStatus] = []
        self.replay: list[ReplayStatus] = []
        self.learners: dict[int, list[LearnerStatus]] = {}
        self.rejects = RejectCounter(logging.getLogger("observer"))
        s = self.session
        self.decls = [
            s.declare_subscriber(self.keys.guide, self._guide),
            s.declare_subscriber(self.keys.budget, self._mk(Budget, self.budgets)),
            s.declare_subscriber(self.keys.chief_status, self._mk(ChiefStatus, self.chief)),
            s.declare_subscriber(self.keys.replay_status, self._mk(ReplayStatus, self.replay)),
            s.declare_subscriber(self.keys.learner_status("*"), self._learner),
        ]

    def _guide(self, sample: zenoh.Sample) -> None:
        g = self.rejects.decode(Guide, sample.payload.to_bytes())
        if g is not None:
            with self.lock:
                self.guides[g.period] = g
                self.guide_order.append(g.period)
                self.changed.notify_all()

    def _mk(self, cls, store):
        def cb(sample):
            m = self.rejects.decode(cls, sample.payload.to_bytes())
            if m is not None:
                with self.lock:
                    store.append(m)
                    self.changed.notify_all()
        return cb

    def _learner(self, sample):
        m = self.rejects.decode(LearnerStatus, sample.payload.to_bytes())
        if m is not None:
            with self.lock:
                self.learners.setdefault(m.learner, []).append(m)
                self.changed.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        """Block until `pred()` holds over what was recorded, re-checking on every new message."""
        with self.changed:
            if not self.changed.wait_for(pred, timeout):
                raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()
        close_session(self.session)


def local_sh(args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(["bash", str(ROOT / "deploy" / "local.sh"), *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True, **kw)


def learner_pids(run: str, endpoint: str, i: int) -> list[int]:
    """The PIDs of learner i of `run` on `endpoint` (none before it started)."""
    return [pid for pid in pids_of(run, endpoint, "-m learner")
            if f"--id {i} " in open(f"/proc/{pid}/cmdline").read().replace("\0", " ")]


def learner_pid(run: str, endpoint: str, i: int) -> int:
    """The PID of learner i of `run` on `endpoint` (exactly one must exist)."""
    found = learner_pids(run, endpoint, i)
    assert len(found) == 1, found
    return found[0]


def children(pid: int, needle: str = "") -> list[int]:
    """PIDs whose parent is `pid` and whose command line holds `needle`."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid and needle in cmd:  # ppid: field 4
                found.append(int(d.name))
    return found


def child_pid(learner: int, name: str, timeout: float = 60.0) -> int:
    """A learner's child process by its name (`ipe-evaluator`, `ipe-env`). It takes its name once it is
    up, which on a loaded machine can be a while after the learner started it: look again until it has
    one, at most `timeout` s."""
    from proto.waiting import until

    def named() -> list[int]:
        found = []
        for pid in children(learner):
            try:
                if Path(f"/proc/{pid}/comm").read_text().strip() == name:
                    found.append(pid)
            except OSError:
                continue
        return found

    found = until(named, timeout, every=0.1) or []  # polling /proc: there is nothing to block on
    assert len(found) == 1, found
    return found[0]


def evaluator_pid(learner: int, timeout: float = 60.0) -> int:
    """The evaluation process of a learner."""
    return child_pid(learner, "ipe-evaluator", timeout)


def wait_gone(pid: int, timeout: float) -> None:
    """Wait until process `pid` has ended (a pidfd becomes readable then), at most `timeout` s."""
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    try:
        assert select.select([fd], [], [], timeout)[0], f"process {pid} still runs after {timeout:.0f} s"
    finally:
        os.close(fd)


def module(name: str, args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", name, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def finish(p: subprocess.Popen, timeout: float) -> tuple[int, str]:
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, _ = p.communicate()
        raise AssertionError(f"process did not finish within {timeout:.0f} s; output:\n{out[-4000:]}") from None
    return p.returncode, out


def pids_of(run: str, endpoint: str, needle: str) -> list[int]:
    """PIDs whose command line holds `--run <run>`, `--endpoint <endpoint>` (its port is this test's
    alone) and `needle` (e.g. '-m learner')."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [c.decode(errors="replace") for c in cmd if c]
        line = " ".join(args)
        if f"--run {run} " in line + " " and f"--endpoint {endpoint} " in line + " " and needle in line:
            found.append(int(d.name))
    return found


@pytest.fixture
def observer_factory():
    made: list[Observer] = []

    def make(run: str, endpoint: str) -> Observer:
        o = Observer(run, endpoint)
        made.append(o)
        return o

    yield make
    for o in made:
        o.close()


@pytest.fixture
def observed_run(tmp_path, endpoint, observer_factory, procs):
    """Start deploy/local.sh with the cheap SMALL_RUN configuration under tmp_path on this test's
    endpoint, with an Observer on it: ``p, obs = observed_run(run, learners, env_steps, *extra)``."""

    def start(run: str, learners: int, env_steps: int, *extra: str) -> tuple[subprocess.Popen, Observer]:
        p = local_sh(["--learners", str(learners), "--env-steps", str(env_steps), "--run", run,
                      "--endpoint", endpoint, "--run-dir", str(tmp_path), *SMALL_RUN, *extra])
        procs.append(p)
        return p, observer_factory(run, endpoint)

    return start


@pytest.fixture
def procs():
    """Processes started by a test; killed at the end whatever happens."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()


def learn_until(p: subprocess.Popen, curve_csv: Path, target: float, timeout: float) -> list[tuple[int, float]]:
    """A learning check: watch the run's curve.csv (appended as evaluations arrive) until a row's max
    return reaches `target`, then stop the run (Ctrl-C, exit 130: what is left of its budget would only
    confirm it); or until the run ends by itself. The (env_steps, max_return) rows seen."""
    import csv
    import time

    deadline = time.monotonic() + timeout

    def rows() -> list[tuple[int, float]]:
        try:
            with open(curve_csv) as f:
                return [(int(r["env_steps"]), float(r["max_return"])) for r in csv.DictReader(f)]
        except (OSError, KeyError, ValueError):
            return []

    while p.poll() is None:
        if any(ret >= target for _, ret in rows()):
            os.killpg(p.pid, signal.SIGINT)
            code, out = finish(p, timeout=120)
            assert code == 130, out[-3000:]
            return rows()
        if time.monotonic() > deadline:
            os.killpg(p.pid, signal.SIGKILL)
            raise AssertionError(f"no evaluation reached {target} within {timeout:.0f} s: {rows()}")
        time.sleep(0.5)  # polling a file the run appends: nothing to block on
    code, out = finish(p, timeout=60)
    assert code == 0, out[-3000:]
    return rows()


def poll_until(pred: Callable[[], bool], timeout: float, what: str, every: float = 0.1) -> None:
    """Until `pred()` holds, at most `timeout` s: for what only files or /proc show (a grid's folders, a
    run in another network namespace), where there is nothing to block on."""
    import time

    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out after {timeout:.0f} s waiting for {what}"
        time.sleep(every)


def curve_is_continuous(folder, budget: int) -> None:
    """One row per evaluation index, none twice, steps that only grow, the last at the run's steps."""
    import csv
    import json

    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert [int(r["index"]) for r in rows] == list(range(1, len(rows) + 1)), [r["index"] for r in rows]
    steps = [int(r["env_steps"]) for r in rows]
    assert steps == sorted(set(steps)) and steps[-1] == budget, steps
    periods = [json.loads(line)["period"] for line in open(folder / "periods.jsonl")]
    assert periods == sorted(set(periods)), periods


def events(folder, role: str, name: str | None = None) -> list[dict]:
    """The events `role` (chief, replay, launch, learner<i>, slurm) wrote into the run folder, of `name` only
    if given (proto/events.py): what the tests read instead of log lines."""
    from proto.events import read

    return [e for e in read(folder, role) if name is None or e["event"] == name]


def end_of(folder) -> dict:
    """The run's end.json: how it ended, its env steps against the budget, the transitions D holds."""
    import json

    return json.loads((Path(folder) / "end.json").read_text())
