"""What checkpoints and restarts cost: `python -m bench.faults` writes bench/FAULTS.md.

1. The replay server's snapshot of a full 10^6-transition Hopper-v5 buffer: the fork (the only time
   the server stops inserting and sampling), the child's write, the bytes on disk, the restore.
2. A learner's checkpoint (TD3, the paper's networks, Hopper-v5): the state's capture, its write, bytes.
3. Restarts in a real run (deploy/local.sh, InvertedPendulum-v5, 2 learners): each role killed with
   SIGKILL in turn; the seconds until its liveliness token is back and until the run's next guide.
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from proto import Guide, Keys, RunConfig, checkpoint
from proto.envspec import dims_of
from proto.transport import close_session, open_session, token_present

ROOT = Path(__file__).resolve().parent.parent
RUN = ["--env", "InvertedPendulum-v5", "--period", "50", "--t-initial", "50", "--eval-every", "1000",
       "--eval-episodes", "2", "--hidden", "64", "64", "--status-period", "0.2", "--learners", "2",
       "--checkpoint-steps", "200", "--snapshot-every", "5"]


def _du(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def snapshot_cost(reps: int) -> dict:
    from replay.buffer import RingBuffer
    from replay.snapshot import Snapshots, folder_of, restore

    dims = dims_of("Hopper-v5")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = RunConfig(run="snap", run_dir=tmp, env="Hopper-v5")
        buf = RingBuffer(cfg.capacity, seed=0, obs_dim=dims.obs_dim, act_dim=dims.act_dim)
        buf.rows[:] = np.random.default_rng(0).standard_normal(buf.rows.shape, dtype=np.float32)
        buf.size, buf.inserts = buf.capacity, buf.capacity
        snaps = Snapshots(cfg, buf, 1.0, {0: ("x", 250_000)})
        fork_ms, write_s, restore_s = [], [], []
        for _ in range(reps):
            snaps._fork()
            t0 = time.monotonic()
            assert snaps.child is not None
            _, status = os.waitpid(snaps.child[0], 0)
            assert os.waitstatus_to_exitcode(status) == 0
            write_s.append(time.monotonic() - t0)
            snaps.child = None
            fork_ms.append(1e3 * snaps.last_fork_s)
            again = RingBuffer(cfg.capacity, seed=0, obs_dim=dims.obs_dim, act_dim=dims.act_dim)
            t0 = time.monotonic()
            assert restore(cfg, again, {})
            restore_s.append(time.monotonic() - t0)
        found = checkpoint.find(folder_of(cfg))
        assert found is not None
        return {"transitions": buf.size, "bytes": _du(found), "fork_ms": statistics.median(fork_ms),
                "write_s": statistics.median(write_s), "restore_s": statistics.median(restore_s)}


def _writer(data: bytes):
    return lambda f: f.write(data)


def learner_cost(reps: int) -> dict:
    from learner.algorithm import build_algorithm

    cfg = RunConfig(env="Hopper-v5")
    algo = build_algorithm(cfg, dims_of("Hopper-v5"), torch.device("cpu"), 0)
    capture_s, write_s, size = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(reps):
            t0 = time.perf_counter()
            state = algo.state_dict()
            buf = io.BytesIO()
            torch.save(state, buf)
            data = buf.getvalue()
            t1 = time.perf_counter()
            checkpoint.save(Path(tmp), {"state.pt": _writer(data)}, {"role": "learner"}, cfg.digest())
            capture_s.append(t1 - t0)
            write_s.append(time.perf_counter() - t1)
            size = len(data)
    return {"bytes": size, "capture_s": statistics.median(capture_s), "write_s": statistics.median(write_s)}


def restart_times(port: int) -> list[dict]:
    """Kill each role in turn in a real run; seconds until its token is back and until the next guide."""
    endpoint = f"tcp/127.0.0.1:{port}"
    run = "bench-faults"
    keys = Keys(run)
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.Popen(["bash", str(ROOT / "deploy" / "local.sh"), "--run", run, "--run-dir", tmp,
                              "--endpoint", endpoint, "--env-steps", "40000", *RUN], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        session = open_session(SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint),
                               wait_s=60)
        guides: list[tuple[float, int]] = []
        sub = session.declare_subscriber(keys.guide, lambda s: guides.append(
            (time.monotonic(), Guide.decode(s.payload.to_bytes()).period)))
        out = []
        try:
            victims = (("learner1", keys.alive("learner", 1), 10), ("chief", keys.alive("chief", 0), 25),
                       ("replay", keys.alive("replay", 0), 40))
            for role, token, after in victims:
                deadline = time.monotonic() + 300
                while not guides or guides[-1][1] < after:
                    assert time.monotonic() < deadline and p.poll() is None, "the run stalled or ended"
                    time.sleep(0.1)
                module = "learner" if role.startswith("learner") else role
                pid = _pid(run, module, "--id 1" if module == "learner" else "")
                killed = time.monotonic()
                os.kill(pid, signal.SIGKILL)
                while token_present(session, token, timeout=0.5):
                    time.sleep(0.05)
                while not token_present(session, token, timeout=0.5):
                    assert time.monotonic() < killed + 120, f"{role} did not come back"
                    time.sleep(0.05)
                back = time.monotonic() - killed
                n0 = len([g for g in guides if g[0] < killed])
                while len(guides) <= n0:
                    assert time.monotonic() < killed + 180, f"no guide after {role} came back"
                    time.sleep(0.05)
                out.append({"role": role, "token_back_s": back, "next_guide_s": guides[n0][0] - killed})
        finally:
            sub.undeclare()
            close_session(session)
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=120)
    return out


def _pid(run: str, module: str, needle: str) -> int:
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if f"-m {module} " in cmd and f"--run {run} " in cmd and needle in cmd:
                return int(d.name)
    raise LookupError(f"no {module} process of run {run}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--port", type=int, default=47447)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "FAULTS.md")
    args = ap.parse_args()
    torch.set_num_threads(1)
    snap = snapshot_cost(args.reps)
    learner = learner_cost(args.reps)
    restarts = restart_times(args.port)
    lines = [
        "# Checkpoints and restarts", "",
        f"`python -m bench.faults` on {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}; medians of {args.reps}.", "",
        "| what | bytes | stall of the process | time to write | time to load |", "|---|---|---|---|---|",
        f"| replay snapshot, {snap['transitions']:,} Hopper-v5 transitions | {snap['bytes'] / 2**20:.0f} MiB | "
        f"{snap['fork_ms']:.0f} ms (the fork) | {snap['write_s']:.1f} s (the child, while the server goes on) | "
        f"{snap['restore_s']:.1f} s |",
        f"| learner checkpoint, TD3 400-300, Hopper-v5 | {learner['bytes'] / 2**20:.1f} MiB | "
        f"{1e3 * learner['capture_s']:.0f} ms (capture) | {1e3 * learner['write_s']:.0f} ms | - |", "",
        "Restarts in a real run (deploy/local.sh, InvertedPendulum-v5, 2 learners, SIGKILL; local.sh waits "
        "1 s before the first restart of a process):", "",
        "| killed | its token back after | the run's next guide after |", "|---|---|---|",
        *[f"| {r['role']} | {r['token_back_s']:.1f} s | {r['next_guide_s']:.1f} s |" for r in restarts], "",
    ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
