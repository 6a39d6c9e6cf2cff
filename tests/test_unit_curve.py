"""The chief's curve (chief/curve.py): which evaluations it waits for before it writes a row, by index.

Each Zenoh subscription calls back on a thread of its own, so a learner's final status can reach the
chief before the evaluation result it published just before; and a restored learner sends its last
results again, which its count of results published leaves out."""

from __future__ import annotations

import itertools
import json

import msgspec
import pytest

from chief.curve import Curve
from chief.learners import Learners
from chief.records import RunRecords
from proto import DecodeError, EvalResult, Steps


class _Alive:
    """The live ids, as the chief's AliveSet gives them (a fake: this tests one class)."""

    def __init__(self, ids: set[int]):
        self.ids = ids

    def snapshot(self) -> set[int]:
        return set(self.ids)

    def refresh(self) -> None:
        pass

    def undeclare(self) -> None:
        pass


def _curve(tmp_path, n: int = 1) -> tuple[Curve, Learners, RunRecords]:
    learners = Learners(n, 10, _Alive(set(range(n))))
    records = RunRecords(tmp_path, n)
    return Curve(learners, set(range(n)), records), learners, records


_SEQ = itertools.count(1)


def _status(i: int, t: int, phase: str, evals: int, eval_index: int, inc: str = "a",
            env_steps: int | None = None, eval_from: int = 0) -> Steps:
    """Learner i's step account as its sender would send it next (seq rising). `evals`: what the status
    of the same instant would say it published itself (not part of the account). `env_steps`: the
    incarnation's own steps (t when it began at t = 0)."""
    steps = t if env_steps is None else env_steps
    return Steps(learner=i, incarnation=inc, seq=next(_SEQ), born=0.0, t=t, env_steps=steps, transitions_sent=steps,
                 eval_index=eval_index, eval_from=eval_from, done=phase == "done")


def _eval(i: int, index: int, mean: float, t: int | None = None) -> EvalResult:
    t = 300 * index if t is None else t
    return EvalResult(learner=i, index=index, t=t, env_steps=t, mean_return=mean, returns=[mean])


def _rows(tmp_path) -> list[list[str]]:
    return [line.split(",") for line in (tmp_path / "curve.csv").read_text().splitlines()[1:]]


def test_a_final_status_ahead_of_its_evaluation_holds_the_last_row(tmp_path):
    curve, learners, records = _curve(tmp_path)
    for k in (1, 2, 3):
        curve.add(0, _eval(0, k, 10.0 * k))
    # "done" with evaluation 4 published, its result not here yet: the chief waits for it.
    learners.steps(0, _status(0, 1200, "done", evals=4, eval_index=4))
    curve.write()
    assert [r[0] for r in _rows(tmp_path)] == ["1", "2", "3"]
    assert curve.owed() == 1
    curve.add(0, _eval(0, 4, 60.5))
    assert curve.owed() == 0
    curve.write()
    records.close()
    assert [(r[0], r[2]) for r in _rows(tmp_path)] == [("1", "10.0"), ("2", "20.0"), ("3", "30.0"), ("4", "60.5")]


def test_a_restored_learners_results_sent_again_do_not_stand_for_a_new_one(tmp_path):
    # Restored after evaluation 1: it sends 1 again, then publishes 2, 3 and 4 (evals counts these 3).
    curve, learners, records = _curve(tmp_path)
    for k in (1, 2, 3):
        curve.add(0, _eval(0, k, 10.0 * k))
    learners.steps(0, _status(0, 1200, "done", evals=3, eval_index=4))
    assert curve.owed() == 1  # a count would say 3 of 3 are here
    curve.write()
    assert len(_rows(tmp_path)) == 3
    curve.add(0, _eval(0, 4, 40.0))
    curve.write()
    records.close()
    assert [r[0] for r in _rows(tmp_path)] == ["1", "2", "3", "4"]


