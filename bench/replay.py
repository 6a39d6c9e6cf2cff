"""Replay-server benchmark: the real server process (`python -m replay`), measured over loopback Zenoh
from separate client processes (bench/replay_client.py).

* inserts/s: one client publishes real Transitions on the learners' keys (congestion control BLOCK,
  nothing may be dropped) as fast as it can; the rate is what the server counts (its ReplayStatus);
* sampling: C light clients (each its own process and Zenoh session) send SampleRequests of one
  mini-batch of B on a pre-filled buffer, in two load modes: *paced* (each client at a fixed rate,
  as a learner that asks for one batch per update) and *saturating* (closed loop: the next request
  as soon as the reply is in); per configuration, mini-batches/s over all clients and the p50/p99
  request latency, and the CPU the server, the clients and everything else on the machine used;
* floor: the same clients against a minimal queryable that answers pre-encoded replies of the same
  shape (`replay_client.py --role floor`): what Zenoh and this machine cost whatever the server does;
* memory: the server's resident memory with 10^6 Ant-v5 transitions inserted through Zenoh, against
  the bytes of the buffer's arrays.

Every process started here is stopped in `finally` (SIGTERM, then SIGKILL); the clients also exit
when their stdin closes, i.e. when this process is gone.

    python -m bench.replay [--quick] [--rate 150] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import zenoh

from bench.learner import cpu_ticks, free_port
from proto import SCHEMA_VERSION, Keys, ReplayStatus
from proto.transport import close_session, open_session, wait_alive

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
LEARNERS = 4  # learner ids the inserting client publishes as (transitions/0..3)
# (obs_dim, act_dim) as gymnasium reports them: Hopper-v5 (11,) (3,); Ant-v5 (105,) (8,).
SHAPES = {"Hopper-v5": (11, 3), "Ant-v5": (105, 8)}
BATCH_SIZES = (100, 256)
MODES = ("paced", "saturating")
STATUS_PERIOD_S = 0.1  # finer than a run's 0.5 s: the insert rate is read off the status
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
DISTURBED_CORES = 0.1  # a window in which other processes used more CPU than this is run again
MAX_TRIES = 3
# Memory: transitions published at a time, each batch once the server has counted the previous one.
# A learner publishes far slower than the server inserts; a flood would measure the server's queue.
MEMORY_CHUNK = 20_000
TICK = os.sysconf("SC_CLK_TCK")

Log = Callable[[str], Any]



def rss_bytes(pid: int, field: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise LookupError(f"{field} not in /proc/{pid}/status")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def machine_busy_seconds() -> float:
    """CPU time the whole machine spent busy (user, nice, system, irq, softirq), summed over cores."""
    f = cpu_ticks()
    return (f[0] + f[1] + f[2] + f[5] + f[6]) / TICK


def stop_process(p: subprocess.Popen, timeout: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM (the replay server then closes its session cleanly), SIGKILL if it does not end."""
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout)


def log_tail(path: Path) -> str:
    try:
        return path.read_text()[-2000:]
    except OSError:
        return "?"


class Client:
    """One bench/replay_client.py process, driven by JSON lines on its stdin and stdout."""

    def __init__(self, procs: list[subprocess.Popen], logdir: Path, name: str, args: list[str], root: Path = ROOT):
        """`root`: the source tree it runs from (bench/cost.py runs an earlier commit's beside this one)."""
        self.name = name
        self.log_path = logdir / f"{name}.log"
        with open(self.log_path, "w") as err:
            self.p = subprocess.Popen([PY, "-m", "bench.replay_client", *args], cwd=root, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1)
        procs.append(self.p)
        self.lines: queue.Queue = queue.Queue()
        # A reader thread drains stdout so that a long answer never blocks the client on a full pipe.
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)  # the process closed stdout: it has ended

    def send(self, obj: dict) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(json.dumps(obj) + "\n")
        self.p.stdin.flush()

    def recv(self, timeout: float) -> dict:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError(f"{self.name}: no answer within {timeout:.0f} s; log: {log_tail(self.log_path)}") \
                from None
        if line is None:
            self.p.wait(STOP_TIMEOUT_S)
            raise RuntimeError(f"{self.name} exited with code {self.p.returncode}; log: {log_tail(self.log_path)}")
        return json.loads(line)

    def quit(self) -> None:
        """Ask the process to close its session and exit (it also exits when its stdin closes)."""
        assert self.p.stdin is not None
        try:
            if self.p.poll() is None:
                self.send({"cmd": "quit"})
            self.p.stdin.close()
        except OSError:
            pass

    def finish(self) -> None:
        try:
            self.p.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            stop_process(self.p)


