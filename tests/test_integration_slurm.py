"""Runs on a real Slurm cluster (tests/slurmcluster.py: munged, slurmctld and slurmd n1, n2, n3 on this
machine): a run over three nodes requeued mid-run, a node lost mid-run, a grid through
`experiments run --slurm` with a job cancelled and submitted again, and bad input. Skipped, saying why,
where Slurm cannot be installed."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest
from conftest import PY, ROOT, SMALL_RUN, child_pid, curve_is_continuous, poll_until
from slurmcluster import Cluster, missing

pytestmark = pytest.mark.slow  # real runs: left out of the quick loop (pytest -m "not slow")
CHECKPOINTS = ["--checkpoint-steps", "200", "--snapshot-every", "2"]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    why = missing()
    if why:
        pytest.skip(why)
    c = Cluster(tmp_path_factory.mktemp("slurm"))
    try:
        c.start()
        yield c
    finally:
        c.stop()


def ipe_slurm(cluster: Cluster, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "deploy.slurm", *args], cwd=ROOT, env=env or cluster.env,
                          capture_output=True, text=True, timeout=120)


def job_of(folder) -> str:
    return json.loads((folder / "slurm" / "job.json").read_text())["job"]


def rows(folder) -> int:
    curve = folder / "curve.csv"
    return len(curve.read_text().splitlines()) - 1 if curve.exists() else 0


def _pids(run: str, *needles: str) -> list[int]:
    """The PIDs whose command line holds `--run <run>` and each of `needles`, srun's own steps aside (the
    nodes are this machine's processes)."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                args = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            line = b" ".join(args).decode(errors="replace")
            if not args[0].endswith(b"srun") and f"--run {run} " in line and all(n in line for n in needles):
                found.append(int(d.name))
    return found


def _checkpointed(folder, learner: int) -> int:
    """The t of learner `learner`'s checkpoint in the run folder, or -1 before its first."""
    try:
        return int(json.loads((folder / "checkpoints" / f"learner{learner}" / "complete.json").read_text())["t"])
    except (OSError, ValueError, KeyError):
        return -1


def node_of_log(folder, name: str) -> str:
    found = re.findall(r"on Slurm node (n\d)", (folder / f"{name}.log").read_text())
    assert found, name
    return found[-1]


def finished(cluster: Cluster, folder, job: str, timeout: float) -> dict:
    """Wait for the job to leave the queue; its exit.json."""
    cluster.wait(lambda: cluster.job_state(job) in (None, "COMPLETED", "FAILED", "CANCELLED"), timeout,
                 f"job {job} to end", every=0.5)
    cluster.wait(lambda: (folder / "slurm" / "exit.json").is_file(), 30, "its exit.json")
    return json.loads((folder / "slurm" / "exit.json").read_text())


def done_steps(folder) -> int:
    return int(re.findall(r"done: (\d+) of", (folder / "chief.out").read_text())[-1])


