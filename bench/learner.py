"""Learner throughput inside the running system against the same update in a tight loop.

Two measurements, each in its own process so that torch's settings never leak between them:

- `tight_loop`: `TD3.update`, built as the learner builds its algorithm (`build_algorithm`, learner
  0's seeds) with the learner's torch settings, on random mini-batches of the env's shapes, back to
  back; nothing else runs. Each checkout is measured by its own copy of this file.
- `system_run`: `deploy/local.sh` (replay server, chief, N learners, all real, on a loopback
  endpoint of its own), observed over Zenoh: each learner's status carries its update and env-step
  counters; the rate is taken over a window that starts after a warm-up and ends before the run
  is stopped, so process start-up and T_initial are outside it.

Usage: python -m bench.learner tight --env Hopper-v5 --seconds 10    (one JSON line)
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def cpu_ticks() -> list[int]:
    """The machine's CPU time by state, summed over cores, in clock ticks (/proc/stat's cpu line:
    user, nice, system, idle, iowait, irq, softirq, steal, ...)."""
    return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]


def steal_seconds() -> float:
    """CPU time the hypervisor gave to other guests while this one wanted it (/proc/stat, all cores).

    On a shared host this is how another tenant's work shows up inside the VM: the benchmark
    measures it over every window and runs a disturbed repetition again."""
    try:
        f = cpu_ticks()
        return f[7] / os.sysconf("SC_CLK_TCK") if len(f) > 7 else 0.0
    except (OSError, ValueError):
        return 0.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- the tight loop ------------------------------------------------------------------------------
def _tight_setup(args: list[str]):
    """The tight loop's process: the learner's TD3 and torch settings; returns `run(seconds) -> dict`."""
    import torch

    from learner.algorithm import build_algorithm
    from learner.device import configure_torch, resolve_device
    from learner.envs import env_dims, make_env
    from learner.nets import Batch
    from learner.seeds import LearnerSeeds
    from proto import LearnerConfig
    from proto.runtime import parse

    guided = "--guided" in args
    cfg = parse(LearnerConfig, "tight loop", [a for a in args if a != "--guided"])
    configure_torch(cfg.torch_threads)  # the learner's own settings (learner/agent.py)
    device = resolve_device(cfg.device)
    dims = env_dims(make_env(cfg.env))
    obs_dim, act_dim = dims.obs_dim, dims.act_dim
    td3 = build_algorithm(cfg, dims, device, LearnerSeeds.of(cfg.seed, cfg.id).update_noise)
    g = torch.Generator().manual_seed(0)
    b = cfg.batch_size

    def batch() -> Batch:
        return Batch(torch.randn(b, obs_dim, generator=g).to(device),
                     (torch.rand(b, act_dim, generator=g) * 2 - 1).to(device),
                     torch.randn(b, generator=g).to(device), torch.randn(b, obs_dim, generator=g).to(device),
                     (torch.rand(b, generator=g) < 0.01).float().to(device))

    batches = [batch() for _ in range(64)]
    for k in range(100):  # warm-up: allocator, optimiser state
        td3.update(batches[k % 64], cfg.beta_init, guided)

    def run(seconds: float) -> dict:
        n, t0, st0 = 0, time.perf_counter(), steal_seconds()
        while time.perf_counter() - t0 < seconds:
            for _ in range(20):
                td3.update(batches[n % 64], cfg.beta_init, guided)
                n += 1
        if device.type == "cuda":
            torch.cuda.synchronize()
        secs = time.perf_counter() - t0
        return {"updates": n, "seconds": secs, "updates_per_s": n / secs,
                "steal_cores": (steal_seconds() - st0) / secs, "threads": torch.get_num_threads(),
                "device": str(device), "guided": guided}

    return run


def _tight_worker(args: list[str]) -> dict:
    seconds = float(args[args.index("--seconds") + 1]) if "--seconds" in args else 10.0
    k = args.index("--seconds") if "--seconds" in args else len(args)
    return _tight_setup(args[:k] + args[k + 2:])(seconds)


def _tight_serve(args: list[str]) -> None:
    """One window per line of stdin (its length in seconds), one JSON line back; EOF ends it."""
    run = _tight_setup(args)
    print("ready", flush=True)
    for line in sys.stdin:
        print(json.dumps(run(float(line))), flush=True)


class TightLoop:
    """The tight loop in a process that lives across windows, idle (blocked on a pipe) between
    them: windows can alternate with the system's runs minutes apart at most, without paying
    the process's start-up each time. `rate = loop.window(seconds)["updates_per_s"]`."""

    def __init__(self, env: str, guided: bool = False, extra: Sequence[str] = (), root: Path = ROOT,
                 python: str = PY):
        cmd = [python, str(root / "bench" / "learner.py"), "serve", "--env", env, *extra,
               *(["--guided"] if guided else [])]
        self.p = subprocess.Popen(cmd, cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if self._line() != "ready":
            raise RuntimeError("the tight-loop process did not start")

    def _line(self) -> str:
        assert self.p.stdout is not None
        line = self.p.stdout.readline().strip()
        if not line:
            raise RuntimeError(f"the tight-loop process ended ({self.p.wait()})")
        return line

    def window(self, seconds: float) -> dict:
        assert self.p.stdin is not None
        self.p.stdin.write(f"{seconds}\n")
        self.p.stdin.flush()
        return json.loads(self._line())

    def close(self) -> None:
        if self.p.stdin is not None:
            self.p.stdin.close()
        try:
            self.p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()

    def __enter__(self) -> TightLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def tight_loop(env: str, seconds: float, guided: bool, extra: Sequence[str] = (), root: Path = ROOT,
               python: str = PY) -> dict:
    """Updates/s of TD3.update back to back in a fresh process (see module doc)."""
    # That checkout's own copy of this file, in that checkout: its learner is measured as it builds it.
    cmd = [python, str(root / "bench" / "learner.py"), "tight", "--env", env, "--seconds", str(seconds), *extra]
    if guided:
        cmd.append("--guided")
    out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=seconds + 300)
    if out.returncode != 0:
        raise RuntimeError(f"tight loop failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# --- the running system --------------------------------------------------------------------------
@dataclasses.dataclass
class Sample:
    at: float
    updates: int
    env_steps: int
    phase: str
    update_s: float = 0.0


class StatusRecorder:
    """Every learner status of a run, with its arrival time (monotonic)."""

    def __init__(self, run: str, endpoint: str):
        import logging

        from proto import Keys, LearnerStatus, RejectCounter
        from proto.transport import open_session

        self.cond = threading.Condition()
        self.samples: dict[int, list[Sample]] = {}
        self.rejects = RejectCounter(logging.getLogger("bench"))
        self.session = open_session(SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint),
                                    wait_s=120.0)
        self._kind = LearnerStatus
        self.sub = self.session.declare_subscriber(Keys(run).learner_status("*"), self._on)

    def _on(self, sample) -> None:
        st = self.rejects.decode(self._kind, sample.payload.to_bytes(), str(sample.key_expr))
        if st is None:
            return
        with self.cond:
            self.samples.setdefault(st.learner, []).append(
                Sample(time.monotonic(), st.updates, st.env_steps, st.phase, getattr(st, "update_s", 0.0)))
            self.cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.samples), timeout)

    def close(self) -> None:
        from proto.transport import close_session

        self.sub.undeclare()
        close_session(self.session)