def status_of_any_version(payload: bytes) -> ReplayStatus | None:
    """A replay server's status, of this protocol version or of an earlier commit's (`bench.cost --before`
    runs an older server: its status has the same fields under another `v`)."""
    try:
        return ReplayStatus.decode(payload)
    except ValueError:
        pass
    import msgpack

    try:
        body = msgpack.unpackb(payload, raw=False)
        known = set(ReplayStatus.__struct_fields__) | {"kind"}
        body = {k: v for k, v in body.items() if k in known} | {"v": SCHEMA_VERSION}
        return ReplayStatus.decode(msgpack.packb(body, use_bin_type=True))
    except (ValueError, TypeError, AttributeError):
        return None


class Server:
    """A real replay-server process on its own port, plus this process's client session watching it."""

    def __init__(self, procs: list[subprocess.Popen], logdir: Path, env: str, capacity: int,
                 extra: list[str] | None = None, root: Path = ROOT):
        """`extra`: more of the server's flags (bench/journal.py: --run-dir, --no-journal); `root`: the
        source tree it runs from."""
        self.run = f"bench-replay-{os.getpid()}-{env.split('-')[0].lower()}"
        self.keys = Keys(self.run)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log_path = logdir / f"server-{self.run}.log"
        with open(self.log_path, "w") as err:
            self.p = subprocess.Popen(
                [PY, "-m", "replay", "--run", self.run, "--endpoint", self.endpoint, "--learners", str(LEARNERS),
                 "--env", env, "--capacity", str(capacity), "--status-period", str(STATUS_PERIOD_S),
                 # No chief runs here: a server that waits --peer-timeout (60 s) for one stops, and filling
                 # the 10^6 transitions of the memory row takes longer than that on a slow machine.
                 "--peer-timeout", "86400", *(extra or [])],
                cwd=root, stdin=subprocess.DEVNULL, stdout=err, stderr=subprocess.STDOUT)
        procs.append(self.p)
        self.pid = self.p.pid
        self.cond = threading.Condition()
        self.status: ReplayStatus | None = None
        self.status_at = 0.0  # wall-clock time the last status arrived
        cfg = SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=self.endpoint)
        self.session = open_session(cfg, wait_s=START_TIMEOUT_S)
        try:
            self.sub = self.session.declare_subscriber(self.keys.replay_status, self._on_status)
            if not wait_alive(self.session, self.keys.alive("replay", 0), START_TIMEOUT_S):
                raise RuntimeError(f"the replay server did not come up; log: {log_tail(self.log_path)}")
            self.wait_status(lambda s: True, START_TIMEOUT_S, "a first replay status")
        except BaseException:
            close_session(self.session)
            raise

    def _on_status(self, sample: zenoh.Sample) -> None:
        st = status_of_any_version(sample.payload.to_bytes())
        if st is None:
            return
        with self.cond:
            self.status, self.status_at = st, time.time()
            self.cond.notify_all()

    def wait_status(self, pred: Callable[[ReplayStatus], bool], timeout: float, what: str) -> ReplayStatus:
        with self.cond:
            if not self.cond.wait_for(lambda: self.status is not None and pred(self.status), timeout):
                raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}; "
                                   f"log: {log_tail(self.log_path)}")
            assert self.status is not None
            return self.status

    def wait_inserts(self, target: int, stall_s: float) -> tuple[ReplayStatus, float]:
        """Wait until the server has counted `target` inserts, or they stopped growing for `stall_s`:
        (the status, the wall-clock time it arrived)."""
        while True:
            with self.cond:
                assert self.status is not None
                before = self.status.inserts

                def progress(before: int = before) -> bool:
                    return self.status is not None and (self.status.inserts >= target or self.status.inserts > before)

                moved = self.cond.wait_for(progress, stall_s)
                st, at = self.status, self.status_at
            if st.inserts >= target or not moved:
                return st, at
            if self.p.poll() is not None:
                raise RuntimeError(f"the replay server exited with code {self.p.returncode}; "
                                   f"log: {log_tail(self.log_path)}")

    def client_args(self) -> list[str]:
        return ["--endpoint", self.endpoint, "--run", self.run]

    def close(self) -> None:
        self.sub.undeclare()
        close_session(self.session)
        stop_process(self.p)