def test_a_run_over_three_nodes_is_requeued_mid_run_and_goes_on_from_its_checkpoints(tmp_path, cluster):
    run, budget = "sl-requeue", 8000
    # Learners act in env processes, as on a cluster's nodes (--env-process auto, two cores a learner).
    p = ipe_slurm(cluster, "--nodes", "3", "--learners-per-node", "2", "--learners", "4", "--env-steps", str(budget),
                  "--run", run, "--run-dir", str(tmp_path), *SMALL_RUN, *CHECKPOINTS, "--env-process", "on")
    assert p.returncode == 0, p.stderr
    folder = tmp_path / run
    job = job_of(folder)
    poll_until(lambda: rows(folder) >= 1, 240, "the first evaluation", every=0.5)
    # Preemption: Slurm stops every process (each checkpoints on SIGTERM; the env processes get it too,
    # and a step one of them had not answered is taken again) and queues the job again; the requeued job
    # goes on from the checkpoints in the same run folder.
    cluster.run("scontrol", "requeue", job)
    cluster.wait(lambda: cluster.job_state(job) == "PENDING", 60, "the job back in the queue")
    cluster.run("scontrol", "update", f"JobId={job}", "StartTime=now")  # no 2-minute requeue delay here
    ended = finished(cluster, folder, job, 400)
    assert ended["exit"] == 0 and ended["restart"] == 1, ended
    assert (folder / "complete.json").is_file()
    # Replay server and chief on n1, learners 0-1 on n2 and 2-3 on n3 (each process logs its node).
    assert [node_of_log(folder, n) for n in ("replay", "chief", "learner0", "learner1", "learner2", "learner3")] == \
        ["n1", "n1", "n2", "n2", "n3", "n3"]
    out = (folder / "slurm" / f"job-{job}.out").read_text()
    assert out.count("going on from the run's checkpoints") == 1, out[-3000:]
    # The budget spent once, every evaluation index once, and D holds every step.
    done = done_steps(folder)
    assert budget <= done < budget + 4, done
    curve_is_continuous(folder, done)
    replay = (folder / "replay.log").read_text()
    assert re.findall(r"final: size \d+, inserts (\d+)", replay)[-1] == str(done), replay[-2000:]
    assert "promised transitions arrived" not in replay
    assert json.loads((folder / "config.json").read_text())["endpoint"].startswith("tcp/127.0.0.1:")


def test_a_lost_node_takes_its_learners_and_the_run_spends_its_budget_securely(tmp_path, cluster):
    kit = tmp_path / "secure"
    made = subprocess.run([PY, "deploy/secure.py", str(kit), "--learners", "4", "--host", "127.0.0.1"], cwd=ROOT,
                          capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    run, budget = "sl-lost", 8000
    p = ipe_slurm(cluster, "--nodes", "3", "--learners-per-node", "2", "--learners", "4", "--env-steps", str(budget),
                  "--secure", str(kit), "--run", run, "--run-dir", str(tmp_path), *SMALL_RUN, "--restarts", "1")
    assert p.returncode == 0, p.stderr
    folder = tmp_path / run
    job = job_of(folder)
    poll_until(lambda: rows(folder) >= 1, 240, "the first evaluation", every=0.5)
    assert cluster.kill_node("n3")  # its slurmd and its steps: learners 2 and 3
    ended = finished(cluster, folder, job, 400)
    assert ended["exit"] == 0, ended
    assert done_steps(folder) >= budget
    assert json.loads((folder / "config.json").read_text())["endpoint"].startswith("tls/127.0.0.1:")
    chief = (folder / "chief.log").read_text()
    assert "learner 2 is gone" in chief and "learner 3 is gone" in chief
    curve_is_continuous(folder, done_steps(folder))


TINY = """
name = "tiny"
envs = ["InvertedPendulum-v5"]
seeds = [0, 1]
env_steps = 3000
[flags]
period = 50
t-initial = 50
eval-every = 500
eval-episodes = 2
hidden = [32, 32]
status-period = 0.2
updates-per-step = 1
checkpoint-steps = 200
snapshot-every = 2
env-process = "on"
[variants.single]
method = "single"
[variants.eso]
method = "eso"
learners = 2
"""


def experiments(cluster: Cluster, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "experiments", *args], cwd=ROOT, env=cluster.env, capture_output=True,
                          text=True, timeout=120)


def status_of(cluster: Cluster, grid, out) -> dict[str, str]:
    p = experiments(cluster, "status", str(grid), "--out", str(out))
    found = {}
    for line in p.stdout.splitlines():
        m = re.match(r"(\S+__\S+__s\d)\s+(not submitted|queued|running|complete|failed)", line)
        if m:
            found[m.group(1)] = m.group(2)
    return found


