"""`python -m experiments tune`: a tiny study of real runs on InvertedPendulum-v5 against a real
PostgreSQL server, two workers at once; one worker killed mid-trial (its trial failed and tried again
by the other), one trial pruned by the curve's rows, and the best trial's config run again.

The runs stay in the random phase (T_initial past the budget), so each evaluates phi^init of its seed,
whose returns are fixed by the seed: seed 1's rows (4.5, 4.0, 4.0) are below seeds 0 and 2's (7.0 at
every row) and seed 3's (10.0, 10.0, 10.5), which makes the pruning and the best trial certain."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import PY, ROOT, finish, free_port, local_sh
from pgserver import Postgres

pytestmark = pytest.mark.slow

STUDY = """
[study]
name = "pendulum-seeds"
storage = "{url}"
objective = "auc"
trials = 4
workers = 2
retries = 1
heartbeat_s = 1
grace_s = 3

[pruner]
startup_trials = 1
warmup_rows = 1

[base]
env = "InvertedPendulum-v5"
learners = 1
env-steps = 3000
t-initial = 100000
eval-every = 1000
eval-episodes = 2
hidden = [64, 64]
status-period = 0.2

[space]
seed = {{ low = 0, high = 5 }}

[[enqueue]]
seed = 0
[[enqueue]]
seed = 2
[[enqueue]]
seed = 1
[[enqueue]]
seed = 3
"""


@pytest.fixture
def postgres():
    pg = Postgres()
    try:
        yield pg
    finally:
        pg.stop()


def _cmdline(pid: int | str) -> list[str]:
    try:
        return open(f"/proc/{pid}/cmdline").read().split("\0")
    except OSError:
        return []


def _worker_of(run: str) -> int | None:
    """The tune worker whose trial runs `run` (the parent of that run's launcher), if it is running."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        cmd = _cmdline(pid)
        if run not in cmd or "--run" not in cmd:
            continue
        try:
            ppid = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
        except OSError:
            continue
        if "--worker" in _cmdline(ppid):
            return ppid
    return None


def _get_json(url: str, server: subprocess.Popen, timeout: float = 60.0) -> dict:
    """GET `url` once `server` answers (it has just been started: no event says when it listens)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                return json.loads(r.read())
        except OSError:
            assert server.poll() is None and time.monotonic() < deadline, f"{url} never answered"
            time.sleep(0.2)  # polling a port: there is nothing to block on


def test_a_study_on_postgres_prunes_retries_a_dead_workers_trial_and_replays_its_best(tmp_path, postgres):
    import optuna
    from optuna.storages import RetryHeartbeatStaleTrialCallback
    from optuna.trial import TrialState

    study_file, out = tmp_path / "study.toml", tmp_path / "out"
    study_file.write_text(STUDY.format(url=postgres.url))
    t0 = time.monotonic()
    tune = subprocess.Popen([PY, "-m", "experiments", "tune", str(study_file), "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        # Trial 0 (seed 0, the first enqueued) runs: its worker is killed, run and all.
        deadline = time.monotonic() + 120
        while (worker := _worker_of("pendulum-seeds-0")) is None:
            assert tune.poll() is None and time.monotonic() < deadline, "trial 0 never started"
            time.sleep(0.2)  # polling /proc: there is nothing to block on
        os.kill(worker, signal.SIGKILL)
        code, text = finish(tune, timeout=600)
    finally:
        if tune.poll() is None:
            os.killpg(tune.pid, signal.SIGKILL)
    took = time.monotonic() - t0
    assert code == 0, text[-3000:]
    trials = optuna.load_study(study_name="pendulum-seeds", storage=postgres.url).get_trials()
    states = {t.number: t.state for t in trials}
    assert states[0] == TrialState.FAIL, text  # the dead worker's, failed by its stale heartbeat
    # Tried again with its values; its seed's 7.0 is pruned once seed 3's 10.0 is in, kept before.
    retried = [t for t in trials if RetryHeartbeatStaleTrialCallback.retried_trial_number(t) == 0]
    assert len(retried) == 1 and retried[0].params == {"seed": 0}, text
    assert retried[0].state in (TrialState.COMPLETE, TrialState.PRUNED), text
    by_seed = {t.params["seed"]: t for t in trials if t.number != 0 and t not in retried}
    assert sorted(by_seed) == [1, 2, 3], text
    # Seed 1's first row (4.5) is below every finished trial's: pruned there, whatever the order.
    assert by_seed[1].state == TrialState.PRUNED and list(by_seed[1].intermediate_values) == [1], text
    assert by_seed[2].state == by_seed[3].state == TrialState.COMPLETE, text
    pruned = [t for t in trials if t.state == TrialState.PRUNED]
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = out / "best.toml"
    assert "seed = 3" in best.read_text() and "study pendulum-seeds" in text
    print(f"tuning study: {len(trials)} trials ({len(complete)} complete, {len(pruned)} pruned, 1 failed and "
          f"retried) in {took:.0f} s")
    # The status, from the database alone.
    st = subprocess.run([PY, "-m", "experiments", "tune", str(study_file), "--out", str(out), "--status"], cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
    assert st.returncode == 0 and "PRUNED" in st.stdout and "(again: trial 0)" in st.stdout, st.stdout + st.stderr
    # Optuna's dashboard on the study's database, as the docs give it: every trial, in its state.
    port = free_port()
    dash = subprocess.Popen([str(Path(PY).parent / "optuna-dashboard"), postgres.url, "--port", str(port), "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        shown = _get_json(f"http://127.0.0.1:{port}/api/studies", dash)
        sid = next(x["study_id"] for x in shown["study_summaries"] if x["study_name"] == "pendulum-seeds")
        seen = {t["number"]: t["state"] for t in _get_json(f"http://127.0.0.1:{port}/api/studies/{sid}?after=0",
                                                            dash)["trials"]}
        assert seen == {t.number: t.state.name.title() for t in trials}, seen
    finally:
        dash.terminate()
        dash.wait(30)
    # The best trial's config, run again.
    again = local_sh(["--config", str(best), "--run", "best", "--run-dir", str(tmp_path), "--endpoint",
                      f"tcp/127.0.0.1:{free_port()}"])
    code, text = finish(again, timeout=300)
    assert code == 0, text[-3000:]
    assert json.loads((tmp_path / "best" / "config.json").read_text())["seed"] == 3