class Floor:
    """The floor's minimal queryable (replay_client.py --role floor) in place of the replay server."""

    def __init__(self, procs: list[subprocess.Popen], logdir: Path, env: str, role: str = "floor"):
        """`role`: "floor" (the bare queryable) or "bare-sub" (a bare subscriber on the transitions' keys)."""
        self.run = f"bench-{role}-{os.getpid()}-{env.split('-')[0].lower()}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        obs_dim, act_dim = SHAPES[env]
        self.proc = Client(procs, logdir, f"{role}-{env}", ["--role", role, *self.client_args(),
                                                            "--obs-dim", str(obs_dim), "--act-dim", str(act_dim)])
        self.proc.recv(START_TIMEOUT_S)
        self.pid = self.proc.p.pid

    def client_args(self) -> list[str]:
        return ["--endpoint", self.endpoint, "--run", self.run]

    def close(self) -> None:
        self.proc.quit()
        self.proc.finish()


def measure_inserts(server: Server, inserter: Client, env: str, count: int, chunk: int = 0) -> dict:
    """Publish `count` transitions, all at once or in chunks of `chunk`, each sent once the server has
    counted the previous ones: the server's queue then never holds more than a chunk (a flood leaves
    the queue's peak in the server's resident memory)."""
    base = server.wait_status(lambda s: True, 5.0, "a replay status").inserts
    sent = 0
    t_first = None
    st, at = server.status, 0.0
    while sent < count:
        n = min(count - sent, chunk or count)
        inserter.send({"cmd": "insert", "count": n})
        ans = inserter.recv(timeout=600.0)
        t_first = ans["t_first"] if t_first is None else t_first
        sent += ans["sent"]
        # The client's puts are done; the server may still be working through its queue.
        st, at = server.wait_inserts(base + sent, stall_s=5.0)
        if st.inserts < base + sent:
            break  # they stopped arriving: lost
    assert st is not None and t_first is not None
    got = st.inserts - base
    obs_dim, act_dim = SHAPES[env]
    return {"env": env, "obs_dim": obs_dim, "act_dim": act_dim, "sent": sent,
            "inserts_per_s": got / max(at - t_first, 1e-9), "lost": sent - got,
            "rejected": sum(st.rejected.values())}


def insert(server: Server, procs: list[subprocess.Popen], logdir: Path, env: str, count: int,
           chunk: int = 0) -> dict:
    """Insert `count` transitions from a fresh inserting client; the measured row."""
    obs_dim, act_dim = SHAPES[env]
    inserter = Client(procs, logdir, f"insert-{server.run}", [
        "--role", "insert", *server.client_args(), "--learners", str(LEARNERS), "--obs-dim", str(obs_dim),
        "--act-dim", str(act_dim)])
    try:
        inserter.recv(START_TIMEOUT_S)
        return measure_inserts(server, inserter, env, count, chunk)
    finally:
        inserter.quit()
        inserter.finish()