def test_a_grid_through_slurm_goes_on_after_a_cancelled_job(tmp_path, cluster):
    grid, out = tmp_path / "tiny.toml", tmp_path / "out"
    grid.write_text(TINY)
    names = [f"{v}__InvertedPendulum-v5__s{s}" for s in (0, 1) for v in ("single", "eso")]
    assert set(status_of(cluster, grid, out).values()) == {"not submitted"}
    p = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", "--nodes", "1", "--head-learners", "2",
                    "--jobs", "2")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "4 jobs submitted" in p.stdout
    # Two slots (--jobs 2): runs 0 and 2 share one, 1 and 3 the other; run 1 is cancelled mid-run.
    # Its learner 0 is held (its env process frozen, its session alive) from its start to the cancel, so
    # the run is still going when the job is cancelled however fast the machine; learner 1 checkpoints.
    victim = out / "runs" / names[1]
    poll_until(lambda: len(_pids(names[1], "-m learner", "--id 0 ")) == 1, 240, "the eso run's learner 0",
               every=0.2)
    held = child_pid(_pids(names[1], "-m learner", "--id 0 ")[0], "ipe-env")
    os.kill(held, signal.SIGSTOP)
    try:
        poll_until(lambda: _checkpointed(victim, 1) >= 1000, 240, "the eso run's learner 1 checkpoint at t = 1000",
                   every=0.5)
        states = status_of(cluster, grid, out)
        assert states[names[1]] == "running" and states[names[3]] == "queued", states
        job = job_of(victim)
        cluster.run("scancel", job)
        # Once its chief is gone the run cannot end complete: learner 0 may take its step and stop.
        cluster.wait(lambda: not _pids(names[1], "-m chief"), 120, "the cancelled run's chief to stop")
    finally:
        with contextlib.suppress(ProcessLookupError):  # Slurm's cancel sends SIGCONT and SIGTERM to it too
            os.kill(held, signal.SIGCONT)
    cluster.wait(lambda: status_of(cluster, grid, out)[names[1]] == "failed", 120, "the cancelled run failed")
    assert "exit 130" in experiments(cluster, "status", str(grid), "--out", str(out)).stdout
    # Submitted again: only the cancelled run, from its checkpoints; the others are not touched.
    p = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", "--nodes", "1", "--head-learners", "2")
    assert p.returncode == 0, p.stdout + p.stderr
    assert re.findall(r"(\S+): job \d+", p.stdout) == [names[1]], p.stdout
    assert "resumed from its checkpoints" in p.stdout
    cluster.wait(lambda: set(status_of(cluster, grid, out).values()) == {"complete"}, 600, "every run complete",
                 every=2.0)
    final = experiments(cluster, "status", str(grid), "--out", str(out))
    assert final.returncode == 0, final.stdout
    for name in names:
        curve_is_continuous(out / "runs" / name, 3000)
    assert job_of(victim) != job
    assert "going on from the run's checkpoints" in (victim / "slurm" / f"job-{job_of(victim)}.out").read_text()


def test_bad_input_gets_one_line_and_nothing_is_submitted(tmp_path, cluster):
    args = ["--learners", "4", "--run", "sl-bad", "--run-dir", str(tmp_path), *SMALL_RUN]
    no_slurm = ipe_slurm(cluster, "--nodes", "3", *args, env={**cluster.env, "PATH": "/nonexistent"})
    assert no_slurm.returncode == 2 and "no Slurm here: sbatch is not on the PATH" in no_slurm.stderr
    assert len(no_slurm.stderr.strip().splitlines()) == 1, no_slurm.stderr
    small = ipe_slurm(cluster, "--nodes", "2", "--learners-per-node", "1", *args)
    assert small.returncode == 2, small.stderr
    assert "--learners 4 do not fit the allocation: 2 nodes hold 1 learners" in small.stderr
    assert not (tmp_path / "sl-bad" / "slurm" / "job.sh").exists()
    refused = ipe_slurm(cluster, "--nodes", "3", "--learners-per-node", "2", "--partition", "nosuch", *args)
    assert refused.returncode == 1 and "sbatch refused the job" in refused.stderr
    assert "invalid partition" in refused.stderr.lower(), refused.stderr
    assert cluster.run("squeue", "-h", "-n", "ipe-sl-bad").stdout.strip() == ""
