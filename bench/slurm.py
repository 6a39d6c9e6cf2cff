"""How long Slurm's steps take around a run, on the tests' local cluster (tests/slurmcluster.py; needs
root and Debian's slurm-wlm and munge): from sbatch to the first guide, and from a requeue to the first
time step after the resume (with Slurm's own requeue hold cut short, as the tests do, and as it is).

    .venv/bin/python -m bench.slurm [--repeat 3] [--hold]

A small run: InvertedPendulum-v5, 4 learners on n2 and n3, 64-64 networks. Times come from the
processes' own log lines (one-second stamps) and this script's clock.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from slurmcluster import Cluster, missing  # noqa: E402

RUN = ["--env", "InvertedPendulum-v5", "--period", "50", "--t-initial", "50", "--eval-every", "1000",
       "--eval-episodes", "2", "--hidden", "64", "64", "--updates-per-step", "1", "--checkpoint-steps", "200",
       "--snapshot-every", "2", "--learners", "4", "--env-steps", "8000"]


def stamp(log: Path, pattern: str, last: bool = False) -> float | None:
    """The time of day (s since midnight, today) of a log line matching `pattern`."""
    hits = [m for m in re.finditer(r"^(\d\d):(\d\d):(\d\d) .*" + pattern, log.read_text(), re.M)]
    if not hits:
        return None
    h, m, s = (int(x) for x in hits[-1 if last else 0].groups()[:3])
    return h * 3600 + m * 60 + s


def today_s() -> float:
    now = datetime.datetime.now()
    return now.hour * 3600 + now.minute * 60 + now.second + now.microsecond / 1e6


def one(cluster: Cluster, folder: Path, name: str, hold: bool) -> tuple[float, float]:
    t_submit = today_s()
    p = subprocess.run([sys.executable, "-m", "deploy.slurm", "--nodes", "3", "--learners-per-node", "2", *RUN,
                        "--run", name, "--run-dir", str(folder)], cwd=ROOT, env=cluster.env, capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    run = folder / name
    job = json.loads((run / "slurm" / "job.json").read_text())["job"]
    cluster.wait(lambda: (run / "curve.csv").exists() and len((run / "curve.csv").read_text().splitlines()) > 1,
                 300, "the first evaluation")
    first_guide = stamp(run / "chief.log", r"run \S+ started")
    t_requeue = today_s()
    cluster.run("scontrol", "requeue", job)
    cluster.wait(lambda: cluster.job_state(job) == "PENDING", 60, "the job back in the queue")
    if not hold:
        cluster.run("scontrol", "update", f"JobId={job}", "StartTime=now")
    cluster.wait(lambda: all((stamp(run / f"learner{i}.log", r"of run \S+ \(", last=True) or 0) > t_requeue + 1
                             for i in range(4)), 400, "every learner back at its time steps")
    back = max(stamp(run / f"learner{i}.log", r"of run \S+ \(", last=True) or 0 for i in range(4))
    cluster.run("scancel", job, check=False)
    assert first_guide is not None
    return first_guide - t_submit, back - t_requeue


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.slurm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--hold", action="store_true", help="leave Slurm's requeue hold (about 2 min) as it is")
    args = ap.parse_args(argv)
    why = missing()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        cluster = Cluster(Path(tmp) / "cluster")
        cluster.start()
        try:
            got = [one(cluster, Path(tmp), f"bench-{k}", args.hold) for k in range(args.repeat)]
        finally:
            cluster.stop()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"commit {commit}, {args.repeat} runs, requeue hold {'as Slurm has it' if args.hold else 'cut short'}")
    for what, values in (("sbatch to the first guide", [g[0] for g in got]),
                         ("requeue to every learner's first time step after the resume", [g[1] for g in got])):
        print(f"{what}: median {statistics.median(values):.0f} s ({', '.join(f'{v:.0f}' for v in values)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
