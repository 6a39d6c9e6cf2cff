"""Whole runs over real processes on loopback Zenoh: deploy/local.sh, the chief's guides and status,
the replay server's counts, and a learner killed mid-run."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess

import pytest
from conftest import ROOT, children, end_of, evaluator_pid, events, finish, learner_pid, pids_of, wait_gone

from chief.logic import update_beta
from learner.experience import GROUP_MAX

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def test_local_run_to_completion(tmp_path, observed_run):
    run = "it-run"
    n, budget = 2, 3000
    p, obs = observed_run(run, n, budget)
    # The curve is written while the run is alive: its first row (1000 env steps) before the end.
    curve = tmp_path / run / "curve.csv"
    obs.wait(lambda: curve.is_file() and len(curve.read_text().splitlines()) >= 2 or p.poll() is not None, 300,
             "the first curve row")
    assert p.poll() is None, "the run ended before its first curve row was on disk"
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    # The final replay status is the last thing the server says; wait for it, with a deadline.
    obs.wait(lambda: any(r.phase == "done" for r in obs.replay), 20, "the replay server's final status")
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")

    # Guides: beta follows eq. (2) from one guide to the next, with the D's the guide carries.
    with obs.lock:
        guides = dict(obs.guides)
    periods = sorted(guides)
    pairs = [(guides[k - 1], guides[k]) for k in periods if k - 1 in guides]
    assert len(pairs) >= 20, f"only {len(pairs)} consecutive guides seen: {periods}"
    changed = 0
    for prev, cur in pairs:
        assert cur.d_best is not None
        expect = update_beta(prev.beta, cur.d_best, cur.d_change or 0.0, 0.04, 2.0)
        assert cur.beta == expect, (prev.period, prev.beta, cur.d_best, cur.d_change, cur.beta)
        changed += cur.beta != prev.beta
        assert 0 <= cur.best < n
        assert set(cur.params) == set(guides[periods[0]].params)
    assert changed >= 1, "beta never changed"
    assert {st.t_stop for st in obs.chief if st.phase == "run"} == {budget // n}

    # Status messages from the chief, the replay server and every learner.
    assert len(obs.chief) >= 3 and obs.chief[-1].env_steps == budget
    assert {row.learner for row in obs.chief[-1].learners} == set(range(n))
    assert set(obs.learners) == set(range(n))
    sent = sum(obs.learners[i][-1].transitions_sent for i in range(n))
    final = [r for r in obs.replay if r.phase == "done"][-1]
    # Nothing promised is lost: every transition sent is in the buffer, nothing else is.
    assert sent == budget
    assert final.size == final.inserts == sent
    assert final.rejected == {}

    # The run folder: resolved config, learning curve (max over learners), one row per period.
    folder = tmp_path / run
    assert json.loads((folder / "config.json").read_text())["learners"] == n
    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert [int(r["env_steps"]) for r in rows] == [1000, 2000, 3000]
    for r in rows:
        assert float(r["max_return"]) == max(float(r["learner0"]), float(r["learner1"]))
    periods_logged = [json.loads(line) for line in open(folder / "periods.jsonl")]
    assert [r["period"] for r in periods_logged] == list(range(1, budget // n // 50 + 1))
    assert end_of(folder)["env_steps"] == 3000

    # TensorBoard: tensorboard's own reader finds the chief's scalars, on the environment-step axis.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(folder))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    expected = {"eval/max_return", "eval/mean_return", "guide/beta", "guide/best", "guide/d_best", "guide/d_change"}
    for i in range(n):
        expected |= {f"eval/learner{i}", f"reward/learner{i}", f"learner{i}/updates_per_s"}
        expected |= {f"learner{i}/{k}" for k in ("loss/critic", "loss/policy", "q", "ipe/distance")}
    assert expected <= tags, expected - tags
    # (TensorBoard keeps float32.)
    assert [e.step for e in ea.Scalars("eval/max_return")] == [int(r["env_steps"]) for r in rows]
    assert [e.value for e in ea.Scalars("eval/max_return")] == pytest.approx([float(r["max_return"]) for r in rows])
    assert [e.value for e in ea.Scalars("guide/beta")] == pytest.approx([r["beta"] for r in periods_logged])
    # One statistics point per learner and period with updates (T_initial = M: every period has some).
    assert len(ea.Scalars("learner0/loss/critic")) == budget // n // 50


def test_killing_a_learner_does_not_stop_the_others(tmp_path, endpoint, observed_run):
    run = "it-kill"
    n, budget = 3, 4500
    p, obs = observed_run(run, n, budget, "--restarts", "0")  # a learner that stays dead
    obs.wait(lambda: max(obs.guides, default=-1) >= 3, 120, "guide 3")
    victim = learner_pid(run, endpoint, 2)
    evaluator = evaluator_pid(victim)
    helpers = children(victim)  # its evaluation process (and its env process where it has one)
    assert evaluator in helpers, helpers
    killed_at = max(obs.guides)
    os.kill(victim, signal.SIGKILL)
    for pid in helpers:
        wait_gone(pid, 30)  # they die with their learner, even one killed by SIGKILL

    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    with obs.lock:
        guides = dict(obs.guides)
        last = obs.chief[-1]
    # The budget is still spent: the two survivors run longer (t_stop moved) and the total is reached.
    assert last.env_steps >= budget
    rows = {r.learner: r for r in last.learners}
    assert rows[2].alive is False
    assert rows[0].alive and rows[1].alive
    assert rows[0].t > rows[2].t and rows[1].t > rows[2].t
    t_stop = max(st.t_stop for st in obs.chief)
    assert t_stop > budget // n
    # After the kill no guide names the dead learner as best, and periods went on.
    assert all(g.best != 2 for k, g in guides.items() if k > killed_at + 1)
    assert max(guides) > killed_at + 5
    # The curve counts the environment steps actually taken: after the death two learners step, not
    # three, so its x-axis ends at the run's total, not at N t_stop.
    rows = list(csv.DictReader(open(tmp_path / run / "curve.csv")))
    steps = [int(r["env_steps"]) for r in rows]
    assert steps == sorted(set(steps)), steps
    assert steps[-1] == last.env_steps < n * t_stop
    assert all(r["learner2"] == "" for r in rows if int(r["index"]) > killed_at * 50 * n // 1000 + 1)


def test_a_restarted_learner_rejoins_the_run(tmp_path, endpoint, observed_run, procs):
    run = "it-rejoin"
    n, budget = 2, 3000
    p, obs = observed_run(run, n, budget, "--restarts", "0")  # started again by hand, below
    obs.wait(lambda: max(obs.guides, default=-1) >= 3, 120, "guide 3")
    victim = learner_pid(run, endpoint, 1)
    cmd = [a for a in open(f"/proc/{victim}/cmdline").read().split("\0") if a]
    os.kill(victim, signal.SIGKILL)
    obs.wait(lambda: not obs.chief[-1].learners[1].alive, 30, "the chief to see learner 1 gone")
    first = obs.learners[1][-1].incarnation
    joined_at = max(obs.guides)
    again = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    procs.append(again)

    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    rc, out1 = finish(again, timeout=60)
    assert rc == 0, out1[-3000:]
    (joined,) = events(tmp_path / run, "learner1", "joined")
    assert joined["run"] == run and joined["period"] >= joined_at and joined["t"] == joined["period"] * 50
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    obs.wait(lambda: any(r.phase == "done" for r in obs.replay), 20, "the replay server's final status")
    with obs.lock:
        statuses = list(obs.learners[1])
        final = [r for r in obs.replay if r.phase == "done"][-1]
        last = obs.chief[-1]
    second = [s for s in statuses if s.incarnation != first]
    assert second, "no status from the restarted learner"
    # It took the run's clock from the guide it joined with, and ran to the end with the others.
    assert second[0].t >= joined_at * 50
    assert second[-1].phase == "done" and second[-1].t == obs.learners[0][-1].t
    # Both incarnations' steps count towards the budget; every transition sent is in the buffer (the
    # killed process sent a few more after its last status, so the buffer may hold more than counted).
    sent = {}
    for s in statuses + obs.learners[0]:
        sent[(s.learner, s.incarnation)] = max(sent.get((s.learner, s.incarnation), 0), s.transitions_sent)
    assert last.env_steps >= budget
    assert final.inserts == final.size >= sum(sent.values())
    # Every step the chief counted is in D but the group the killed process was gathering, as its last
    # status had it: the new process joined from a guide and does not take those steps again (README,
    # "Faults one after another": a learner's steps not sent yet, at most a group).
    killed = [s for s in statuses if s.incarnation == first][-1]
    unsent = killed.env_steps - killed.transitions_sent
    assert 0 <= unsent < GROUP_MAX
    assert final.size >= last.env_steps - unsent


def test_asynchronous_mode_runs_to_its_budget(observed_run):
    """--no-barrier: learners never wait for a guide; the budget is still spent (at most N - 1 over).
    With --env-process: the env copies step in child processes, and every transition still arrives."""
    run = "it-async"
    n, budget = 2, 2000
    p, obs = observed_run(run, n, budget, "--no-barrier", "--env-process", "on")
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    assert budget <= obs.chief[-1].env_steps <= budget + n - 1
    assert all(obs.learners[i][-1].phase == "done" for i in range(n))
    assert all(s.phase != "wait" for i in range(n) for s in obs.learners[i][5:]), "a learner waited"
    # Each learner's time inside its updates: at least 0.1 ms an update, and at most 10 min in all.
    assert all(1e-4 * s.updates < s.update_s < 600 for s in (obs.learners[i][-1] for i in range(n)))
    obs.wait(lambda: any(r.phase == "done" for r in obs.replay), 20, "the replay server's final status")
    final = [r for r in obs.replay if r.phase == "done"][-1]
    assert final.inserts == final.size == obs.chief[-1].env_steps and final.rejected == {}


def test_interrupt_stops_every_process(tmp_path, endpoint, observed_run):
    run = "it-sigint"
    p, obs = observed_run(run, 2, 1_000_000)
    obs.wait(lambda: max(obs.guides, default=-1) >= 2, 120, "guide 2")
    assert len(pids_of(run, endpoint, "-m ")) == 4  # replay server, chief, 2 learners
    os.kill(p.pid, signal.SIGINT)  # what Ctrl-C sends to local.sh
    code, out = finish(p, timeout=60)
    assert code == 130, out[-2000:]
    assert events(tmp_path / run, "launch", "stopping")
    assert not pids_of(run, endpoint, "-m "), "a process of the run outlived local.sh"


def test_a_dead_evaluation_process_loses_no_evaluation(tmp_path, endpoint, observed_run):
    run = "it-evalkill"
    n, budget = 2, 3000
    p, obs = observed_run(run, n, budget)
    obs.wait(lambda: max(obs.guides, default=-1) >= 2, 120, "guide 2")
    evaluator = evaluator_pid(learner_pid(run, endpoint, 1))
    os.kill(evaluator, signal.SIGKILL)
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    # Every evaluation of both learners is in the curve: learner 1 ran the owed ones inline.
    rows = list(csv.DictReader(open(tmp_path / run / "curve.csv")))
    assert [int(r["env_steps"]) for r in rows] == [1000, 2000, 3000]
    assert all(r["learner0"] != "" and r["learner1"] != "" for r in rows), rows
    assert events(tmp_path / run, "learner1", "evals_inline")


def test_no_period_step_before_t_initial(tmp_path, observed_run):
    """Algorithm 1, line 13: with T_initial = 3M the periods ending at M and 2M take no step (no
    report, no best learner, beta not adapted); the first is period 3, on the first real distances."""
    run = "it-tinit"
    n, budget = 2, 1000
    # Algorithm 1's N = 2 updates at t = 150, the second a policy step (d = 2): the first period step's
    # reports are distances of policies that have moved (with SMALL_RUN's 1 update, phi^i is untouched
    # until t = 151 and every distance is 0).
    p, obs = observed_run(run, n, budget, "--t-initial", "150", "--updates-per-step", "2")
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    with obs.lock:
        guides = dict(obs.guides)
    assert sorted(guides)[:2] == [0, 3], sorted(guides)
    assert (guides[0].best, guides[0].beta) == (-1, 1.0)
    periods = [json.loads(line) for line in open(tmp_path / run / "periods.jsonl")]
    assert [r["period"] for r in periods] == list(range(3, budget // n // 50 + 1))
    first = periods[0]
    # Guide 0's reference (phi^init) has no best learner: D_best is the mean over both reports, and
    # beta moves once from its initial 1 by eq. (2) with D_change counted as 0.
    assert first["d_change"] is None and set(first["reports"]) == {"0", "1"}
    assert first["d_best"] == sum(first["reports"].values()) / n > 0
    assert first["beta"] == update_beta(1.0, first["d_best"], 0.0, 0.04, 2.0)
    assert guides[3].beta == first["beta"] and guides[3].best in (0, 1)