def test_a_restored_chief_counts_the_rows_it_wrote_as_held(tmp_path):
    # Rows 1-3 were written before the chief's restart; the learner sends 3 again and then 4.
    curve, learners, records = _curve(tmp_path)
    curve.resume([["1", "300", "10.0", "10.0"], ["2", "600", "20.0", "20.0"], ["3", "900", "30.0", "30.0"]])
    learners.view[0].evals = {1: 10.0, 2: 20.0, 3: 30.0}  # as its checkpoint restored them
    learners.steps(0, _status(0, 1200, "done", evals=1, eval_index=4))
    assert curve.owed() == 1
    curve.add(0, _eval(0, 3, 30.0))
    curve.write()
    assert _rows(tmp_path) == []  # 3 was written by its predecessor; 4 is still on its way
    curve.add(0, _eval(0, 4, 40.0))
    assert curve.owed() == 0
    curve.write()
    records.close()
    assert [r[0] for r in _rows(tmp_path)] == ["4"]


def test_a_row_waits_for_every_live_learner_and_not_for_one_past_it(tmp_path):
    curve, learners, records = _curve(tmp_path, n=2)
    curve.add(0, _eval(0, 1, 5.0))
    learners.steps(0, _status(0, 300, "run", evals=1, eval_index=1))
    learners.steps(1, _status(1, 200, "run", evals=0, eval_index=0))
    curve.write()
    assert _rows(tmp_path) == []  # learner 1 is alive and short of evaluation 1
    curve.add(1, _eval(1, 2, 7.0))  # learner 1 went past 1 (it joined late): row 1 goes without it,
    curve.write()
    assert _rows(tmp_path) == []  # once its status says it is past row 1's t = 300 too
    learners.steps(1, _status(1, 600, "run", evals=1, eval_index=2, env_steps=200))
    curve.write()
    assert [r[0] for r in _rows(tmp_path)] == ["1"]
    assert _rows(tmp_path)[0][3:] == ["5.0", ""]
    # Row 2 waits for learner 0, alive and running; once it is gone, row 2 goes without it.
    learners.alive.ids = {1}
    curve.write()
    records.close()
    assert [r[0] for r in _rows(tmp_path)] == ["1", "2"]


def test_a_hostile_index_in_an_account_costs_nothing(tmp_path):
    curve, learners, _ = _curve(tmp_path)
    curve.add(0, _eval(0, 1, 5.0))
    learners.steps(0, _status(0, 300, "done", evals=1, eval_index=10**18))
    assert curve.owed() == 10**18 - 1  # counted, not enumerated
    learners.steps(0, _status(0, 300, "done", evals=1, eval_index=0))
    assert curve.owed() == 0
    with pytest.raises(DecodeError, match="eval_index"):  # below 0: refused on the wire
        Steps.decode(msgspec.msgpack.encode({**msgspec.to_builtins(_status(0, 300, "done", 1, 0)), "eval_index": -7}))


def test_a_row_waits_until_every_live_learner_has_said_how_far_it_is(tmp_path):
    # A chief restored from its checkpoint at the run's start knows no learner's incarnation yet: an
    # evaluation result that comes before the learners' statuses must not make a row of 0 env steps.
    curve, learners, records = _curve(tmp_path, n=2)
    curve.add(0, _eval(0, 1, 5.0))
    curve.add(1, _eval(1, 1, 6.0))
    curve.write()
    assert _rows(tmp_path) == []
    learners.steps(0, _status(0, 400, "run", evals=1, eval_index=1))
    curve.write()
    assert _rows(tmp_path) == []  # learner 1 not heard yet
    learners.steps(1, _status(1, 400, "run", evals=1, eval_index=1))
    curve.write()
    records.close()
    assert _rows(tmp_path) == [["1", "600", "6.0", "5.0", "6.0"]]  # both at t = 300 of their counts


