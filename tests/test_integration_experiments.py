"""python -m experiments run on a tiny grid of real runs: two at a time on distinct ports, complete
runs skipped, an interrupted one going on from its checkpoints, a stopped runner leaving no process behind."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess

import pytest
from conftest import PY, ROOT, events, finish, pids_of, poll_until

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")

TINY = """
name = "tiny"
envs = ["InvertedPendulum-v5"]
seeds = [0, 1, 2]
env_steps = 1200
flags = {period = 50, eval-every = 300, eval-episodes = 2, hidden = [32, 32], status-period = 0.2}
[variants.single]
method = "single"
t-initial = 50
"""


def _runner(grid, out) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "experiments", "run", str(grid), "--out", str(out), "--jobs", "2"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="two runs at a time need two cores")
def test_the_runner_runs_two_at_a_time_skips_complete_runs_and_restarts_interrupted_ones(tmp_path):
    grid, out = tmp_path / "tiny.toml", tmp_path / "out"
    grid.write_text(TINY)
    names = [f"single__InvertedPendulum-v5__s{s}" for s in range(3)]

    code, text = finish(_runner(grid, out), timeout=600)
    assert code == 0, text[-3000:]
    markers = {n: json.loads((out / "runs" / n / "complete.json").read_text()) for n in names}
    assert all(m["exit"] == 0 and m["env_steps"] == 1200 for m in markers.values())
    # What a reader checks the loss and pairing claims by, kept from the logs: D holds every promised
    # transition, and each seed's learner starts from a phi^init of its own.
    assert all(m["replay_summary"][-1].endswith("expecting 1200 transitions, have 1200") for m in markers.values())
    assert len({m["phi_init"]["0"][0] for m in markers.values()}) == 3
    ports = [json.loads((out / "runs" / n / "attempt.json").read_text())["port"] for n in names]
    assert len(set(ports)) == 3
    order = [e["event"] for e in events(out, "runner") if e["event"] in ("started", "complete")]
    assert order[:3] == ["started", "started", "complete"], f"the first two runs did not run side by side: {order}"
    rows = (out / "runs" / names[2] / "curve.csv").read_text().splitlines()
    assert [r.split(",")[1] for r in rows[1:]] == ["300", "600", "900", "1200"]

    # Run 1 loses its marker and its checkpoints (as if cut off before its first one: its chief also
    # checkpoints every 30 s, which a slow machine reaches in a run this short): the next pass runs it
    # alone, afresh, and the others stay as they are.
    (out / "runs" / names[1] / "complete.json").unlink()
    shutil.rmtree(out / "runs" / names[1] / "checkpoints", ignore_errors=True)
    kept = {n: (out / "runs" / n / "curve.csv").stat().st_mtime_ns for n in (names[0], names[2])}
    p = _runner(grid, out)
    # Stopped while it runs: no process of the run outlives the runner, and the run stays incomplete.
    def new_port() -> int | None:
        try:
            port = json.loads((out / "runs" / names[1] / "attempt.json").read_text())["port"]
        except (OSError, ValueError):
            return None
        return port if port != ports[1] else None

    poll_until(lambda: new_port() is not None, 120, "the restarted run")
    endpoint = f"tcp/127.0.0.1:{new_port()}"
    poll_until(lambda: len(pids_of(names[1], endpoint, "-m ")) >= 2, 120, "the run's processes")
    curve = out / "runs" / names[1] / "curve.csv"
    poll_until(lambda: curve.exists() and len(curve.read_text().splitlines()) >= 2, 120, "its first curve row")
    os.killpg(p.pid, signal.SIGINT)  # mid-run: every process checkpoints
    code, text = finish(p, timeout=60)
    assert code == 130, text[-3000:]
    assert not pids_of(names[1], endpoint, "-m "), "a process of the run outlived the runner"
    assert not (out / "runs" / names[1] / "complete.json").exists()

    code, text = finish(_runner(grid, out), timeout=600)
    assert code == 0, text[-3000:]
    resumed = json.loads((out / "runs" / names[1] / "complete.json").read_text())
    assert resumed["phi_init"] == markers[names[1]]["phi_init"], "a resumed run keeps its phi^init digest"
    assert {n: (out / "runs" / n / "curve.csv").stat().st_mtime_ns for n in kept} == kept
    # The first attempt had ended without a checkpoint to go on from: moved aside, started afresh. The
    # one stopped mid-run went on from its checkpoints, to one curve without a gap.
    assert len(list((out / "attempts").iterdir())) == 1
    assert [e["run"] for e in events(out, "runner", "resumed")] == [names[1]]
    rows = (out / "runs" / names[1] / "curve.csv").read_text().splitlines()
    assert [r.split(",")[1] for r in rows[1:]] == ["300", "600", "900", "1200"]
    assert [(e["runs"], e["complete"]) for e in events(out, "runner", "pass")][-1] == (3, 2)
