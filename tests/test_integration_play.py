"""The trained policy, saved and played back: a short IPE-TD3 run on InvertedPendulum-v5 leaves
policies/best and every learner's last evaluated policy in its folder; python -m learner.play replays
the best one's evaluation with the same returns, and records a video."""

from __future__ import annotations

import csv
import json
import re
import subprocess

import pytest
from conftest import PY, ROOT, finish

pytestmark = pytest.mark.slow


def _play(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "learner.play", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_the_best_policy_is_saved_and_plays_back_its_evaluation(tmp_path, observed_run):
    run = "play"
    p, _ = observed_run(run, 2, 3000)
    code, out = finish(p, timeout=400)
    assert code == 0, out[-3000:]
    folder = tmp_path / run / "policies"
    best = json.loads((folder / "best.json").read_text())
    rows = list(csv.DictReader(open(tmp_path / run / "curve.csv")))
    assert best["eval_return"] == max(float(r["max_return"]) for r in rows)
    assert best["env"] == "InvertedPendulum-v5" and best["algo"] == "td3" and best["hidden"] == [64, 64]
    assert best["obs_dim"] == 4 and best["act_dim"] == 1 and best["action_low"] == [-3.0]
    for i in (0, 1):
        last = json.loads((folder / f"learner{i}.json").read_text())
        assert last["learner"] == i and (folder / f"learner{i}.safetensors").is_file()

    # Played from the run folder alone (nothing of the run is up): the evaluation's episodes, its returns.
    r = _play(str(tmp_path / run))
    assert r.returncode == 0, r.stderr
    played = re.findall(r"episode \d+: return (\S+)", r.stdout)
    assert played == [f"{x:.1f}" for x in best["eval_returns"]], r.stdout
    assert f"mean return {best['eval_return']:.1f} over {len(played)} episodes" in r.stdout

    video = tmp_path / "best.mp4"
    r = _play(str(folder / "best.safetensors"), "--episodes", "1", "--video", str(video))
    if r.returncode == 2 and "cannot record a video: MuJoCo's offscreen rendering did not start" in r.stderr:
        pytest.skip(f"no offscreen rendering on this machine: {r.stderr.strip().splitlines()[0]}")
    assert r.returncode == 0, r.stderr
    assert video.stat().st_size > 1000 and video.read_bytes()[4:8] == b"ftyp"  # an MP4 container

    r = _play(str(tmp_path / "no-such-run"))
    assert r.returncode == 2 and "no saved policy at" in r.stderr and r.stderr.count("error:") == 1