def test_a_chief_restored_from_the_save_before_its_rows_counts_no_fewer_steps_than_they_did(tmp_path):
    # Learner 1's incarnation "c0" takes 500 steps and dies between two of the chief's period steps; row 1
    # counts them. A chief killed then and restored from a checkpoint older than row 1 would not know c0
    # and write row 2 with fewer steps than row 1 (seen in the seeded chaos test: 3425, then 3334).
    curve, learners, records = _curve(tmp_path, n=2)
    learners.steps(0, _status(0, 0, "run", 0, 0))
    learners.steps(1, _status(1, 0, "run", 0, 0, inc="c0"))
    at_start = json.loads(json.dumps(learners.state_dict()))  # as the checkpoint writes it
    learners.steps(1, _status(1, 500, "run", 0, 0, inc="c0"))
    learners.alive.ids = {0}
    learners.steps(0, _status(0, 600, "run", 1, 1))
    saved: list[dict] = []
    curve.write(before=lambda: saved.append(json.loads(json.dumps(learners.state_dict()))))
    assert saved == [] and _rows(tmp_path) == []  # no row ready: no save
    curve.add(0, _eval(0, 1, 5.0, t=600))
    curve.write(before=lambda: saved.append(json.loads(json.dumps(learners.state_dict()))))
    records.close()
    assert len(saved) == 1 and [r[:2] for r in _rows(tmp_path)] == [["1", "1100"]]

    def restored(state: dict) -> int:
        """Row 2's steps, as a chief restored from `state` writes it."""
        again = Learners(2, 10, _Alive({0}))
        again.load_state_dict(state)
        recs = RunRecords(tmp_path, 2, resume_at=0)
        c = Curve(again, {0, 1}, recs)
        c.resume([["1", "1100", "5.0", "5.0", ""]])
        again.steps(0, _status(0, 667, "run", 2, 2))
        c.add(0, _eval(0, 2, 6.0, t=667))
        c.write()
        recs.close()
        row = _rows(tmp_path)[-1]
        assert row[0] == "2"
        return int(row[1])

    assert restored(saved[0]) == 667 + 500  # c0's steps counted still
    assert restored(at_start) == 667  # what the checkpoint at the start alone would give: a step back


def test_a_row_waits_for_the_status_of_a_learner_that_took_the_runs_clock(tmp_path):
    # Seen in the seeded chaos test: learner 1's incarnation "b" went on from its checkpoint at t = 2000
    # while the run was at 6000, took the run's clock from the guide and evaluated at t = 6001 with one
    # step of its own. Its evaluation came before its status after the jump: row 18 counted the 4000
    # time steps it jumped as steps taken (18762 env steps, then 17761 in row 19).
    curve, learners, records = _curve(tmp_path, n=2)
    # Rows 1-17 are out (learner 0's processes publish after 17 here).
    learners.steps(0, _status(0, 6000, "run", evals=18, eval_index=18, eval_from=17))
    learners.steps(1, _status(1, 2450, "run", evals=0, eval_index=0, inc="a"))
    learners.steps(1, _status(1, 2000, "run", evals=0, eval_index=0, inc="b", env_steps=0, eval_from=17))
    curve.add(0, _eval(0, 18, 5.0, t=6000))
    curve.add(1, _eval(1, 18, 6.0, t=6001))
    curve.write()
    assert _rows(tmp_path) == []  # b's last word is at t = 2000: where it began is not known yet
    learners.steps(1, _status(1, 6001, "run", evals=1, eval_index=18, inc="b", env_steps=1, eval_from=17))
    curve.write()
    records.close()
    assert _rows(tmp_path) == [["18", str(6001 + 2450 + 1), "6.0", "5.0", "6.0"]]


