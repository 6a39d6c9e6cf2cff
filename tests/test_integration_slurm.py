"""Runs on a real Slurm cluster whose nodes are separate hosts (tests/slurmcluster.py: four slurmd, each in
a network namespace of its own, links with 2 ms of latency and 0.1% loss, stand-in GPUs, a preempting
partition), everything submitted and watched from a "login" namespace, as a user does:

- a time limit that fires: every process checkpoints at the signal, the job requeues itself and goes on
  from those checkpoints, over the second network (`--interface ib0`), watched with ipe-watch;
- a preemption by a higher-priority job, twice: the second past the requeue cap, so the run stops, says
  so, and is submitted again through the grid from its checkpoints;
- two learners on one node with GPUs of their own (and cores), under salloc; a submission that asks for
  GPUs from a host without CUDA, refused by each learner on its node;
- a learner's node lost silently (its links down, its processes running): the learner starts again on a
  node with room, over TLS; with no room, the run ends degraded and the grid does not count it; a
  failing squeue changes nothing;
- the first node lost: its guard requeues the job and fences the lost attempt off;
- a hyperparameter study whose trials are Slurm jobs, on PostgreSQL in the login namespace: a dead
  worker's queued job cancelled and its trial tried again, a trial pruned, the best found;
- bad input.

The tests read the processes' events (proto/events.py) and the run folders' JSON, not their logs.
Skipped, saying why, where Slurm cannot be installed or namespaces made."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import PY, ROOT, SMALL_RUN, curve_is_continuous
from slurmcluster import FABRIC, GRACE_S, LOGIN_ADDR, NET, Cluster, missing
from test_integration_tune import STUDY as LOCAL_STUDY

from proto import events as run_events

pytestmark = pytest.mark.slow  # real runs: left out of the quick loop (pytest -m "not slow")
# A cut-off learner leaves after 20 s (--peer-timeout); its node is lost after 25 s (--node-timeout).
FAST_LOSS = ["--peer-timeout", "20", "--node-timeout", "25"]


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


@pytest.fixture(autouse=True)
def every_node_in_service(cluster):
    """Each test starts on all four nodes, whatever the test before it lost and restored."""
    cluster.in_service()


def ipe_slurm(cluster: Cluster, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return cluster.run(PY, "-m", "deploy.slurm", *args, cwd=ROOT, timeout=timeout, check=False)


def experiments(cluster: Cluster, *args: str) -> subprocess.CompletedProcess:
    return cluster.run(PY, "-m", "experiments", *args, cwd=ROOT, timeout=120, check=False)


def job_of(folder: Path) -> str:
    return json.loads((folder / "slurm" / "job.json").read_text())["job"]


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def ev(folder: Path, role: str, name: str | None = None) -> list[dict]:
    return [e for e in run_events.read(folder, role) if name is None or e["event"] == name]


def wait_for(cluster: Cluster, pred, timeout: float, what: str, every: float = 0.5, folder: Path | None = None) -> None:
    """Until `pred()`, at most `timeout` s; on a timeout, what the run folder's job and processes said."""
    try:
        cluster.wait(pred, timeout, what, every=every)
    except AssertionError as exc:
        if folder is None:
            raise
        told = [f"{e['role']} {e['event']} {dict((k, v) for k, v in e.items() if k not in ('role', 'event'))}"
                for e in run_events.read(folder)]
        outs = "".join(p.read_text()[-3000:] for p in sorted((folder / "slurm").glob("job-*.out")))
        # Where a job did not start: Slurm's own view of its jobs and nodes, and its controller's last lines.
        slurm = "\n".join(cluster.run(*cmd, check=False).stdout[-3000:] for cmd in (
            ("scontrol", "show", "job"), ("sinfo", "-N", "-o", "%N %T %E")))
        ctld = (cluster.folder / "slurmctld.log").read_text()[-4000:]
        raise AssertionError(f"{exc}\nevents:\n" + "\n".join(told[-60:]) + f"\njob output:\n{outs}"
                             f"\nslurm:\n{slurm}\nslurmctld.log:\n{ctld}") from None


def attempt(folder: Path, restart: int) -> dict | None:
    """The job_started event of attempt `restart` of the run's job."""
    got = [e for e in ev(folder, "slurm", "job_started") if e["restart"] == restart]
    return got[-1] if got else None


