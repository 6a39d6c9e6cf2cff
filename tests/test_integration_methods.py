"""The parallel methods of section 4.3 (--method reload|eso|drl|single) as whole runs: real processes
over loopback Zenoh, each checked on what defines it."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading

import pytest
from conftest import child_pid, end_of, events, finish, learner_pid, local_sh

from proto import DistanceReport, Keys, PolicyReply, RejectCounter, params_digest

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def test_reload_copies_phi_b_into_every_other_learner_bit_for_bit(tmp_path, observed_run):
    run, n, budget, m = "it-reload", 2, 1600, 100
    p, obs = observed_run(run, n, budget, "--method", "reload", "--period", str(m))
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    with obs.lock:
        guides = dict(obs.guides)
    periods = budget // n // m
    assert sorted(k for k in guides if k > 0) == list(range(1, periods + 1))
    folder = tmp_path / run
    chosen = {e["period"]: (e["best"], e["phi"]) for e in events(folder, "chief", "phi_b")}
    for k in range(1, periods + 1):
        g = guides[k]
        assert 0 <= g.best < n
        assert g.beta == 1.0, "reload has no augmented loss: beta stays at its initial value"
        want = params_digest(g.params)
        assert chosen[k] == (g.best, want)
        for i in range(n):
            got = [(e["source"], e["phi"]) for e in events(folder, f"learner{i}", "reloaded") if e["period"] == k]
            if i == g.best:
                assert got == [], f"the best learner {i} reloaded its own policy in period {k}"
            else:
                # The policy the learner holds after the reload, hashed there: phi^b exactly.
                assert got == [(g.best, want)], (k, i, got)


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
    means = {r.learner: r.mean_reward for r in final.learners}
    assert final.best == max(means, key=lambda i: (means[i], -i))
    assert events(tmp_path / run, "chief", "ended")[-1]["best"] == final.best
    for i in range(n):
        assert not events(tmp_path / run, f"learner{i}", "reloaded")


def test_eso_survivors_spend_a_dead_learners_share(tmp_path, endpoint, observed_run):
    # No period step moves t_stop in eso: the chief sends a budget with the t_stop at which the
    # learners still running spend the rest of it (docs/design.md, "eso, drl, single").
    # Learners of eso never wait for each other, and the observer may connect seconds after they
    # started: the budget leaves learner 0 thousands of steps to go when learner 1 dies.
    run, n, budget = "it-eso-kill", 2, 6000
    p, obs = observed_run(run, n, budget, "--method", "eso", "--restarts", "0")
    obs.wait(lambda: any(r.learner == 1 and r.t >= 300 for st in obs.chief[-1:] for r in st.learners),
             120, "learner 1 at t = 300")
    os.kill(learner_pid(run, endpoint, 1), signal.SIGKILL)
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]  # the budget was spent: exit 0, not "no learner left"
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    final = obs.chief[-1]
    rows = {r.learner: r for r in final.learners}
    assert final.env_steps >= budget and rows[1].alive is False
    assert rows[1].t < budget // n  # killed before its own share was spent
    assert rows[0].t > budget // n  # learner 0 ran past its own share
    with obs.lock:
        assert not obs.guides  # eso publishes no guide: guide 0 goes by query
        assert obs.budgets and obs.budgets[-1].t_stop > budget // n and obs.chief[-1].t_stop == obs.budgets[-1].t_stop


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
        assert [e["role"] for e in events(folder, f"learner{i}", "role")] == ["actor"]
        for e in events(folder, f"learner{i}", "acting_with"):
            t, pt, digest = e["t"], e["policy_t"], e["phi"]
            # --actor-sync 1: the policy of t - 1 or later (learner 0 never waits for its actors: on a
            # loaded machine it can be ahead of one, whose policy is then from its own future).
            assert t - 1 <= pt, (i, t, pt)
            if pt in published:
                assert published[pt] == digest, (i, t, pt)
                checked += 1
        assert [e["updates"] for e in events(folder, f"learner{i}", "done")] == [0]
    assert checked >= 8, f"only {checked} actor policies matched against the learner's publications"
    assert len(set(published.values())) > 5, "the learner's policy should change as it learns"
    (done,) = events(folder, "learner0", "done")
    assert done["t"] == 500 and done["env_steps"] == 500 and done["updates"] > 0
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
    assert end_of(folder)["env_steps"] == 600
    # N = 1: environment steps = t, and 1 update per time step from T_initial on (600 - 50 + 1).
    assert [(e["t"], e["env_steps"], e["updates"]) for e in events(folder, "learner0", "done")] == [(600, 600, 551)]
    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert [int(r["env_steps"]) for r in rows] == [300, 600]


def test_single_refuses_more_than_one_learner(tmp_path, endpoint):
    p = local_sh(["--method", "single", "--learners", "2", "--run", "it-single2", "--endpoint", endpoint,
                  "--run-dir", str(tmp_path)])
    code, out = finish(p, timeout=120)
    assert code == 2
    assert "--method single is one learner alone: --learners must be 1, got 2" in out


# The survivor race (docs/design.md, "Budget"): a learner reaches its t_stop just as another dies short
# of its own. The one at its t_stop waits for the chief's word, and the chief gives the dead learner's
# share to those still there: the run spends its budget every time. Per method: its N, budget, and
# extra flags (ipe: a period of 1000, so that 900 steps of the last partial period run after the last
# guide; single: its learner is the victim, started again from its checkpoint). Learners act in an env
# process, so that freezing that process holds a learner back with its Zenoh session alive (no lease
# runs out, however slow the machine).
RACE = {
    "eso": (2, 6000, ["--restarts", "0"]),
    "drl": (2, 6000, ["--restarts", "0"]),
    "ipe": (2, 5800, ["--restarts", "0", "--period", "1000"]),
    "single": (1, 3000, ["--restarts", "1", "--checkpoint-steps", "1000"]),
}


@pytest.mark.parametrize("method", sorted(RACE))
def test_a_learner_at_its_t_stop_spends_the_share_of_one_that_dies_then(tmp_path, endpoint, observed_run, method):
    n, budget, extra = RACE[method]
    run, t_stop = f"it-race-{method}", budget // n
    p, obs = observed_run(run, n, budget, "--method", method, "--env-process", "on", *extra)

    def last(i: int):
        return obs.learners[i][-1] if obs.learners.get(i) else None

    def at_least(i: int, t: int) -> bool:
        st = last(i)
        return st is not None and st.t >= t

    def env_of(i: int) -> int:
        obs.wait(lambda: at_least(i, 1), 240, f"learner {i} at t = 1")
        return child_pid(learner_pid(run, endpoint, i), "ipe-env")

    if method == "single":
        # Frozen past its checkpoint at 2000 and killed short of its t_stop: a status every 0.2 s at most a
        # few hundred steps apart, against the 1000 steps left after 2000.
        held = env_of(0)
        victim = learner_pid(run, endpoint, 0)
        obs.wait(lambda: at_least(0, 2001), 240, "learner 0 at t = 2001")
        os.kill(held, signal.SIGSTOP)
        assert last(0).phase != "done"
        os.kill(victim, signal.SIGKILL)
        os.kill(held, signal.SIGKILL)
    else:
        envs = {i: env_of(i) for i in range(n)}
        victim = learner_pid(run, endpoint, 1)
        if method == "ipe":
            # Learner 1 must be held past the last guide before t_stop (guide 2, t = 2000) with learner 0
            # free. A barrier holds a learner while the other is frozen short of it, so the two leapfrog:
            # the one waiting at guide k is frozen (its env, its process still waiting) and the other
            # thawed, which completes the barrier and goes on to guide k + 1, where it waits in turn.
            # Only the first freeze, at t >= 1 and 1000 steps short of guide 1, is a matter of timing.
            m, guides = 1000, (t_stop - 1) // 1000
            held, runner = (1, 0) if guides % 2 == 0 else (0, 1)  # learner 1 is the last one held
            os.kill(envs[held], signal.SIGSTOP)
            for k in range(1, guides + 1):
                obs.wait(lambda r=runner, k=k: last(r).phase == "wait" and last(r).t == k * m, 120,
                         f"learner {runner} waiting at guide {k}")
                os.kill(envs[runner], signal.SIGSTOP)
                os.kill(envs[held], signal.SIGCONT)
                held, runner = runner, held
            assert held == 1
        else:
            # eso's learners never wait for each other, and drl's learner 0 never waits for its actors:
            # learner 1, frozen thousands of steps short of its t_stop, is held there; learner 0 goes on.
            obs.wait(lambda: at_least(1, 300), 240, "learner 1 at t = 300")
            os.kill(envs[1], signal.SIGSTOP)
        obs.wait(lambda: last(0).phase == "done", 120, "learner 0 at its t_stop")
        assert last(0).t == t_stop and last(1).t < t_stop and last(1).phase != "done"
        os.kill(victim, signal.SIGKILL)
        os.kill(envs[1], signal.SIGKILL)
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]  # the budget was spent: exit 0, not "the run ended with ... env steps"
    obs.wait(lambda: obs.chief and obs.chief[-1].phase == "done", 20, "the chief's final status")
    # Spent once: t_stop is rounded up per learner, so at most n - 1 steps past the budget. single's
    # successor went on from its checkpoint at 2000, behind its predecessor: it takes the steps after
    # 2000 again, each counted once, so its t_stop stays the budget's 3000.
    assert budget <= obs.chief[-1].env_steps < budget + n, obs.chief[-1]
    spread = [(e["learners"], e["old"], e["new"]) for e in events(tmp_path / run, "chief", "t_stop_spread")]
    if method == "single":
        assert spread == [] and last(0).t == t_stop, (spread, last(0))
    else:
        # learner 0, waiting at its t_stop, was given learner 1's share and took it
        assert any(who == [0] and old == t_stop for who, old, _ in spread), spread
        assert any(e["t"] == t_stop for e in events(tmp_path / run, "learner0", "t_stop_moved"))
        assert last(0).t > t_stop