def window_rates(samples: dict[int, list[Sample]], start: float, end: float) -> dict:
    """Per-learner updates/s and env steps/s between the first status at or after `start` and the
    last one at or before `end` (arrival times)."""
    per = {}
    for i, rows in samples.items():
        w = [s for s in rows if start <= s.at <= end and s.phase != "done"]
        if len(w) < 2 or w[-1].at - w[0].at <= 0:
            continue
        dt = w[-1].at - w[0].at
        n = w[-1].updates - w[0].updates
        busy = w[-1].update_s - w[0].update_s
        per[i] = {"updates_per_s": n / dt, "env_steps_per_s": (w[-1].env_steps - w[0].env_steps) / dt, "seconds": dt,
                  # how the learner's time splits: the share inside TD3.update, and one update's mean time
                  "update_share": busy / dt, "update_ms": 1e3 * busy / n if n else float("nan")}
    return per


def system_run(learners: int, seconds: float, env: str = "Hopper-v5", extra: Sequence[str] = (),
               warmup_updates: int = 200, start_timeout: float = 300.0, log=print, root: Path = ROOT) -> dict:
    """Start a whole run with deploy/local.sh, measure `seconds` past the warm-up, stop it (Ctrl-C).

    Returns the per-learner rates and their sums. Raises if the run fails or never gets going.
    `root`: the checkout whose deploy/local.sh runs (another commit's, for before/after figures).
    """
    run = f"bench-{os.getpid()}-{learners}-{int(time.monotonic() * 1000) % 100000}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = tempfile.mkdtemp(prefix="ipe-bench-")
    cmd = ["bash", str(root / "deploy" / "local.sh"), "--learners", str(learners), "--env", env,
           "--env-steps", str(10**8), "--run", run, "--endpoint", endpoint, "--run-dir", tmp,
           "--status-period", "0.2", *extra]
    proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    out_lines: list[str] = []
    reader = threading.Thread(target=lambda: out_lines.extend(proc.stdout or []), daemon=True)
    reader.start()
    rec = None
    try:
        rec = StatusRecorder(run, endpoint)
        warm = rec.wait(lambda s: len(s) == learners and all(r[-1].updates >= warmup_updates for r in s.values()),
                        start_timeout)
        if not warm:
            raise RuntimeError(f"the run did not reach {warmup_updates} updates per learner within "
                               f"{start_timeout:.0f} s; its output:\n{''.join(out_lines[-30:])}")
        start, st0 = time.monotonic(), steal_seconds()
        rec.wait(lambda s: False, seconds)  # the measuring window: the run goes on meanwhile
        end, steal = time.monotonic(), steal_seconds() - st0
        if proc.poll() is not None:
            raise RuntimeError(f"the run ended early ({proc.returncode}):\n{''.join(out_lines[-30:])}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # local.sh stops and reaps every process of the run
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        reader.join(timeout=5)
        if rec is not None:
            rec.close()
    per = window_rates(rec.samples, start, end)
    if len(per) != learners:
        raise RuntimeError(f"rates for {len(per)} of {learners} learners only")
    return {"learners": learners, "per_learner": per,
            "updates_per_s": sum(p["updates_per_s"] for p in per.values()),
            "env_steps_per_s": sum(p["env_steps_per_s"] for p in per.values()),
            "seconds": min(p["seconds"] for p in per.values()), "steal_cores": steal / max(end - start, 1e-9),
            "exit_code": proc.returncode}


def completed_run(learners: int, env_steps: int, env: str = "Hopper-v5", extra: Sequence[str] = (),
                  root: Path = ROOT, timeout: float = 3600.0) -> dict:
    """A whole run to the end of its budget; the chief's figure of seconds per 10k environment steps."""
    import re

    run = f"bench-done-{os.getpid()}-{int(time.monotonic() * 1000) % 100000}"
    tmp = tempfile.mkdtemp(prefix="ipe-bench-")
    cmd = ["bash", str(root / "deploy" / "local.sh"), "--learners", str(learners), "--env", env,
           "--env-steps", str(env_steps), "--run", run, "--endpoint", f"tcp/127.0.0.1:{free_port()}",
           "--run-dir", tmp, *extra]
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=timeout)
    wall = time.monotonic() - t0
    m = re.search(r"done: (\d+) of \d+ env steps in ([\d.]+) s \(([\d.]+) s per 10k env steps\)", p.stdout)
    if p.returncode != 0 or m is None:
        raise RuntimeError(f"run failed ({p.returncode}):\n{(p.stdout + p.stderr)[-3000:]}")
    rates = [float(x) for x in re.findall(r"([\d.]+) updates/s since the first update",
                                          "".join(Path(tmp, run, f"learner{i}.log").read_text()
                                                  for i in range(learners)))]
    return {"env_steps": int(m.group(1)), "run_s": float(m.group(2)), "s_per_10k": float(m.group(3)),
            "wall_s": wall, "learner_updates_per_s": rates}


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] in ("tight", "serve"):
        sys.path[0] = os.getcwd()  # the checkout to measure (see tight_loop), not this file's folder
        if sys.argv[1] == "serve":
            _tight_serve(sys.argv[2:])
        else:
            print(json.dumps(_tight_worker(sys.argv[2:])))
    else:
        print(__doc__)
        raise SystemExit(2)