def release(cluster: Cluster, job: str, *more: str) -> None:
    """A requeued job back in the queue, `more` set on it (an administrator's more time). It starts when
    Slurm's hold after a requeue ends (the cluster's cred_expire, tests/slurmcluster.py): cutting the hold
    short started the batch on nodes that still refused the last attempt's revoked credential, and the
    job failed ("Killing non-startable batch job: Job credential revoked", seen 2 runs in 20)."""
    cluster.wait(lambda: cluster.job_state(job) == "PENDING", 120, f"job {job} back in the queue")
    if more:
        cluster.run("scontrol", "update", f"JobId={job}", *more)


def learners_of(folder: Path, n: int) -> list[str]:
    return [f"learner{i}" for i in range(n)]


def stops(folder: Path, n: int) -> dict[str, list[int]]:
    """Per learner, the t of each stop by a signal, each with its checkpoint at that same t."""
    out = {}
    for name in learners_of(folder, n):
        stopped = [e["t"] for e in ev(folder, name, "stopped")]
        saved = {e["t"] for e in ev(folder, name, "checkpoint")}
        assert set(stopped) <= saved, (name, stopped, saved)
        out[name] = stopped
    return out


def resumes(folder: Path, n: int) -> dict[str, list[int]]:
    return {name: [e["t"] for e in ev(folder, name, "resumed")] for name in learners_of(folder, n)}


def run_done(folder: Path) -> dict:
    return read_json(folder / "end.json")


def test_a_time_limit_checkpoints_every_process_and_the_requeued_job_goes_on(tmp_path, cluster):
    # A budget no attempt spends: what is checked is the stop at the time limit and the requeued attempt's
    # start from those checkpoints (a run spent to its end across requeues: the preemption test below).
    run, n = "sl-limit", 2
    folder = tmp_path / run
    p = ipe_slurm(cluster, "--nodes", "3", "--learners-per-node", "1", "--cpus-per-learner", "1", "--learners", str(n),
                  "--env-steps", "1000000", "--time", "00:02:00", "--signal-before", "60", "--max-requeues", "2",
                  "--interface", "ib0", "--run", run, "--run-dir", str(tmp_path), *SMALL_RUN,
                  "--checkpoint-steps", "100000")
    assert p.returncode == 0, p.stderr
    job = job_of(folder)
    # Slurm signals the batch shell 30-60 s into the job.
    wait_for(cluster, lambda: ev(folder, "slurm", "requeued"), 240, "the time limit's requeue", folder=folder)
    limit = ev(folder, "slurm", "time_limit")[0]["at"]
    stopped = stops(folder, n)
    assert all(len(ts) == 1 for ts in stopped.values()), stopped
    saved_at = max(e["at"] for name in learners_of(folder, n) for e in ev(folder, name, "checkpoint")
                   if e["t"] == stopped[name][0])
    assert saved_at - limit < 60, "a checkpoint came after the time limit itself"  # the deadline, not a speed
    first = attempt(folder, 0)
    assert first is not None and first["endpoint"].startswith(f"tcp/{FABRIC}."), first  # over ib0
    # The nodes as Slurm placed them: the replay server and the chief on the first, a learner on each other.
    assert ev(folder, "learner0", "started")[0]["node"] == first["placed"]["0"] != first["nodes"][0]
    rows_before = len((folder / "curve.csv").read_text().splitlines())
    # An administrator gives the requeued job more time (else it would meet its limit again), and no hold.
    release(cluster, job, "TimeLimit=15")
    wait_for(cluster, lambda: all(len(ev(folder, name, "running")) >= 2 for name in learners_of(folder, n)), 180,
             "every learner's first step after the requeue", folder=folder)
    # Every learner went on from its stop checkpoint: no step lost, none taken twice.
    assert resumes(folder, n) == stopped
    wait_for(cluster, lambda: len((folder / "curve.csv").read_text().splitlines()) > rows_before, 180,
             "the first evaluation after the requeue")
    watch = cluster.run(str(Path(PY).parent / "ipe-watch"), str(folder), "--once", "--timeout", "60", check=False,
                        timeout=90)
    assert watch.returncode == 0, watch.stdout + watch.stderr
    cluster.run("scancel", job)  # the user's cancel: every process checkpoints, nothing requeues
    wait_for(cluster, lambda: read_json(folder / "slurm" / "exit.json").get("restart") == 1, 120, "the cancel")
    assert read_json(folder / "slurm" / "exit.json")["state"] == "stopped"
    assert len(ev(folder, "slurm", "requeued")) == 1
    assert resumes(folder, n) == {name: ts[:1] for name, ts in stops(folder, n).items()}
    curve_is_continuous(folder, int((folder / "curve.csv").read_text().splitlines()[-1].split(",")[1]))


