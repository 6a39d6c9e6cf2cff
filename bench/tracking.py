"""What `--wandb` adds to a run, side by side: P interleaved pairs of one run (the same seed and flags),
with and without `--wandb` in W&B's offline mode (no network; the run's records go to a local folder
as they would to the server), each run's wall time from deploy/local.sh's start to its exit and the
CPU seconds of all its processes. The host's speed is checked before and after (bench/journal.py's
fixed numpy loop), and a run on a slowed host is flagged.

    .venv/bin/python -m bench.tracking [--pairs 5] [--env-steps 6000]

Needs the `track` extra (pip install -c constraints.txt -e '.[track]').
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from bench.journal import host_speed
from proto.runinfo import commit_of

ROOT = Path(__file__).resolve().parent.parent
RUN = ["--env", "InvertedPendulum-v5", "--learners", "2", "--period", "50", "--t-initial", "100", "--eval-every",
       "1000", "--eval-episodes", "2", "--hidden", "64", "64", "--seed", "0"]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def one_run(folder: Path, name: str, steps: int, tracked: bool, port: int) -> dict:
    cmd = ["bash", str(ROOT / "deploy" / "local.sh"), *RUN, "--env-steps", str(steps), "--run", name,
           "--run-dir", str(folder), "--endpoint", f"tcp/127.0.0.1:{port}",
           *(["--wandb", "ipe-bench"] if tracked else [])]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(folder / "wandb"), "WANDB_SILENT": "true"}
    (folder / "wandb").mkdir(parents=True, exist_ok=True)
    cpu0, t0 = children_cpu(), time.perf_counter()
    with open(folder / f"{name}.out", "w") as log:
        code = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
    wall, cpu = time.perf_counter() - t0, children_cpu() - cpu0
    if code != 0:
        raise SystemExit(f"run {name} exited with {code}: see {folder / (name + '.out')}")
    return {"wall_s": wall, "cpu_s": cpu}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tracking", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--env-steps", type=int, default=6000)
    a = ap.parse_args(argv)
    from experiments.runner import free_port

    speed0 = host_speed()
    rows: dict[str, list[dict]] = {"plain": [], "wandb": []}
    with tempfile.TemporaryDirectory(prefix="ipe-bench-tracking-") as tmp:
        for k in range(a.pairs):
            order = ("plain", "wandb") if k % 2 == 0 else ("wandb", "plain")  # neither always first
            for mode in order:
                rows[mode].append(one_run(Path(tmp), f"{mode}-{k}", a.env_steps, mode == "wandb", free_port()))
    speed1 = host_speed()
    med = {m: {key: statistics.median(r[key] for r in rows[m]) for key in ("wall_s", "cpu_s")} for m in rows}
    print(f"# What --wandb adds to a run (bench/tracking.py, commit {commit_of(ROOT)}, "
          f"{time.strftime('%Y-%m-%d %H:%M')})\n")
    print(f"{a.pairs} interleaved pairs, {' '.join(RUN)} --env-steps {a.env_steps}; W&B offline. Host check "
          f"{speed0:.3f} s before, {speed1:.3f} s after" + (" (slowed: read with care)"
                                                           if max(speed0, speed1) > 1.2 * min(speed0, speed1) else ""))
    print("\n| | plain | --wandb | --wandb − plain | ratio |\n|---|---:|---:|---:|---:|")
    for key, what in (("wall_s", "wall time, s (median)"), ("cpu_s", "CPU of every process, s (median)")):
        p, w = med["plain"][key], med["wandb"][key]
        print(f"| {what} | {p:.1f} | {w:.1f} | {w - p:+.1f} | {w / p:.3f} |")
    for key in ("wall_s", "cpu_s"):
        print(f"\n{key}: plain {[round(r[key], 1) for r in rows['plain']]}, "
              f"wandb {[round(r[key], 1) for r in rows['wandb']]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
