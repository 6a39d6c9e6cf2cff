"""The parallel methods of section 4.3 (--method reload|eso|drl|single) as whole runs: real processes
over loopback Zenoh, each checked on what defines it."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import threading

import pytest
from conftest import finish, learner_pid, local_sh

from proto import DistanceReport, Keys, PolicyReply, RejectCounter, params_digest

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def log_of(folder, i: int) -> str:
    return (folder / f"learner{i}.log").read_text()


def test_reload_copies_phi_b_into_every_other_learner_bit_for_bit(tmp_path, observed_run):
    run, n, budget, m = "it-reload", 2, 1600, 100
    p, obs = observed_run(run, n, budget, "--method", "reload", "--period", str(m))
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    with obs.lock:
        guides = dict(obs.guides)
    periods = budget // n // m
    assert sorted(k for k in guides if k > 0) == list(range(1, periods + 1))
    logs = {i: log_of(tmp_path / run, i) for i in range(n)}
    chief_log = (tmp_path / run / "chief.log").read_text()
    for k in range(1, periods + 1):
        g = guides[k]
        assert 0 <= g.best < n
        assert g.beta == 1.0, "reload has no augmented loss: beta stays at its initial value"
        want = params_digest(g.params)
        assert f"period {k}: phi^b from learner {g.best} (phi {want})" in chief_log
        for i in range(n):
            lines = re.findall(rf"period {k}: policy reloaded from learner (\d+) \(phi (\w+)\)", logs[i])
            if i == g.best:
                assert lines == [], f"the best learner {i} reloaded its own policy in period {k}"
            else:
                # The policy the learner holds after the reload, hashed there: phi^b exactly.
                assert lines == [(str(g.best), want)], (k, i, lines)


def test_eso_publishes_no_guide_and_no_report(tmp_path, endpoint, observed_run):
    run, n, budget = "it-eso", 2, 1200
    p, obs = observed_run(run, n, budget, "--method", "eso")
    reports: list[DistanceReport] = []
    rejects = RejectCounter(__import__("logging").getLogger("test"))
    sub = obs.session.declare_subscriber(Keys(run).report("*"), lambda s: reports.append(
        rejects.decode(DistanceReport, s.payload.to_bytes())))
    try:
        code, out = finish(p, timeout=300)
    finally:
        sub.undeclare()
    assert code == 0, out[-3000:]
    assert obs.guides == {}, "eso: the chief never publishes a guide"
    assert reports == [], "eso: no distance reports"
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    final = obs.chief[-1]
    assert final.env_steps == budget
    # The reported policy is the best learner's: the E_r rule over the learners' last episodes.
    means = {r["learner"]: r["mean_reward"] for r in final.learners}
    assert final.best == max(means, key=lambda i: (means[i], -i))
    assert f"best learner {final.best}" in out
    for i in range(n):
        assert "policy reloaded" not in log_of(tmp_path / run, i)


def test_eso_survivors_spend_a_dead_learners_share(tmp_path, endpoint, observed_run):
    # No period step moves t_stop in eso: the chief sends guide 0 again with the t_stop at which the
    # learners still running spend the rest of the budget (docs/design.md, "eso, drl, single").
    # Learners of eso never wait for each other, and the observer may connect seconds after they
    # started: the budget leaves learner 0 thousands of steps to go when learner 1 dies.
    run, n, budget = "it-eso-kill", 2, 6000
    p, obs = observed_run(run, n, budget, "--method", "eso", "--restarts", "0")
    obs.wait(lambda: any(r["learner"] == 1 and r["t"] >= 300 for st in obs.chief[-1:] for r in st.learners),
             120, "learner 1 at t = 300")
    os.kill(learner_pid(run, endpoint, 1), signal.SIGKILL)
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]  # the budget was spent: exit 0, not "no learner left"
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    final = obs.chief[-1]
    rows = {r["learner"]: r for r in final.learners}
    assert final.env_steps >= budget and rows[1]["alive"] is False
    assert rows[1]["t"] < budget // n  # killed before its own share was spent
    assert rows[0]["t"] > budget // n  # learner 0 ran past its own share
    with obs.lock:
        assert set(obs.guides) == {0} and obs.guides[0].t_stop > budget // n  # guide 0 again, t_stop moved


def test_drl_actors_act_with_the_learners_published_policy(tmp_path, observed_run):
    run, n, budget = "it-drl", 3, 1500
    p, obs = observed_run(run, n, budget, "--method", "drl")
    published: dict[int, str] = {}
    lock = threading.Lock()
    rejects = RejectCounter(__import__("logging").getLogger("test"))

    def on_policy(sample) -> None:
        pol = rejects.decode(PolicyReply, sample.payload.to_bytes())
        if pol is not None:
            with lock:
                published[pol.t] = params_digest(pol.params)

    sub = obs.session.declare_subscriber(Keys(run).drl_policy, on_policy)
    try:
        code, out = finish(p, timeout=300)
    finally:
        sub.undeclare()
    assert code == 0, out[-3000:]
    folder = tmp_path / run
    checked = 0
    for i in range(1, n):
        log = log_of(folder, i)
        assert f"actor {i} of run {run}" in log
        for t, pt, digest in re.findall(r"t = (\d+): acting with learner 0's policy of t = (\d+) \(phi (\w+)\)", log):
            t, pt = int(t), int(pt)
            # --actor-sync 1: the policy of t - 1 or later (learner 0 never waits for its actors: on a
            # loaded machine it can be ahead of one, whose policy is then from its own future).
            assert t - 1 <= pt, (i, t, pt)
            if pt in published:
                assert published[pt] == digest, (i, t, pt)
                checked += 1
        assert "0 updates" in log.splitlines()[-1] or re.search(r"done at t = \d+ \(\d+ env steps, 0 updates", log)
    assert checked >= 8, f"only {checked} actor policies matched against the learner's publications"
    assert len(set(published.values())) > 5, "the learner's policy should change as it learns"
    assert re.search(r"done at t = 500 \(500 env steps, [1-9]\d* updates", log_of(folder, 0))
    # One policy, evaluated once: the curve holds learner 0's evaluations only.
    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert rows and all(r["learner0"] and not r["learner1"] and not r["learner2"] for r in rows)


def test_single_is_one_learner_counting_its_own_steps(tmp_path, endpoint, procs):
    run = "it-single"
    p = local_sh(["--method", "single", "--env", "InvertedPendulum-v5", "--env-steps", "600", "--run", run,
                  "--endpoint", endpoint, "--run-dir", str(tmp_path), "--t-initial", "50", "--hidden", "32", "32",
                  "--eval-every", "300", "--eval-episodes", "2"])
    procs.append(p)
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    folder = tmp_path / run
    assert json.loads((folder / "config.json").read_text())["learners"] == 1
    assert not (folder / "learner1.log").exists()
    assert "done: 600 of 600 env steps" in out
    # N = 1: environment steps = t, and 1 update per time step from T_initial on (600 - 50 + 1).
    assert "done at t = 600 (600 env steps, 551 updates" in log_of(folder, 0)
    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert [int(r["env_steps"]) for r in rows] == [300, 600]


def test_single_refuses_more_than_one_learner(tmp_path, endpoint):
    p = local_sh(["--method", "single", "--learners", "2", "--run", "it-single2", "--endpoint", endpoint,
                  "--run-dir", str(tmp_path)])
    code, out = finish(p, timeout=120)
    assert code == 2
    assert "--method single is one learner alone: --learners must be 1, got 2" in out