GRID = """
name = "slurm-grid"
envs = ["InvertedPendulum-v5"]
seeds = [0]
env_steps = {steps}
[flags]
period = 50
t-initial = 50
eval-every = 1000
eval-episodes = 2
hidden = [64, 64]
status-period = 0.2
updates-per-step = 1
checkpoint-steps = 100000
peer-timeout = 20
[variants.ipe]
method = "ipe"
learners = {learners}
"""


def _state(cluster: Cluster, grid: Path, out: Path, *more: str) -> dict[str, tuple[str, str]]:
    """`experiments status`: {run: (state, the rest of its line)}."""
    p = experiments(cluster, "status", str(grid), "--out", str(out), *more)
    found = {}
    for line in p.stdout.splitlines():
        parts = line.split(None, 2)
        if len(parts) >= 2 and "__" in parts[0]:
            found[parts[0]] = (parts[1] if parts[1] != "not" else "not submitted", line)
    return found


def test_a_preempted_run_checkpoints_in_its_grace_and_past_its_requeue_cap_stops_and_is_resubmitted(tmp_path,
                                                                                                    cluster):
    grid, out, n = tmp_path / "grid.toml", tmp_path / "out", 2
    grid.write_text(GRID.format(steps=60_000, learners=n))
    name = "ipe__InvertedPendulum-v5__s0"
    folder = out / "runs" / name
    slurm = ["--nodes", "3", "--learners-per-node", "1", "--cpus-per-learner", "1", "--max-requeues", "1"]
    p = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", *slurm)
    assert p.returncode == 0, p.stdout + p.stderr
    job = job_of(folder)
    for k in range(2):  # preempted twice: the first requeues the job, the second meets --max-requeues 1
        wait_for(cluster, lambda k=k: attempt(folder, k) is not None and all(
            len(ev(folder, name, "running")) == k + 1 for name in learners_of(folder, n)), 240, f"attempt {k} running")
        node = attempt(folder, k)["placed"]["0"]
        urgent = cluster.run("sbatch", "--parsable", "-p", "urgent", "-w", node, "-N1", "--exclusive", "--wrap",
                             "sleep 1", "-o", str(tmp_path / f"urgent{k}.out"))
        assert urgent.returncode == 0, urgent.stderr
        wait_for(cluster, lambda k=k: len(ev(folder, "slurm", "preempted")) == k + 1, 120, f"preemption {k}")
        wait_for(cluster, lambda k=k: len(ev(folder, "slurm", "stopped")) == k + 1, GRACE_S,
                 f"every process stopped ({k})")
        preempted = ev(folder, "slurm", "preempted")[k]["at"]
        for learner in learners_of(folder, n):
            assert len(ev(folder, learner, "stopped")) == k + 1, learner
            assert ev(folder, learner, "stopped")[k]["at"] - preempted < GRACE_S
        if k == 0:
            wait_for(cluster, lambda: ev(folder, "slurm", "requeued"), 60, "the requeue")
            release(cluster, job)
    wait_for(cluster, lambda: read_json(folder / "slurm" / "exit.json").get("restart") == 1, 60, "the second exit")
    ended = read_json(folder / "slurm" / "exit.json")
    assert ended["state"] == "stopped" and "--max-requeues 1" in ended["reason"], ended
    assert ev(folder, "slurm", "requeue_cap") and len(ev(folder, "slurm", "requeued")) == 1
    wait_for(cluster, lambda: cluster.job_state(job) is None, 120, "the capped job to leave the queue")
    state, line = _state(cluster, grid, out)[name]
    assert state == "failed" and "stopped" in line and "resumable" in line, line
    # Submitted again through the grid: from its checkpoints, to its end.
    p = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", *slurm)
    assert p.returncode == 0, p.stdout + p.stderr
    # The last attempt spends nearly all of the budget at the host's speed: a deadline on its progress (a
    # new curve row within 240 s, Slurm's hold included), not on its length (406 s on a loaded host, seen once).
    def rows() -> int:
        return len((folder / "curve.csv").read_text().splitlines()) if (folder / "curve.csv").exists() else 0

    def done() -> bool:
        return _state(cluster, grid, out).get(name, ("",))[0] == "complete"

    while not done():
        seen = rows()
        wait_for(cluster, lambda seen=seen: rows() > seen or done(), 240,
                 f"the run's next curve row after {seen - 1} rows, or its end", every=2, folder=folder)
    # What the preemptions cost: no time step redone (each learner went on from its stop checkpoint).
    assert resumes(folder, n) == stops(folder, n)
    end = run_done(folder)
    assert end["exit"] == 0 and 60_000 <= end["env_steps"] < 60_000 + n and end["transitions_lost"] == 0, end
    curve_is_continuous(folder, end["env_steps"])
    print(f"preemption: stopped {[round(e['seconds'], 2) for e in ev(folder, 'slurm', 'stopped')]} s after the "
          f"signal; steps redone 0; stop t {stops(folder, n)}")


