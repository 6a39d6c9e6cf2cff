"""Faults over real processes: each role killed with SIGKILL in turn mid-run, a whole run stopped with
Ctrl-C and resumed, and every wait ending on SIGTERM, not at its timeout (docs/design.md, "Checkpoints")."""

from __future__ import annotations

import csv
import json
import os
import random
import shutil
import signal
import subprocess
import time

import pytest
from conftest import (
    SMALL_RUN,
    child_pid,
    curve_is_continuous,
    end_of,
    evaluator_pid,
    events,
    finish,
    learner_pid,
    local_sh,
    module,
    pids_of,
    poll_until,
    wait_gone,
)

from experiments import pull
from proto.runtime import EXIT_INTERRUPTED
from proto.transport import token_present

pytestmark = pytest.mark.slow  # real runs: left out of the quick loop (pytest -m "not slow")

CHECKPOINTS = ["--checkpoint-steps", "200", "--snapshot-every", "2"]
# Every wait below is 60 s or longer (--peer-timeout, --barrier-timeout, the chief's 120 s for its learners)
# and polls its stop event at least once a second. A process gone within STOPPED of the signal ended its
# wait on the signal. The bound is loose on purpose: on a loaded machine the exit itself (a checkpoint,
# closing the Zenoh session) takes seconds, and a test asserts behaviour, not speed.
STOPPED = 15.0


def _restarted_after_kill(folder) -> set[str]:
    """The roles the launcher saw die of SIGKILL (exit -9) and started again from their checkpoints."""
    killed = {e["role"] for e in events(folder, "launch", "exited") if e["code"] == -9}
    return killed & {e["role"] for e in events(folder, "launch", "restarted")}


def _one(pids: list[int]) -> int:
    assert len(pids) == 1, pids
    return pids[0]


def test_killing_each_role_in_turn_the_run_still_spends_its_budget(tmp_path, endpoint, observed_run):
    run, n, budget = "it-faults", 2, 6000
    p, obs = observed_run(run, n, budget, *CHECKPOINTS)
    victims = (("learner1", lambda: learner_pid(run, endpoint, 1), 8),
               ("chief", lambda: _one(pids_of(run, endpoint, "-m chief")), 20),
               ("replay", lambda: _one(pids_of(run, endpoint, "-m replay")), 35))
    for _name, pid_of, at in victims:
        obs.wait(lambda at=at: max(obs.guides, default=-1) >= at, 240, f"guide {at}")
        pid = pid_of()
        os.kill(pid, signal.SIGKILL)
        wait_gone(pid, 10)
    code, out = finish(p, timeout=600)
    assert code == 0, out[-4000:]
    folder = tmp_path / run
    assert _restarted_after_kill(folder) >= {name for name, _, _ in victims}, out[-4000:]
    # t_stop shares what is left among the running learners rounded up (chief/logic.py), so after the
    # restarts the run may end up to n - 1 steps past its budget; never short of it.
    done = end_of(folder)["env_steps"]
    assert budget <= done < budget + n, out[-2000:]
    curve_is_continuous(folder, done)
    # The restarted chief took up the run where its checkpoint left it, and the learner its own.
    assert events(folder, "chief", "resumed")
    assert events(folder, "learner1", "resumed")
    # Before its first transition it asked the server how far D holds its predecessor's: the chief counts
    # that one's steps up to there, those after its last status included (Steps.held_t).
    assert events(folder, "learner1", "held")
    assert events(folder, "replay", "resumed_snapshot")
    # The loss bound: none. What the killed server had taken after its last snapshot, the learners still
    # held and sent again to the restarted one (learner/experience.py); D ends with every env step.
    assert events(folder, "replay", "final")[-1]["inserts"] == done
    assert not events(folder, "replay", "short")