def measure_sampling(target: Server | Floor, clients: list[Client], env: str, batch_size: int, mode: str,
                     rate: float, duration: float, warmup: float) -> dict:
    # Every client is connected and idle on its stdin: one start time for all makes the windows overlap.
    start = time.time() + 0.2
    for c in clients:
        c.send({"cmd": "sample", "batch_size": batch_size, "mode": mode, "rate": rate, "start": start,
                "warmup": warmup, "duration": duration})
    # CPU time over the measured window: read at its start and end (timing a measurement, not
    # synchronising anything: the results below are waited for).
    pids = [target.pid] + [c.p.pid for c in clients]

    def cpu() -> tuple[float, float, float, float]:
        per = [cpu_seconds(pid) for pid in pids]
        return per[0], sum(per[1:]), machine_busy_seconds(), time.monotonic()

    time.sleep(max(0.0, start + warmup - time.time()))
    cpu0 = cpu()
    time.sleep(max(0.0, start + warmup + duration - time.time()))
    cpu1 = cpu()
    results = [c.recv(timeout=60.0) for c in clients]
    lat = np.concatenate([np.asarray(r["latencies_ms"], dtype=np.float64) for r in results])
    n = int(lat.size)
    el = cpu1[3] - cpu0[3]
    server_cpu, clients_cpu, busy = ((b - a) / el for a, b in zip(cpu0[:3], cpu1[:3], strict=True))
    return {"env": env, "batch_size": batch_size, "clients": len(clients), "mode": mode,
            "batches_per_s": n / duration,
            "p50_ms": float(np.percentile(lat, 50)) if n else float("nan"),
            "p99_ms": float(np.percentile(lat, 99)) if n else float("nan"),
            "requests": sum(r["requests"] for r in results), "errors": sum(r["errors"] for r in results),
            "first_error": next((r["first_error"] for r in results if r.get("first_error")), ""),
            "server_cpu": server_cpu, "clients_cpu": clients_cpu,
            "other_cpu": max(0.0, busy - server_cpu - clients_cpu)}


@dataclass
class Plan:
    """What the sampling part runs."""

    rate: float
    client_counts: tuple[int, ...]
    warmup: float
    duration: float
    retries: int
    """Windows that may be run again, in all, because other processes disturbed them."""


def sampling_grid(target: Server | Floor, procs: list[subprocess.Popen], logdir: Path, env: str, plan: Plan,
                  log: Log) -> list[dict]:
    """Every (clients, B, mode) window against `target`, growing one pool of sampling clients."""
    clients: list[Client] = []
    rows = []
    try:
        for c in plan.client_counts:
            new = [Client(procs, logdir, f"sample-{target.run}-{k}", ["--role", "sample", *target.client_args(),
                                                                      "--id", str(k % LEARNERS)])
                   for k in range(len(clients), c)]
            clients += new
            for cl in new:  # each has had one reply: all are connected before the window starts
                cl.recv(START_TIMEOUT_S)
            for b in BATCH_SIZES:
                for mode in MODES:
                    row = measure_sampling(target, clients, env, b, mode, plan.rate, plan.duration, plan.warmup)
                    row["tries"] = 1
                    # On a shared machine someone else's work can land in a window: run it again (a
                    # few times, within the plan's budget) and keep the least disturbed one.
                    while row["other_cpu"] > DISTURBED_CORES and plan.retries > 0 and row["tries"] < MAX_TRIES:
                        log(f"  (other processes used {row['other_cpu']:.2f} cores: once more)")
                        plan.retries -= 1
                        again = measure_sampling(target, clients, env, b, mode, plan.rate, plan.duration,
                                                 plan.warmup)
                        again["tries"] = row["tries"] + 1
                        row = again if again["other_cpu"] < row["other_cpu"] else {**row, "tries": again["tries"]}
                    rows.append(row)
                    errors = f", {row['errors']} errors: {row['first_error']}" if row["errors"] else ""
                    log(f"  {'floor ' if isinstance(target, Floor) else ''}{env} B={b} C={c} {mode}: "
                        f"{row['batches_per_s']:,.0f} batches/s, p50 {row['p50_ms']:.2f} ms, "
                        f"p99 {row['p99_ms']:.2f} ms (cores: server {row['server_cpu']:.2f}, clients "
                        f"{row['clients_cpu']:.2f}, other {row['other_cpu']:.2f}){errors}")
        return rows
    finally:
        for cl in clients:
            cl.quit()
        for cl in clients:
            cl.finish()