def test_learners_get_gpus_and_cores_of_their_own_and_check_cuda_on_their_node(tmp_path, cluster):
    common = ["--learners", "2", "--env-steps", "4000", "--run-dir", str(tmp_path), *SMALL_RUN]
    # Under salloc (this process on the login node), two learners on one node, one GPU and one core each;
    # the port is found free on the node that runs the router.
    alloc = cluster.run("salloc", "-N1", "-n1", "-c2", "--gres=gpu:2", PY, "-m", "deploy.slurm", "--cpus-per-learner",
                        "1", "--gpus-per-learner", "1", "--device", "cpu", "--run", "sl-gpus", *common, cwd=ROOT,
                        timeout=300, check=False)
    assert alloc.returncode == 0, alloc.stdout[-2000:] + alloc.stderr[-2000:]
    folder = tmp_path / "sl-gpus"
    got = {name: ev(folder, name, "started")[0] for name in ("learner0", "learner1")}
    assert got["learner0"]["node"] == got["learner1"]["node"], got
    assert {g["cuda_visible_devices"] for g in got.values()} == {"0", "1"}, got
    assert len({tuple(g["cores"]) for g in got.values()}) == 2 and all(len(g["cores"]) == 1 for g in got.values())
    assert attempt(folder, 0)["endpoint"].startswith(f"tcp/{NET}."), attempt(folder, 0)
    assert read_json(folder / "slurm" / "exit.json")["state"] == "complete"
    # From the login node, which has no CUDA: accepted; each learner finds no CUDA on its node and says so.
    p = ipe_slurm(cluster, "--cpus-per-learner", "1", "--gpus-per-learner", "1", "--run", "sl-nocuda", *common)
    assert p.returncode == 0, p.stderr
    folder = tmp_path / "sl-nocuda"
    assert "#SBATCH --gres=gpu:2" in (folder / "slurm" / "job.sh").read_text()
    wait_for(cluster, lambda: read_json(folder / "slurm" / "exit.json").get("exit") is not None, 180, "the job's end")
    assert read_json(folder / "slurm" / "exit.json")["exit"] == 2
    for name in ("learner0", "learner1"):
        (refused,) = ev(folder, name, "refused")
        node = ev(folder, name, "started")[0]["node"]
        assert "no CUDA device" in refused["reason"] and node in refused["reason"], refused


