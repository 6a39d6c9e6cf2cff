"""What Slurm's faults cost a run, on the tests' multi-host cluster (tests/slurmcluster.py: four slurmd in
network namespaces of their own, 2 ms and 0.1% loss on every link; needs root and Debian's slurm-wlm and
munge). From the processes' events (proto/events.py), per repeat:

- a time limit: from Slurm's signal to every learner's stop checkpoint on disk; from the requeue to every
  learner's first time step in the requeued attempt (after Slurm's hold, the cluster's cred_expire: 60 s
  on the test cluster, 120 s by default); the evaluation just before the stop and the first one after;
- a preemption by a job of a higher-priority partition: from the preemption to every process stopped,
  and the time steps the learners took again (their resume point against their stop);
- sbatch to the first time step.

    .venv/bin/python -m bench.slurm [--repeat 3]

A small run: InvertedPendulum-v5, 2 learners on two nodes, 64-64 networks, 1 update a time step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from slurmcluster import Cluster, missing  # noqa: E402

from proto.events import read  # noqa: E402
from proto.runinfo import commit_of  # noqa: E402

RUN = ["--env", "InvertedPendulum-v5", "--period", "50", "--t-initial", "50", "--eval-every", "1000",
       "--eval-episodes", "2", "--hidden", "64", "64", "--updates-per-step", "1", "--checkpoint-steps", "100000",
       "--learners", "2", "--env-steps", "1000000", "--nodes", "3", "--learners-per-node", "1",
       "--cpus-per-learner", "1", "--max-requeues", "5"]
N = 2


def _ev(run: Path, role: str, name: str) -> list[dict]:
    return [e for e in read(run, role) if e["event"] == name]


def _rows(run: Path) -> list[str]:
    try:
        return (run / "curve.csv").read_text().splitlines()[1:]
    except OSError:
        return []


def _released(cluster: Cluster, job: str) -> None:
    """More time for the requeued job; it starts when Slurm's hold after a requeue ends (the cluster's
    cred_expire): a hold cut short can start it on nodes that still refuse its revoked credential."""
    cluster.wait(lambda: cluster.job_state(job) == "PENDING", 120, "the requeued job")
    cluster.run("scontrol", "update", f"JobId={job}", "TimeLimit=15")


def _running(run: Path, k: int) -> bool:
    return all(len(_ev(run, f"learner{i}", "running")) >= k for i in range(N))


def one(cluster: Cluster, folder: Path, name: str) -> dict:
    t0 = time.time()
    p = cluster.run(sys.executable, "-m", "deploy.slurm", *RUN, "--time", "00:02:00", "--signal-before", "60",
                    "--run", name, "--run-dir", str(folder), cwd=ROOT, check=False)
    assert p.returncode == 0, p.stderr
    run = folder / name
    job = json.loads((run / "slurm" / "job.json").read_text())["job"]
    cluster.wait(lambda: _running(run, 1), 300, "the first time steps")
    first_step = max(_ev(run, f"learner{i}", "running")[0]["at"] for i in range(N)) - t0
    # The time limit.
    cluster.wait(lambda: _ev(run, "slurm", "requeued"), 300, "the time limit's requeue")
    signal_at = _ev(run, "slurm", "time_limit")[0]["at"]
    stop_t = {i: _ev(run, f"learner{i}", "stopped")[0]["t"] for i in range(N)}
    saved = max(e["at"] for i in range(N) for e in _ev(run, f"learner{i}", "checkpoint") if e["t"] == stop_t[i])
    before = len(_rows(run))
    _released(cluster, job)
    cluster.wait(lambda: _running(run, 2), 300, "the requeued attempt's first time steps")
    requeued_at = _ev(run, "slurm", "requeued")[0]["at"]
    back = max(_ev(run, f"learner{i}", "running")[1]["at"] for i in range(N)) - requeued_at
    cluster.wait(lambda: len(_rows(run)) > before, 300, "an evaluation after the requeue")
    rows = _rows(run)
    # A preemption.
    node = [e for e in read(run, "slurm") if e["event"] == "job_started"][-1]["placed"]["0"]
    cluster.run("sbatch", "-p", "urgent", "-w", node, "-N1", "--exclusive", "--wrap", "sleep 1", "-o", "/dev/null")
    cluster.wait(lambda: len(_ev(run, "slurm", "stopped")) >= 2, 300, "the preempted attempt stopped")
    preempted = _ev(run, "slurm", "preempted")[0]["at"]
    stopped = _ev(run, "slurm", "stopped")[1]["at"]
    stop2 = {i: _ev(run, f"learner{i}", "stopped")[1]["t"] for i in range(N)}
    _released(cluster, job)
    cluster.wait(lambda: _running(run, 3), 300, "the attempt after the preemption")
    resumed = {i: _ev(run, f"learner{i}", "resumed")[1]["t"] for i in range(N)}
    cluster.run("scancel", job, check=False)
    cluster.wait(lambda: cluster.job_state(job) is None, 300, "the job's end")
    return {"first_step_s": first_step, "signal_to_checkpoints_s": saved - signal_at, "requeue_to_steps_s": back,
            "eval_before": rows[before - 1].split(",")[2], "eval_after": rows[before].split(",")[2],
            "preemption_to_stopped_s": stopped - preempted,
            "steps_redone": sum(stop2[i] - resumed[i] for i in range(N))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.slurm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    why = missing()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        cluster = Cluster(Path(tmp) / "cluster")
        cluster.start()
        try:
            got = [one(cluster, Path(tmp), f"bench-{k}") for k in range(args.repeat)]
        finally:
            cluster.stop()
    print(f"commit {commit_of()[:12]}, {args.repeat} runs on the multi-host test cluster")
    for key, what in (("first_step_s", "sbatch to every learner's first time step (s)"),
                      ("signal_to_checkpoints_s", "time-limit signal to every learner's stop checkpoint (s)"),
                      ("requeue_to_steps_s", "requeue to every learner's first time step after it (s, hold included)"),
                      ("preemption_to_stopped_s", "preemption to every process stopped (s)"),
                      ("steps_redone", "time steps taken again after a preemption (all learners)")):
        values = [g[key] for g in got]
        print(f"{what}: median {statistics.median(values):.2f} ({', '.join(f'{v:.2f}' for v in values)})")
    print("evaluation just before the time-limit stop -> the first after the requeue: "
          + ", ".join(f"{g['eval_before']} -> {g['eval_after']}" for g in got))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