def bench_env(procs: list[subprocess.Popen], logdir: Path, env: str, prefill: int, plan: Plan,
              log: Log) -> tuple[dict, list[dict]]:
    """Inserts/s on a fresh server (which also pre-fills its buffer), then every sampling configuration."""
    server = Server(procs, logdir, env, capacity=max(prefill, 1))
    try:
        ins = insert(server, procs, logdir, env, prefill)
        log(f"  {env}: {ins['inserts_per_s']:,.0f} inserts/s ({ins['sent']} sent, {ins['lost']} lost)")
        return ins, sampling_grid(server, procs, logdir, env, plan, log)
    finally:
        server.close()


def bench_floor(procs: list[subprocess.Popen], logdir: Path, env: str, plan: Plan, log: Log) -> list[dict]:
    floor = Floor(procs, logdir, env)
    try:
        return sampling_grid(floor, procs, logdir, env, plan, log)
    finally:
        floor.close()


def bench_memory(procs: list[subprocess.Popen], logdir: Path, transitions: int, log: Log) -> dict:
    env = "Ant-v5"
    obs_dim, act_dim = SHAPES[env]
    server = Server(procs, logdir, env, capacity=transitions)
    try:
        rss_empty = rss_bytes(server.pid)
        ins = insert(server, procs, logdir, env, transitions, chunk=MEMORY_CHUNK)
        rss = rss_bytes(server.pid)
        # What the buffer stores per transition: obs, next_obs, action, reward, terminated, float32 each.
        data = transitions * (2 * obs_dim + act_dim + 2) * 4
        log(f"  memory: {transitions} {env} transitions, RSS {rss / 2**20:,.0f} MiB for {data / 2**20:,.0f} MiB "
            f"of data ({ins['inserts_per_s']:,.0f} inserts/s, {ins['lost']} lost)")
        return {"transitions": transitions, "env": env, "rss_bytes": rss, "rss_empty_bytes": rss_empty,
                "data_bytes": data, "ratio": rss / data, "rss_peak_bytes": rss_bytes(server.pid, "VmHWM"),
                "inserts_per_s": ins["inserts_per_s"], "lost": ins["lost"]}
    finally:
        server.close()


