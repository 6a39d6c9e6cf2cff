"""The lock-step serial mode (experiments/serial.py): deterministic, and acting exactly as the
distributed learners do (the recorded random phase of tests/test_integration_recorded.py)."""

from __future__ import annotations

import pytest
from conftest import SMALL_RUN, end_of, finish, local_sh
from test_integration_recorded import RECORDED, T_INITIAL, Step, _digest

from experiments.serial import SerialRun
from proto import RunConfig, params_digest
from proto.runtime import parse

pytestmark = pytest.mark.slow  # real runs: left out of the quick loop (pytest -m "not slow")


def test_the_serial_random_phase_is_the_distributed_one(tmp_path):
    """Same seeds, same streams: the first T_initial - 1 transitions of each learner and guide 0 are the
    ones the distributed run was recorded taking."""
    cfg = parse(RunConfig, "test", [*SMALL_RUN, "--learners", "2", "--t-initial", str(T_INITIAL), "--seed", "3",
                                    "--run", "rec", "--run-dir", str(tmp_path)])
    run = SerialRun(cfg, out=lambda line: None)
    assert params_digest(run.snapshots[0].params) == RECORDED["guide0"]
    got: dict[int, list[Step]] = {0: [], 1: []}
    b = run.d.buffer
    for _ in range(1, T_INITIAL):
        for i, core in enumerate(run.cores):
            obs, before = run.obs[i], core.d.books.episodes
            t = core.begin()
            run.obs[i] = core.act(obs)
            row = (b.pos - 1) % b.capacity
            got[i].append(Step(t=t, obs=obs, action=b.action[row].copy(), reward=float(b.reward[row]),
                               next_obs=b.next_obs[row].copy(), terminated=bool(b.terminated[row]),
                               truncated=False))  # a 1000-step time limit: no truncation this early
            assert core.d.books.episodes - before == int(bool(b.terminated[row]))
    run.chief.close()
    assert {i: _digest(got[i]) for i in range(2)} == RECORDED["transitions"]


def test_a_serial_run_is_the_same_run_every_time(tmp_path):
    args = ["--serial", "--learners", "2", "--env-steps", "1500", "--endpoint", "tcp/127.0.0.1:1", *SMALL_RUN]
    files = []
    for run in ("one", "two"):
        code, out = finish(local_sh([*args, "--run", run, "--run-dir", str(tmp_path)]), timeout=300)
        assert code == 0, out[-3000:]
        end = end_of(tmp_path / run)
        assert end["env_steps"] == 1500 and end["serial"] and end["exit"] == 0
        files.append({f: (tmp_path / run / f).read_text() for f in ("curve.csv", "periods.jsonl", "chief.out")})
    assert files[0]["curve.csv"] == files[1]["curve.csv"]
    assert files[0]["periods.jsonl"] == files[1]["periods.jsonl"]
    periods = files[0]["periods.jsonl"].splitlines()
    assert len(periods) == 1500 // 2 // 50  # a period step at every kM from T_initial = M on
    assert len(files[0]["curve.csv"].splitlines()) == 1 + 1500 // 1000 + 1  # every R_eval and the budget's end
