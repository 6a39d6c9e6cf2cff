"""A new user's session, as the README tells it, with the console commands: a run from a config file,
a second one beside it with no other flag (its own folder, its own port), both watched by their folders,
the second stopped, and the first one's best policy played back (the evaluation's returns) and recorded."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest
from conftest import PY, ROOT, child_pid, finish, learner_pid, learner_pids, local_sh, poll_until

pytestmark = pytest.mark.slow

BIN = Path(PY).parent  # deploy/setup.sh installs ipe-run, ipe-watch and ipe-play here

CONFIG = """\
# A small IPE-TD3 run: two learners on InvertedPendulum-v5
env = "InvertedPendulum-v5"
learners = 2
env-steps = 3000
period = 50
t-initial = 50
eval-every = 1000
eval-episodes = 2
hidden = [64, 64]
status-period = 0.2
env-process = "on"
run-dir = "{runs}"
"""


def _cmd(name: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _hold(folder: Path) -> int:
    """Freeze learner 0's env process: the learner waits for its next step with its Zenoh session alive,
    learner 1 waits at the period barrier, and the run cannot spend its budget (however fast the machine)
    until the env process gets SIGCONT. Its pid."""
    run, endpoint = folder.name, json.loads((folder / "config.json").read_text())["endpoint"]
    poll_until(lambda: len(learner_pids(run, endpoint, 0)) == 1, 120, f"learner 0 of {run}")
    env = child_pid(learner_pid(run, endpoint, 0), "ipe-env")
    os.kill(env, signal.SIGSTOP)
    return env


def _folder(runs: Path, exclude: set[str]) -> Path | None:
    """The run folder that appeared under `runs` (a new one, not in `exclude`), once it has its config.json."""
    found = [d for d in runs.glob("*__td3-ipe__s0__*") if d.name not in exclude and (d / "config.json").is_file()]
    return found[0] if found else None


def test_config_file_two_runs_side_by_side_watch_stop_and_play(tmp_path, procs):
    runs = tmp_path / "runs"
    config = tmp_path / "pendulum.toml"
    config.write_text(CONFIG.format(runs=runs))

    first = local_sh(["--config", str(config)])
    procs.append(first)
    poll_until(lambda: _folder(runs, set()) is not None, 120, "the first run's folder")
    a = _folder(runs, set())
    assert a is not None
    held = {a: _hold(a)}  # both runs wait for the watches below
    second = local_sh(["--config", str(config)])
    procs.append(second)
    poll_until(lambda: _folder(runs, {a.name}) is not None, 120, "the second run's folder")
    b = _folder(runs, {a.name})
    assert b is not None
    held[b] = _hold(b)
    assert a.name.startswith("InvertedPendulum-v5__td3-ipe__s0__") and a != b
    ends = {d: json.loads((d / "config.json").read_text())["endpoint"] for d in (a, b)}
    assert ends[a] != ends[b]  # the second found the first one's port taken and took a free one
    assert (runs / "latest").resolve() == b.resolve()

    for d in (a, b):  # each watched by its folder alone, no endpoint given
        r = _cmd("ipe-watch", str(d), "--once", "--timeout", "60")
        assert r.returncode == 0, r.stderr
        assert f"run {d.name}" in r.stdout and "env steps" in r.stdout

    os.kill(held[a], signal.SIGCONT)
    second.send_signal(signal.SIGINT)  # Ctrl-C in the second terminal (its learner 0 ends once its env replies)
    os.kill(held[b], signal.SIGCONT)
    code, out = finish(second, timeout=60)
    assert code == 130, out[-2000:]
    code, out = finish(first, timeout=400)  # the first went on undisturbed
    assert code == 0, out[-3000:]

    policies = a / "policies"
    best = json.loads((policies / "best.json").read_text())
    rows = list(csv.DictReader(open(a / "curve.csv")))
    assert best["eval_return"] == max(float(r["max_return"]) for r in rows)
    assert best["env"] == "InvertedPendulum-v5" and best["algo"] == "td3" and best["hidden"] == [64, 64]
    assert best["obs_dim"] == 4 and best["act_dim"] == 1 and best["action_low"] == [-3.0]
    for i in (0, 1):
        last = json.loads((policies / f"learner{i}.json").read_text())
        assert last["learner"] == i and (policies / f"learner{i}.safetensors").is_file()

    # Played from the run folder alone (nothing of the run is up): the evaluation's episodes, its returns.
    r = _cmd("ipe-play", str(a))
    assert r.returncode == 0, r.stderr
    played = re.findall(r"episode \d+: return (\S+)", r.stdout)
    assert played == [f"{x:.1f}" for x in best["eval_returns"]], r.stdout
    assert f"mean return {best['eval_return']:.1f} over {len(played)} episodes" in r.stdout

    video = tmp_path / "best.mp4"
    r = _cmd("ipe-play", a.name, "--run-dir", str(runs), "--episodes", "1", "--video", str(video))
    if r.returncode == 2 and "cannot record a video: MuJoCo's offscreen rendering did not start" in r.stderr:
        pytest.skip(f"no offscreen rendering on this machine: {r.stderr.strip().splitlines()[0]}")
    assert r.returncode == 0, r.stderr
    assert video.stat().st_size > 1000 and video.read_bytes()[4:8] == b"ftyp"  # an MP4 container

    r = _cmd("ipe-play", str(tmp_path / "no-such-run"))
    assert r.returncode == 2 and "no saved policy at" in r.stderr and r.stderr.count("error:") == 1
    r = _cmd("ipe-watch", str(tmp_path / "no-such-run"), "--once")
    assert r.returncode == 2 and "no run folder at" in r.stderr