def test_a_learner_node_lost_silently_moves_its_learner_to_a_node_with_room(tmp_path, cluster):
    kit = tmp_path / "secure"
    hosts = [a for k in range(1, 5) for a in ("--host", f"{NET}.{10 + k}")]
    made = subprocess.run([PY, "deploy/secure.py", str(kit), "--learners", "3", *hosts], cwd=ROOT,
                          capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    run, budget = "sl-moved", 80_000
    folder = tmp_path / run
    p = ipe_slurm(cluster, "--nodes", "4", "--learners-per-node", "2", "--cpus-per-learner", "1", "--learners", "3",
                  "--env-steps", str(budget), "--secure", str(kit), "--run", run, "--run-dir", str(tmp_path),
                  *SMALL_RUN, "--checkpoint-steps", "1000", *FAST_LOSS)
    assert p.returncode == 0, p.stderr
    wait_for(cluster, lambda: ev(folder, "learner2", "checkpoint"), 240, "learner 2's first checkpoint")
    placed = attempt(folder, 0)
    lost = placed["placed"]["2"]
    assert placed["endpoint"].startswith("tls/") and lost not in (placed["placed"]["0"], placed["nodes"][0])
    cluster.lose_node(lost)
    try:
        wait_for(cluster, lambda: ev(folder, "slurm", "learner_moved"), 150, "learner 2 started again elsewhere")
        (moved,) = ev(folder, "slurm", "learner_moved")
        assert moved["source"] == lost and moved["node"] not in (lost, placed["nodes"][0]), moved
        assert ev(folder, "chief", "learner_gone")
        wait_for(cluster, lambda: read_json(folder / "slurm" / "exit.json").get("state") == "complete", 400,
                 "the run's end")
    finally:
        cluster.restore_node(lost)
    end = run_done(folder)
    assert end["exit"] == 0 and not end["degraded"] and end["learners_finished"] == [0, 1, 2], end
    assert end["env_steps"] >= budget and end["transitions_lost"] == 0, end
    assert ev(folder, "learner2", "started")[-1]["node"] == moved["node"]
    curve_is_continuous(folder, end["env_steps"])


def test_a_node_lost_without_room_ends_degraded_and_a_failing_squeue_changes_nothing(tmp_path, cluster):
    grid, out = tmp_path / "grid.toml", tmp_path / "out"
    grid.write_text(GRID.format(steps=100_000, learners=3))
    name = "ipe__InvertedPendulum-v5__s0"
    folder = out / "runs" / name
    slurm = ["--nodes", "3", "--learners-per-node", "2", "--cpus-per-learner", "1", "--node-timeout", "25"]
    p = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", *slurm)
    assert p.returncode == 0, p.stdout + p.stderr
    wait_for(cluster, lambda: ev(folder, "learner2", "running"), 240, "learner 2 running")
    # slurmctld stops answering: the state is unknown, nothing is submitted again, no folder moves.
    ctl = int((cluster.folder / "slurmctld.pid").read_text())
    cluster.stop_ctld()
    try:
        state, line = _state(cluster, grid, out)[name]
        assert state == "unknown", line
        again = experiments(cluster, "run", str(grid), "--out", str(out), "--slurm", *slurm)
        assert again.returncode == 1 and "nothing submitted" in again.stdout, again.stdout + again.stderr
        assert folder.is_dir() and not (out / "attempts").exists()
    finally:
        cluster.start_ctld()
    assert ctl != int((cluster.folder / "slurmctld.pid").read_text())
    wait_for(cluster, lambda: _state(cluster, grid, out)[name][0] == "running", 60, "the job running again")
    lost = attempt(folder, 0)["placed"]["2"]
    cluster.lose_node(lost)  # learner 2's; the other node holds learners 0 and 1: no room for it
    try:
        wait_for(cluster, lambda: ev(folder, "slurm", "learner_left_out"), 150, "learner 2 left out",
                 folder=folder)
        wait_for(cluster, lambda: (folder / "complete.json").exists(), 400, "the run's end", folder=folder)
    finally:
        cluster.restore_node(lost)
    marker = read_json(folder / "complete.json")
    assert marker["degraded"] and marker["learners_finished"] == [0, 1] and marker["lost_nodes"] == [lost], marker
    state, line = _state(cluster, grid, out)[name]
    assert state == "degraded" and "2 of 3 learners" in line, line
    assert read_json(folder / "end.json")["env_steps"] >= 100_000


def test_the_first_node_lost_requeues_the_job_and_fences_the_lost_attempt(tmp_path, cluster):
    run = "sl-head"
    folder = tmp_path / run
    p = ipe_slurm(cluster, "--nodes", "2", "--learners-per-node", "1", "--cpus-per-learner", "1", "--learners", "1",
                  "--env-steps", "500000", "--run", run, "--run-dir", str(tmp_path), *SMALL_RUN, *FAST_LOSS)
    assert p.returncode == 0, p.stderr
    job = job_of(folder)
    wait_for(cluster, lambda: ev(folder, "learner0", "running"), 240, "the learner running")
    head = attempt(folder, 0)["nodes"][0]
    cut = time.time()
    cluster.lose_node(head)
    try:
        wait_for(cluster, lambda: ev(folder, "slurm", "first_node_lost"), 150, "the guard's verdict")
        ended = read_json(folder / "slurm" / "exit.json")
        assert ended["state"] == "requeued" and head in ended["reason"] and ended["restart"] == 0, ended
        assert read_json(folder / "slurm" / "fence.json") == {"job": job, "restart": 0, "reason": ended["reason"]}
        wait_for(cluster, lambda: cluster.job_field(job, "Restarts") == "1", 60, "Slurm's record of the requeue")
        print(f"first node lost: requeued {ev(folder, 'slurm', 'first_node_lost')[0]['at'] - cut:.0f} s after the cut")
    finally:
        cluster.restore_node(head)
    cluster.run("scancel", job)
    # The attempt cut off on the first node ends when its link is back; fenced, it leaves exit.json alone.
    wait_for(cluster, lambda: cluster.job_state(job) is None, 300, "the job to end")
    assert read_json(folder / "slurm" / "exit.json") == ended


def test_the_table1_grid_runs_on_the_cluster_at_a_tiny_budget(tmp_path, cluster):
    """experiments/table1.toml (4 envs x 5 methods), seed 0 at 1000 environment steps: every run a job,
    two learner nodes' worth at a time, each to its end."""
    out = tmp_path / "try"
    tiny = ["--t-initial", "50", "--period", "50", "--eval-every", "500", "--eval-episodes", "1", "--hidden", "32",
            "32", "--updates-per-step", "1", "--head-learners", "2", "--learners-per-node", "2",
            "--cpus-per-learner", "1"]
    p = experiments(cluster, "run", str(ROOT / "experiments" / "table1.toml"), "--slurm", "--out", str(out),
                    "--env-steps", "1000", "--seeds", "0", "--jobs", "2", *tiny)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "20 jobs submitted" in p.stdout, p.stdout
    grid = ROOT / "experiments" / "table1.toml"
    wait_for(cluster, lambda: {s for s, _ in _state(cluster, grid, out, "--seeds", "0").values()} == {"complete"},
             900, "every run of the try complete", every=5)
    for run in (out / "runs").iterdir():
        end = run_done(run)
        assert end["exit"] == 0 and end["env_steps"] >= 1000 and not end["degraded"], (run.name, end)


# The tuning study of tests/test_integration_tune.py, its trials Slurm jobs: seeds in the random phase,
# whose rows are fixed (seed 1's 4.5 is below seed 0's 7.0 and seed 3's 10.0); three trials, one worker.
STUDY = (LOCAL_STUDY.split("[[enqueue]]")[0].replace('name = "pendulum-seeds"', 'name = "sl-seeds"')
         .replace("trials = 4", "trials = 3").replace("workers = 2", "workers = 1")
         + "".join(f"[[enqueue]]\nseed = {seed}\n" for seed in (3, 0, 1)))


TRIALS = """
import json, sys, warnings
import optuna
from optuna.storages import RetryHeartbeatStaleTrialCallback as R
warnings.simplefilter("ignore")
print(json.dumps([{"number": t.number, "state": t.state.name, "params": t.params, "again": R.retried_trial_number(t),
                   "job": t.user_attrs.get("slurm_job"), "rows": sorted(t.intermediate_values)}
                  for t in optuna.load_study(study_name=sys.argv[2], storage=sys.argv[1]).get_trials()]))
"""


def _worker(parent: int) -> int:
    """The pid of the tune worker `parent` started."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = open(f"/proc/{pid}/stat").read()
            cmd = open(f"/proc/{pid}/cmdline").read().split("\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == parent and "--worker" in cmd:
            return int(pid)
    raise AssertionError(f"no tune worker under {parent}")


def test_a_study_s_trials_are_slurm_jobs_a_dead_worker_s_job_is_cancelled_and_its_trial_retried(tmp_path,
                                                                                                  cluster):
    from pgserver import Postgres

    pg = Postgres(inside=cluster.inside("login", []), host=LOGIN_ADDR)  # where the workers are
    blocker = None
    tune = victim = None
    try:
        study, out = tmp_path / "study.toml", tmp_path / "tune"
        study.write_text(STUDY.format(url=pg.url))
        cmd = [PY, "-m", "experiments", "tune", str(study), "--out", str(out), "--slurm", "--head-learners", "1",
               "--learners-per-node", "1", "--cpus-per-learner", "1"]
        # Every node taken: the first trial's job waits in the queue.
        blocker = cluster.run("sbatch", "--parsable", "-N", "4", "--exclusive", "-J", "blocker", "-o",
                              str(tmp_path / "blocker.out"), "--wrap", "sleep 900").stdout.strip()
        wait_for(cluster, lambda: cluster.job_state(blocker) == "RUNNING", 60, "the blocking job to run")
        said = tmp_path / "victim.out"
        with open(said, "w") as f:
            victim = cluster.popen(*cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        first = out / "runs" / "sl-seeds-0"
        wait_for(cluster, lambda: (first / "slurm" / "job.json").exists() or victim.poll() is not None, 120,
                 "trial 0's job")
        assert victim.poll() is None, said.read_text()
        j0 = job_of(first)
        assert cluster.job_state(j0) == "PENDING"
        os.kill(_worker(victim.pid), signal.SIGKILL)  # trial 0's heartbeat stops; its job stays queued
        assert victim.wait(60) == 1  # no trial finished by its one worker
        tune = cluster.popen(*cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
        # The live worker, waiting on its own trial's job, finds trial 0 stale and cancels its job.
        wait_for(cluster, lambda: cluster.job_field(j0, "JobState") == "CANCELLED", 60, "trial 0's job cancelled")
        assert not (first / "slurm" / "exit.json").exists()  # it never ran
        cluster.run("scancel", blocker)
        t0 = time.monotonic()
        text, _ = tune.communicate(timeout=600)
        assert tune.returncode == 0, text[-3000:]
        trials = json.loads(cluster.run(PY, "-c", TRIALS, pg.url, "sl-seeds").stdout)
        by = {t["number"]: t for t in trials}
        assert by[0]["state"] == "FAIL" and by[0]["job"] == j0, trials
        again = [t for t in trials if t["again"] == 0]
        assert len(again) == 1 and again[0]["params"] == {"seed": 3} and again[0]["state"] == "COMPLETE", trials
        assert by[1]["params"] == {"seed": 0} and by[1]["state"] == "COMPLETE", trials
        assert by[2]["params"] == {"seed": 1} and by[2]["state"] == "PRUNED" and by[2]["rows"] == [1], trials
        jobs = [t["job"] for t in trials]
        assert len(set(jobs)) == 4 and all(jobs), trials  # one job a trial
        for t in (by[1], again[0]):
            folder = out / "runs" / f"sl-seeds-{t['number']}"
            assert read_json(folder / "slurm" / "exit.json")["exit"] == 0 and job_of(folder) == t["job"]
        assert all(cluster.job_state(j) is None for j in jobs)  # the pruned trial's job too: none left
        assert "seed = 3" in (out / "best.toml").read_text()
        assert f"job {j0}" in text, text[-3000:]  # the status the command ends with
        print(f"tuning on Slurm: {len(trials)} trials as jobs (2 complete, 1 pruned, 1 cancelled in the queue and "
              f"retried) in {time.monotonic() - t0:.0f} s from the cluster's release")
    finally:
        for p in (victim, tune):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        if blocker:
            cluster.run("scancel", blocker, check=False)
        pg.stop()


def test_bad_input_gets_one_line_and_nothing_is_submitted(tmp_path, cluster):
    args = ["--learners", "4", "--run", "sl-bad", "--run-dir", str(tmp_path), *SMALL_RUN]
    no_slurm = cluster.run(PY, "-m", "deploy.slurm", "--nodes", "3", *args, cwd=ROOT, check=False,
                           env={**cluster.env, "PATH": "/nonexistent"})
    assert no_slurm.returncode == 2 and "no Slurm here: sbatch is not on the PATH" in no_slurm.stderr
    assert len(no_slurm.stderr.strip().splitlines()) == 1, no_slurm.stderr
    small = ipe_slurm(cluster, "--nodes", "2", "--learners-per-node", "1", *args)
    assert small.returncode == 2, small.stderr
    assert "--learners 4 do not fit the allocation: 2 nodes hold 1 learners" in small.stderr
    idle_gpus = ipe_slurm(cluster, "--gpus-per-learner", "1", "--learners-per-node", "2", "--head-learners", "0", *args)
    assert idle_gpus.returncode == 2 and "GPUs of it idle" in idle_gpus.stderr, idle_gpus.stderr
    assert not (tmp_path / "sl-bad" / "slurm" / "job.sh").exists()
    refused = ipe_slurm(cluster, "--nodes", "3", "--learners-per-node", "2", "--partition", "nosuch", *args)
    assert refused.returncode == 1 and "sbatch refused the job" in refused.stderr
    assert "invalid partition" in refused.stderr.lower(), refused.stderr
    assert cluster.run("squeue", "-h", "-n", "ipe-sl-bad").stdout.strip() == ""