def test_a_chief_killed_before_its_first_period_step_goes_on_from_the_start(tmp_path, endpoint, observed_run):
    # The chief checkpoints when guide 0 is out, not only at period steps: one killed before the first
    # (here at t = 2000 of 3000) is restored, and keeps the curve rows it wrote; a fresh one would
    # write curve.csv anew and count its learners' steps from 0.
    run, n, budget = "it-early-chief", 2, 6000
    p, obs = observed_run(run, n, budget, *CHECKPOINTS, "--period", "2000", "--eval-every", "500")
    folder = tmp_path / run
    curve = folder / "curve.csv"
    obs.wait(lambda: curve.exists() and len(curve.read_text().splitlines()) >= 3, 240, "two curve rows")
    marker = json.loads((folder / "checkpoints" / "chief" / "checkpoint.json").read_text())
    before = curve.read_text().splitlines()
    assert marker["period"] == 0 and not (folder / "periods.jsonl").read_text().strip()
    pid = _one(pids_of(run, endpoint, "-m chief"))
    os.kill(pid, signal.SIGKILL)
    wait_gone(pid, 10)
    code, out = finish(p, timeout=600)
    assert code == 0, out[-4000:]
    assert "chief" in _restarted_after_kill(folder), out[-4000:]
    assert [e["period"] for e in events(folder, "chief", "resumed")] == [0]
    done = end_of(folder)["env_steps"]
    assert budget <= done < budget + n, out[-2000:]
    curve_is_continuous(folder, done)
    assert curve.read_text().splitlines()[:len(before)] == before