def run_replay_bench(quick: bool, rate: float = 150.0, log=print) -> dict:
    """Run the whole replay benchmark; `quick`: a tiny configuration with every row type (< ~1 min)."""
    floor_envs: tuple[str, ...]
    if quick:  # every row type, the floor on one env only, no window run twice
        prefill, memory_n, floor_envs = 3_000, 3_000, ("Hopper-v5",)
        plan = Plan(rate, (1, 4), warmup=0.1, duration=0.5, retries=0)
    else:
        prefill, memory_n, floor_envs = 100_000, 1_000_000, tuple(SHAPES)
        plan = Plan(rate, (1, 4, 16, 32), warmup=0.5, duration=4.0, retries=24)
    counts, duration, warmup = plan.client_counts, plan.duration, plan.warmup
    procs: list[subprocess.Popen] = []
    result: dict = {"inserts": [], "sampling": [], "floor": [], "memory": {}, "rate": rate, "duration_s": duration,
                    "warmup_s": warmup}
    t0 = time.monotonic()
    # SIGTERM ends the benchmark through `finally` as Ctrl-C does, so that no process is left behind.
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
            logdir = Path(tmp)
            for env in SHAPES:
                log(f"replay bench: {env}, buffer {prefill:,}, clients {counts}, {duration:g} s windows")
                ins, rows = bench_env(procs, logdir, env, prefill, plan, log)
                result["inserts"].append(ins)
                result["sampling"] += rows
            log(f"replay bench: floor (minimal queryable), clients {counts}")
            for env in floor_envs:
                result["floor"] += bench_floor(procs, logdir, env, plan, log)
            log(f"replay bench: memory, {memory_n:,} Ant-v5 transitions")
            result["memory"] = bench_memory(procs, logdir, memory_n, log)
    finally:
        for p in procs:
            stop_process(p)
        if main_thread:
            signal.signal(signal.SIGTERM, old)
    result["elapsed_s"] = time.monotonic() - t0
    return result


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _sampling_table(rows: list[dict]) -> list[str]:
    out = ["| mode | env | B | clients | mini-batches/s | p50 ms | p99 ms | requests | server cores | client cores "
           "| other cores |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    envs = list(SHAPES)
    for r in sorted(rows, key=lambda r: (MODES.index(r["mode"]), envs.index(r["env"]) if r["env"] in envs else 99,
                                         r["batch_size"], r["clients"])):
        err = f" ({r['errors']} errors)" if r.get("errors") else ""
        out.append(f"| {r['mode']} | {r['env']} | {r['batch_size']} | {r['clients']} | {r['batches_per_s']:,.0f} | "
                   f"{r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['requests']:,}{err} | {r.get('server_cpu', 0):.2f} | "
                   f"{r.get('clients_cpu', 0):.2f} | {r.get('other_cpu', 0):.2f} |")
    return out


def replay_markdown(result: dict) -> str:
    out = ["### Replay server: inserts", "",
           f"One client process publishes real Transitions (congestion control BLOCK) on {LEARNERS} learners' keys "
           "as fast as it can; inserts/s as the server counts them; lost = sent - counted.", "",
           "| env | obs | act | sent | inserts/s | lost |", "|---|---:|---:|---:|---:|---:|"]
    for r in result["inserts"]:
        out.append(f"| {r['env']} | {r['obs_dim']} | {r['act_dim']} | {r['sent']:,} | {r['inserts_per_s']:,.0f} "
                   f"| {r['lost']} |")
    rate = result.get("rate", 150.0)
    out += ["", "### Replay server: sampling", "",
            f"- **paced**: each client sends one request (one mini-batch of B) every 1/{rate:g} s, one in flight, as "
            "a learner asking for a batch per update (a late reply delays its next request).",
            "- **saturating**: closed loop, each client sends its next request as soon as the reply is in: the most "
            "the server sustains.",
            f"- Each client is its own process and Zenoh session. After a {result.get('warmup_s', 0):g} s warm-up, "
            f"a {result.get('duration_s', 0):g} s window: latency runs from the query to the reply's bytes in the "
            "client, mini-batches/s are summed over the clients, cores are the CPU used in the window by the server, "
            "by all clients, and by anything else on the machine (other people's work disturbs the figures: a "
            f"window with other cores > {DISTURBED_CORES:g} is run again, up to {MAX_TRIES} times within a budget, "
            "and the least disturbed one kept).", ""]
    out += _sampling_table(result["sampling"])
    if result.get("floor"):
        out += ["", "### Floor: the same clients against a minimal queryable", "",
                "A Zenoh router configured like the replay server whose worker thread answers every request with a "
                "pre-encoded SampleReply of the same shape (no buffer, no sampling, no encoding): what Zenoh and "
                "this machine cost whatever the server does.", ""]
        out += _sampling_table(result["floor"])
    m = result["memory"]
    if m:
        mib = 2 ** 20
        out += ["", "### Replay server: memory", "",
                f"Resident memory (VmRSS) of the server with {m['transitions']:,} {m['env']} transitions inserted "
                "through Zenoh, against the bytes of its arrays (obs, next_obs, action, reward, terminated; float32).",
                "",
                "| transitions | env | RSS empty MiB | RSS MiB | data MiB | RSS / data | (RSS - empty) / data |",
                "|---:|---|---:|---:|---:|---:|---:|",
                f"| {m['transitions']:,} | {m['env']} | {m['rss_empty_bytes'] / mib:,.0f} "
                f"| {m['rss_bytes'] / mib:,.0f} | {m['data_bytes'] / mib:,.0f} | {m['ratio']:.2f} | "
                f"{(m['rss_bytes'] - m['rss_empty_bytes']) / m['data_bytes']:.2f} |"]
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description="Replay-server benchmark (inserts, sampling, memory).")
    ap.add_argument("--quick", action="store_true", help="tiny configuration, under a minute")
    ap.add_argument("--rate", type=float, default=150.0, help="paced mode: requests/s per client")
    ap.add_argument("--json", help="also write the raw result to this file")
    a = ap.parse_args()
    res = run_replay_bench(a.quick, a.rate, log=lambda s: print(s, file=sys.stderr, flush=True))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    print(replay_markdown(res))
    print(f"({res['elapsed_s']:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
