"""chief/records.py: what a run leaves in its folder. curve.csv and periods.jsonl as rows arrive, the
same values as TensorBoard scalars on the environment-step axis, and a resumed chief that appends
and has TensorBoard drop what an earlier chief wrote from its resume step on; all without torch."""

from __future__ import annotations

import csv
import json
import subprocess

from conftest import PY, ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from chief.records import RunRecords


def scalars(folder) -> dict[str, list[tuple[int, float]]]:
    ea = EventAccumulator(str(folder))
    ea.Reload()
    return {tag: [(e.step, round(e.value, 6)) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def period(k: int, beta: float) -> dict:
    return {"period": k, "env_steps": 100 * k, "beta": beta, "best": k % 2, "d_best": 0.5, "d_change": None,
            "mean_rewards": {0: 10.0 * k, 1: None}}


def test_rows_and_scalars_as_they_arrive(tmp_path):
    rec = RunRecords(tmp_path, learners=2)
    rec.period_row(period(1, 1.0))
    rec.curve_row(1, 200, {0: 5.0, 1: 7.5})
    # Each row is on disk before the next call: a chief killed now leaves it.
    assert list(csv.reader(open(tmp_path / "curve.csv"))) == [["index", "env_steps", "max_return", "learner0",
                                                                "learner1"], ["1", "200", "7.5", "5.0", "7.5"]]
    assert [json.loads(x)["beta"] for x in open(tmp_path / "periods.jsonl")] == [1.0]
    rec.curve_row(2, 400, {1: 9.0})  # learner 0's evaluation lost (it died): an empty cell
    rec.train_stats(1, {"loss/critic": 0.25, "q": 3.5}, updates_per_s=120.0, env_steps=400)
    rec.close()
    assert list(csv.reader(open(tmp_path / "curve.csv")))[2] == ["2", "400", "9.0", "", "9.0"]
    assert rec.recent_curve[-1] == [400.0, 9.0, 9.0]
    got = scalars(tmp_path)
    assert got["eval/max_return"] == [(200, 7.5), (400, 9.0)]
    assert got["eval/mean_return"] == [(200, 6.25), (400, 9.0)]
    assert got["eval/learner0"] == [(200, 5.0)]
    assert got["guide/beta"] == [(100, 1.0)] and got["guide/best"] == [(100, 1.0)]
    assert "guide/d_change" not in got  # None: not a point
    assert got["reward/learner0"] == [(100, 10.0)] and "reward/learner1" not in got
    assert got["learner1/loss/critic"] == [(400, 0.25)] and got["learner1/updates_per_s"] == [(400, 120.0)]


def test_a_resumed_chief_appends_and_tensorboard_drops_what_it_writes_again(tmp_path):
    first = RunRecords(tmp_path, learners=1)
    for k in (1, 2, 3):
        first.period_row(period(k, 1.0 / k))
        first.curve_row(k, 100 * k, {0: float(k)})
    first.close()
    # Restored from a checkpoint at 200 environment steps: it goes through 300 again, with other values.
    second = RunRecords(tmp_path, learners=1, resume_at=300)
    assert [c[0] for c in second.recent_curve] == [100.0, 200.0, 300.0]  # the watcher's history, recalled
    assert list(second.recent_betas) == [1.0, 0.5, 1.0 / 3]
    second.period_row(period(3, 0.75))
    second.curve_row(3, 300, {0: 30.0})
    second.close()
    assert len(list(csv.reader(open(tmp_path / "curve.csv")))) == 1 + 4  # appended, the header once
    got = scalars(tmp_path)
    assert got["eval/max_return"] == [(100, 1.0), (200, 2.0), (300, 30.0)]
    assert got["guide/beta"] == [(100, 1.0), (200, 0.5), (300, 0.75)]


def test_the_records_do_not_import_torch(tmp_path):
    code = ("import sys; from pathlib import Path; from chief.records import RunRecords\n"
            f"r = RunRecords(Path({str(tmp_path)!r}), learners=1); r.curve_row(1, 10, {{0: 1.0}}); r.close()\n"
            "print('torch' in sys.modules)")
    p = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.split() == ["False"]
    assert scalars(tmp_path)["eval/max_return"] == [(10, 1.0)]