def test_a_restored_chief_writes_no_row_before_a_learner_it_waits_for_is_back(tmp_path):
    # Seen in the Slurm cancel test (eso, 2 learners): learner 1 was done with evaluations 1-6 and
    # learner 0 held at t = 110 when the job was cancelled. The restored chief got learner 1's results
    # again while learner 0 was not live yet, took it for gone and wrote rows without it; rows 1 and 2
    # followed, from learner 0 alone. (Since results are kept until the chief acknowledges them, learner
    # 1 sends all six again.)
    learners = Learners(2, 10, _Alive({1}))
    records = RunRecords(tmp_path, 2)
    awaited = {0}
    curve = Curve(learners, {0, 1}, records, awaited=lambda: set(awaited))
    learners.steps(0, _status(0, 110, "run", evals=0, eval_index=0))  # from the chief's checkpoint
    learners.steps(1, _status(1, 1500, "done", evals=6, eval_index=6))
    for k in range(1, 7):
        curve.add(1, _eval(1, k, 10.0 * k, t=250 * k))
    curve.write()
    assert _rows(tmp_path) == []  # learner 0 is awaited: rows 3-6 would go without its results
    learners.alive.ids = {0, 1}
    awaited.clear()
    learners.steps(0, _status(0, 250, "run", evals=1, eval_index=1, inc="b", env_steps=140))
    curve.add(0, _eval(0, 1, 2.0, t=250))
    curve.write()
    assert [r[0] for r in _rows(tmp_path)] == ["1"]
    # Once the wait is over (learner 0 back, or the start timeout passed), rows go as before.
    learners.alive.ids = {1}
    curve.write()
    records.close()
    assert [r[0] for r in _rows(tmp_path)] == ["1", "2", "3", "4", "5", "6"]


class _TokenDuringWrite(_Alive):
    """A token that comes while the chief writes: its second look at who is live finds one more."""

    def __init__(self, first: set[int], then: set[int]):
        super().__init__(first)
        self.then = then

    def snapshot(self) -> set[int]:
        ids, self.ids = self.ids, self.then
        return set(ids)


def test_a_row_counts_the_learners_it_judged_live_not_a_token_that_came_meanwhile(tmp_path):
    # Seen in the seeded chaos test under load: learner 2's process "b" died at t = 2950, and its
    # successor's token came while row 13 (t = 4334) was being written without it. The count looked at
    # who was live again, found learner 2, and counted "b" (its newest word) as running to t = 4334:
    # 13323 env steps, then 13277 in row 14.
    learners = Learners(3, 10, _TokenDuringWrite({0, 1}, {0, 1, 2}))
    records = RunRecords(tmp_path, 3)
    curve = Curve(learners, {0, 1, 2}, records)
    curve.resume([[str(k), str(1000 * k), "1.0"] for k in range(1, 13)])  # rows 1-12 are out
    for i in (0, 1):
        learners.steps(i, _status(i, 4334, "run", evals=13, eval_index=13))
    learners.steps(2, _status(2, 2950, "run", evals=8, eval_index=8, inc="b"))
    for i in (0, 1):
        curve.add(i, _eval(i, 13, 1.0 + i, t=4334))
    curve.write()
    records.close()
    assert _rows(tmp_path) == [["13", str(2 * 4334 + 2950), "2.0", "1.0", "2.0", ""]]
def test_seed_4s_steps_taken_again_make_no_jump_in_the_curve(tmp_path):
    # single-x4 seed 4 as its chief heard it: incarnation "a" took t = 0..51985 (evaluations 1-12, one
    # every 4000 steps) and was killed hard; "b" went on from a's checkpoint at 50000 and took 50000..51985
    # again. Counting both takes put row 13 at 53986, a jump of +5986 over row 12; each time step counts
    # once, so the rows stay 4000 apart.
    curve, learners, records = _curve(tmp_path)
    for k in range(1, 13):
        learners.steps(0, _status(0, 4000 * k, "run", evals=k, eval_index=k))
        curve.add(0, _eval(0, k, 1.0, t=4000 * k))
        curve.write()
    learners.steps(0, _status(0, 51986, "run", evals=12, eval_index=12))
    learners.steps(0, msgspec.structs.replace(_status(0, 50000, "run", 0, 12, inc="b", env_steps=0, eval_from=12),
                                              resumed_at=50000, resumed_from="a", resumed_from_start=0))
    for k in range(13, 18):
        learners.steps(0, _status(0, 4000 * k, "run", evals=k - 12, eval_index=k, inc="b",
                                  env_steps=4000 * k - 50000, eval_from=12))
        curve.add(0, _eval(0, k, 1.0, t=4000 * k))
        curve.write()
    records.close()
    xs = [int(r[1]) for r in _rows(tmp_path)]
    assert xs == [4000 * k for k in range(1, 18)], xs