def test_a_run_stopped_with_ctrl_c_resumes_and_finishes_without_counting_a_step_twice(tmp_path, endpoint,
                                                                                     observed_run, procs,
                                                                                     observer_factory, capsys):
    run, n, budget = "it-resume", 2, 4000
    p, obs = observed_run(run, n, budget, *CHECKPOINTS)
    obs.wait(lambda: max(obs.guides, default=-1) >= 15, 240, "guide 15")
    os.kill(p.pid, signal.SIGINT)
    code, out = finish(p, timeout=60)
    assert code == 130, out[-3000:]
    folder = tmp_path / run
    for name in ("chief", "learner0", "learner1", "replay"):
        assert (folder / "checkpoints" / name / "checkpoint.json").is_file(), name
    rows_before = list(csv.DictReader(open(folder / "curve.csv")))
    # The learners come back one by one. Learner 1 here only once learner 0 waits at its first barrier
    # after the checkpoint: the restored chief must wait for it there, not take the period with learner 0
    # alone (learner 1 would then join behind the run, skip time steps, and the run end past its budget).
    base = ["--learners", str(n), "--env-steps", str(budget), "--run", run, "--endpoint", endpoint,
            "--run-dir", str(tmp_path), *SMALL_RUN, *CHECKPOINTS, "--resume"]
    again = local_sh([*base, "--local-learners", "1"])
    procs.append(again)
    stopped_at = events(folder, "learner0", "checkpoint")[-1]["t"]
    period = int(SMALL_RUN[SMALL_RUN.index("--period") + 1])
    barrier = (stopped_at // period + 1) * period
    obs = observer_factory(run, endpoint)
    obs.wait(lambda: any(s.t >= barrier for s in obs.learners.get(0, [])), 240, f"learner 0 at t = {barrier}")
    late = module("learner", [*base, "--id", "1"])
    procs.append(late)
    code, out = finish(again, timeout=600)
    assert code == 0, out[-3000:]
    late_code, late_out = finish(late, timeout=60)
    assert late_code == 0, late_out[-3000:]
    assert not events(folder, "learner1", "behind"), late_out[-3000:]
    assert end_of(folder)["env_steps"] == budget
    curve_is_continuous(folder, budget)
    rows = list(csv.DictReader(open(folder / "curve.csv")))
    assert rows[:len(rows_before)] == rows_before  # the rows written before the stop stay as they were
    # Both learners' reports in the first period after the checkpoint, and no step taken without one.
    first = next(json.loads(x) for x in open(folder / "periods.jsonl") if json.loads(x)["t"] == barrier)
    assert sorted(first["reports"]) == ["0", "1"], first

    # `python -m experiments pull` reads what the run left: each learner's terms of eq. (6) at its last
    # checkpoint, on states of the buffer's snapshot; the best learner has no IPE term.
    rows = pull.learner_rows(folder, 200)
    assert [r[0] for r in rows] == [0, 1] and all(r[1] > 0 for r in rows)
    if len({r[1] for r in rows}) == 1:  # one guide for both: exactly one of them is its best
        assert sum(r[3] for r in rows) == 1
    for _, _, beta, best, terms in rows:
        assert terms.grad_q > 0 and terms.dq_da > 0
        if not best:
            assert terms.distance > 0 and terms.ratio > 0 and terms.dpull_da > 0 and beta > 0
    capsys.readouterr()
    assert pull.main([str(folder), "--states", "200"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| learner | t | beta |") and len(table) == 4


def test_a_stop_while_evaluations_are_in_flight_loses_no_curve_row(tmp_path, endpoint, observed_run, procs):
    # The race a resumed run once lost a row to: the learner's evaluation of t = 600 was still in its
    # evaluation process when Ctrl-C came, and the checkpoint counted it as done. Forced here: the
    # evaluation process is frozen before the first evaluation, so every evaluation is in flight at the
    # stop; the resumed learner evaluates them again (the same phi and seeds) and the curve is whole.
    run, budget = "it-eval-race", 1500
    flags = ["--method", "single", "--eval-every", "300", "--checkpoint-steps", "200"]
    p, obs = observed_run(run, 1, budget, *flags)
    obs.wait(lambda: any(s.t >= 1 for s in obs.learners.get(0, [])), 240, "learner 0 running")
    evaluator = evaluator_pid(learner_pid(run, endpoint, 0))
    os.kill(evaluator, signal.SIGSTOP)
    obs.wait(lambda: any(s.t >= 700 for s in obs.learners.get(0, [])), 240, "learner 0 past t = 600")
    assert obs.learners[0][-1].evals == 0  # evaluations 1 and 2 are in flight
    os.kill(p.pid, signal.SIGINT)
    code, out = finish(p, timeout=60)
    assert code == 130, out[-3000:]
    folder = tmp_path / run
    assert not list(csv.DictReader(open(folder / "curve.csv")))
    again = local_sh(["--learners", "1", "--env-steps", str(budget), "--run", run, "--endpoint", endpoint,
                      "--run-dir", str(tmp_path), *SMALL_RUN, *flags, "--resume"])
    procs.append(again)
    code, out = finish(again, timeout=300)
    assert code == 0, out[-3000:]
    curve_is_continuous(folder, budget)
    assert [int(r["env_steps"]) for r in csv.DictReader(open(folder / "curve.csv"))] == [300, 600, 900, 1200, 1500]
    in_flight = [(e["index"], e["t"]) for e in events(folder, "learner0", "eval_in_flight")]
    assert len(in_flight) >= 2 and in_flight == [(k, 300 * k) for k in range(1, len(in_flight) + 1)], in_flight


def _exits_within(proc: int | subprocess.Popen, seconds: float) -> float:
    """SIGTERM `proc` and the seconds it took to end, at most `seconds`. A Popen must end with
    EXIT_INTERRUPTED; one that outlives them is asked for its threads' stacks (SIGUSR2, proto.runtime)
    and killed; either failure carries its output."""
    pid = proc if isinstance(proc, int) else proc.pid
    t0 = time.monotonic()
    os.kill(pid, signal.SIGTERM)
    if isinstance(proc, int):
        wait_gone(pid, seconds)
        return time.monotonic() - t0
    try:
        out, _ = proc.communicate(timeout=seconds)
    except subprocess.TimeoutExpired:
        os.kill(pid, signal.SIGUSR2)
        try:
            out, _ = proc.communicate(timeout=2)
        except subprocess.TimeoutExpired:
            os.killpg(pid, signal.SIGKILL)
            out, _ = proc.communicate()
        raise AssertionError(f"process {pid} still ran {seconds:.0f} s after SIGTERM; its output:\n"
                             f"{out[-12000:]}") from None
    assert proc.returncode == EXIT_INTERRUPTED, f"exit {proc.returncode}; its output:\n{out[-12000:]}"
    return time.monotonic() - t0


def test_every_wait_ends_on_sigterm(endpoint, procs, tmp_path, observer_factory):
    """A learner waiting for its chief, a learner waiting for guide 0 (its chief waits for the second
    learner), the chief waiting for its learners, and the replay server waiting for its chief."""
    base = ["--run", "it-term", "--endpoint", endpoint, "--run-dir", str(tmp_path), *SMALL_RUN, "--learners", "2"]
    replay = module("replay", base)
    procs.append(replay)
    obs = observer_factory("it-term", endpoint)  # waits for the replay server, the run's router
    lonely = module("learner", [*base, "--id", "1"])
    procs.append(lonely)
    poll_until(lambda: events(tmp_path / "it-term", "learner1", "waiting_for_chief"), 60, "learner 1 waiting")
    assert _exits_within(lonely, STOPPED) < STOPPED  # waiting for a chief that is not there

    chief = module("chief", base)
    procs.append(chief)
    learner = module("learner", [*base, "--id", "0"])
    procs.append(learner)
    key = obs.keys.alive("learner", 0)  # declared just before it asks for guide 0
    deadline = time.monotonic() + 120
    while not token_present(obs.session, key, timeout=1.0):
        assert time.monotonic() < deadline, "learner 0 never declared its token"
    assert _exits_within(learner, STOPPED) < STOPPED  # waiting for guide 0
    assert _exits_within(chief, STOPPED) < STOPPED  # waiting for its second learner (--start-timeout)
    assert _exits_within(replay, STOPPED) < STOPPED


def test_a_learner_at_the_barrier_ends_on_sigterm(tmp_path, endpoint, observed_run):
    run = "it-barrier-term"
    p, obs = observed_run(run, 2, 1_000_000, *CHECKPOINTS)
    obs.wait(lambda: max(obs.guides, default=-1) >= 3, 240, "guide 3")
    chief = _one(pids_of(run, endpoint, "-m chief"))
    os.kill(chief, signal.SIGSTOP)  # no guide comes: both learners wait at their next barrier
    try:
        victim = learner_pid(run, endpoint, 0)
        obs.wait(lambda: obs.learners[0][-1].phase == "wait", 60, "learner 0 at the barrier")
        assert _exits_within(victim, STOPPED) < STOPPED  # and the checkpoint it writes on its way out
    finally:
        os.kill(chief, signal.SIGCONT)


def _power_cut(tmp_path, endpoint, procs, run: str, budget: int, *extra: str) -> tuple[list[str], int]:
    """One learner's run SIGKILLed whole (a power cut) once its checkpoint is at t >= 1000 and before
    the buffer's first snapshot (due after 10^5 s): the run's flags and the checkpoint's t."""
    folder = tmp_path / run
    args = ["--learners", "1", "--env-steps", str(budget), "--run", run, "--endpoint", endpoint,
            "--run-dir", str(tmp_path), *SMALL_RUN, "--checkpoint-steps", "500", "--snapshot-every", "100000",
            *extra]
    p = local_sh(args)
    procs.append(p)

    def checkpointed() -> int:
        marker = folder / "checkpoints" / "learner0" / "checkpoint.json"
        try:
            return int(json.loads(marker.read_text())["t"])
        except (OSError, ValueError, KeyError):
            return -1

    poll_until(lambda: checkpointed() >= 1000, 300, "learner 0's checkpoint at t = 1000")
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert not (folder / "checkpoints" / "replay" / "checkpoint.json").exists()  # D has no snapshot
    return args, checkpointed()


def _skipped(folder, role: str) -> int:
    """Time steps a resumed learner skipped: the chief's checkpoint was at a later period than the
    learner's, so it took the run's clock from the guide (docs/design.md, "Resuming a whole run"). The
    killed process took them, and their transitions died with a D that had no log of them."""
    return sum(e["guide_t"] - e["t"] for e in events(folder, role, "behind"))


def test_a_run_killed_hard_and_resumed_loses_no_checkpointed_transition(tmp_path, endpoint, procs):
    """Every process SIGKILLed (a power cut) before the buffer's first snapshot (due after 10^5 s), and no
    insert log, so D comes back empty; the learner sends again every transition up to its checkpoint,
    which it kept there, and D ends with one transition for each time step of the learner's final history
    (less the steps it skipped where the chief's checkpoint was ahead of its own)."""
    run = "it-hard"
    folder = tmp_path / run
    args, at = _power_cut(tmp_path, endpoint, procs, run, 4000, "--no-journal")

    again = local_sh([*args, "--resume"])
    procs.append(again)
    code, out = finish(again, timeout=600)
    assert code == 0, out[-3000:]
    assert [e["t"] for e in events(folder, "learner0", "resumed")] == [at]
    sent = [(e["transitions"], e["after"]) for e in events(folder, "learner0", "sent_again") if e["of"] == "checkpoint"]
    assert sent == [(at, -1)], sent  # transitions 0 .. at-1, each once
    history = events(folder, "learner0", "done")[-1]["t"] - _skipped(folder, "learner0")
    size = events(folder, "replay", "final")[-1]["size"]
    assert size == history, (size, history)
    # What the chief tells the buffer to expect is that history too: the first process's steps after its
    # checkpoint, taken again by the second or skipped, are not owed (the buffer would wait and exit 5).
    expected = events(folder, "replay", "exit_requested")[-1]["expected"]
    assert expected == history and not events(folder, "replay", "short")


def test_a_run_killed_hard_comes_back_with_d_from_its_insert_log(tmp_path, endpoint, procs):
    """The same power cut with the insert log on (the default): the restarted server rebuilds D from the
    log, so the learner sends again only what was not yet on disk (at most a second of it), not its
    checkpoint's whole history, and D ends with one transition for each time step of the final history."""
    run = "it-hard-log"
    folder = tmp_path / run
    args, at = _power_cut(tmp_path, endpoint, procs, run, 4000)

    again = local_sh([*args, "--resume"])
    procs.append(again)
    code, out = finish(again, timeout=600)
    assert code == 0, out[-3000:]
    recovered = events(folder, "replay", "resumed_log")[0]["transitions"]
    assert recovered > 0
    # The checkpoint's transitions the log lacked (those of its last second before the checkpoint, if
    # the kill came within a second of it), and no more.
    resent = [e["transitions"] for e in events(folder, "learner0", "sent_again") if e["of"] == "checkpoint"]
    assert sum(resent) == max(0, at - recovered), (resent, at, recovered)
    final_t = events(folder, "learner0", "done")[-1]["t"]
    # D holds the final history and the killed process's steps after its checkpoint that reached the log
    # (real transitions, taken again by its successor or skipped by it; the budget counts them once).
    history = final_t - at - _skipped(folder, "learner0")  # the successor's own steps
    assert events(folder, "replay", "final")[-1]["size"] == max(recovered, at) + history
    assert not events(folder, "replay", "short")
    assert json.loads((folder / "end.json").read_text())["transitions_lost"] == 0


def test_a_run_whose_d_lost_transitions_says_so(tmp_path, endpoint, procs):
    """The power cut again, and then the buffer's files deleted before the resume (a lost disk): the
    learner's checkpoint holds only what was not yet durable, so D ends short; the run says by how much,
    in its last line and end.json, and exits with code 5 (docs/faults.md ("Exit codes"))."""
    run, budget = "it-lost", 4000
    folder = tmp_path / run
    args, _ = _power_cut(tmp_path, endpoint, procs, run, budget)
    shutil.rmtree(folder / "checkpoints" / "replay-log")
    shutil.rmtree(folder / "checkpoints" / "replay", ignore_errors=True)

    again = local_sh([*args, "--resume"])
    procs.append(again)
    code, out = finish(again, timeout=600)
    assert code == 5, out[-3000:]
    end = json.loads((folder / "end.json").read_text())
    assert end["exit"] == 5 and end["env_steps"] >= budget
    assert end["transitions_lost"] > 0
    assert end["transitions_lost"] == end["transitions_promised"] - end["transitions_held"]
    assert events(folder, "chief", "ended")[-1]["transitions_lost"] == end["transitions_lost"]


def test_a_learner_done_at_its_t_stop_sends_again_to_a_server_back_from_a_crash(tmp_path, endpoint, observed_run):
    """eso, two learners, no insert log and no snapshot before the end, so a crashed server comes back with
    D empty. Learner 1 is held short of its t_stop (its env process stopped) and learner 0 is done and
    waiting at its own when the server is killed: learner 0 has no transition left to send, and still
    sends again, once the server is back, everything it kept; D ends with every promised transition."""
    run, n, budget = "it-done-resend", 2, 6000
    p, obs = observed_run(run, n, budget, "--method", "eso", "--env-process", "on", "--no-journal",
                          "--snapshot-every", "100000")
    folder = tmp_path / run

    def last(i: int):
        return obs.learners[i][-1] if obs.learners.get(i) else None

    obs.wait(lambda: last(1) is not None and last(1).t >= 300, 240, "learner 1 at t = 300")
    env1 = child_pid(learner_pid(run, endpoint, 1), "ipe-env")
    os.kill(env1, signal.SIGSTOP)
    try:
        obs.wait(lambda: last(0) is not None and last(0).phase == "done", 240, "learner 0 at its t_stop")
        server = _one(pids_of(run, endpoint, "-m replay"))
        os.kill(server, signal.SIGKILL)
        wait_gone(server, 10)
        poll_until(lambda: any(e["of"] == "lapse" for e in events(folder, "learner0", "sent_again")), 120,
                   "learner 0, done, sending again what it kept")
    finally:
        os.kill(env1, signal.SIGCONT)
    code, out = finish(p, timeout=600)
    assert code == 0, out[-3000:]
    [again] = [e for e in events(folder, "learner0", "sent_again") if e["of"] == "lapse"]
    assert again["after"] == -1 and again["transitions"] == budget // n  # D came back empty: all of them
    end = end_of(folder)
    assert end["transitions_lost"] == 0 and end["transitions_held"] >= end["transitions_promised"], end
    assert not events(folder, "replay", "short")


CHAOS_SEED = int(os.environ.get("IPE_CHAOS_SEED", "20261218"))


def test_a_seeded_chaos_of_kills_loses_nothing(tmp_path, endpoint, observed_run):
    """SIGKILLs one after another, by a seeded schedule (IPE_CHAOS_SEED): learner 2 after it has sent
    transitions but before its first checkpoint, the replay server twice before any snapshot, then a
    role drawn at random, each kill 2000-4000 of the run's environment steps after the one before. The
    run spends its budget once, its curve has no gap and no duplicate, no log holds a traceback, and D
    holds every promised transition."""
    rng = random.Random(CHAOS_SEED)
    run, n, budget = "it-chaos", 3, 45000
    # The first period step (the first checkpoint) at t = 2000; no snapshot of D before the end.
    p, obs = observed_run(run, n, budget, "--period", "2000", "--restarts", "20", "--snapshot-every", "100000",
                          "--checkpoint-steps", "2000")
    folder = tmp_path / run
    pid_of = {"chief": lambda: _one(pids_of(run, endpoint, "-m chief")),
              "replay": lambda: _one(pids_of(run, endpoint, "-m replay")),
              **{f"learner{i}": (lambda i=i: learner_pid(run, endpoint, i)) for i in range(n)}}
    plan = ["learner2", "replay", "replay", *(rng.choice(sorted(pid_of)) for _ in range(3))]
    # Paced by the run's environment steps, not by the clock (15-30 s apart at this machine's usual
    # pace): on a faster host a clock's schedule outlasted the run and its last kills never came.
    gaps = [rng.randint(2000, 4000) for _ in plan[1:]]
    schedule: list[str] = []

    def run_steps() -> int:
        """The chief's count of the run's env steps, the most it has said (a restored chief says less)."""
        with obs.lock:
            return max((c.env_steps for c in obs.chief), default=0)

    def steps_at_least(target: int) -> bool:
        assert p.poll() is None, "the run ended before the schedule did"
        return run_steps() >= target

    try:
        obs.wait(lambda: any(s.t >= 300 for s in obs.learners.get(2, [])), 240, "learner 2 past t = 300")
        assert not (folder / "checkpoints" / "learner2" / "checkpoint.json").exists()
        for k, victim in enumerate(plan):
            if k:
                target = run_steps() + gaps[k - 1]
                poll_until(lambda target=target: steps_at_least(target), 300, f"the run at {target} env steps")
            pid = _wait_for_pid(pid_of[victim], p)
            os.kill(pid, signal.SIGKILL)
            wait_gone(pid, 10)
            schedule.append(f"{victim} at {time.strftime('%H:%M:%S')}")
        code, out = finish(p, timeout=900)
        assert code == 0, out[-4000:]
        assert _restarted_after_kill(folder) >= set(plan)
        done = end_of(folder)["env_steps"]
        assert budget <= done < budget + n, out[-2000:]
        curve_is_continuous(folder, done)
        for log in [*folder.glob("*.log"), *folder.glob("*.out")]:
            assert "Traceback" not in log.read_text(), f"{log.name}:\n{log.read_text()[-3000:]}"
        end = json.loads((folder / "end.json").read_text())
        assert end["transitions_lost"] == 0 and end["transitions_held"] >= end["transitions_promised"], end
        assert not events(folder, "replay", "short")
    except AssertionError as exc:
        raise AssertionError(f"chaos seed {CHAOS_SEED} (IPE_CHAOS_SEED), plan {plan}, gaps "
                             f"{[round(g, 1) for g in gaps]}, done so far {schedule}: {exc}") from exc


def _wait_for_pid(pid_of, p) -> int:
    """The victim's pid once it is up again (local.sh restarts it after a backoff)."""
    found: list[int] = []

    def up() -> bool:
        assert p.poll() is None, "the run ended before the schedule did"
        try:
            found.append(pid_of())
        except AssertionError:
            return False
        return True

    poll_until(up, 60, "the victim to be running")
    return found[-1]
