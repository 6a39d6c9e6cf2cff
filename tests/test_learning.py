"""A learning check through the whole system: IPE-TD3 with the paper's hyperparameters, N = 2 learners
as separate processes over loopback Zenoh, on InvertedPendulum-v5, must reach an evaluation return
of at least 900 (the maximum is 1000) within 40k environment steps (18k-28k in the runs seen: an
asynchronous run is not the same run twice). The networks are 64-64 rather than the paper's 400-300
to keep the suite short (they learn this task as fast: 18k steps either way); the paper's networks
are what the committed Hopper-v5 grid of results/ runs. The run is stopped as soon as an evaluation
reaches 900 (conftest.learn_until)."""

from __future__ import annotations

import pytest
from conftest import learn_until, local_sh

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def test_ipe_td3_learns_inverted_pendulum(tmp_path, endpoint, procs):
    run = "learn"
    p = local_sh(["--env", "InvertedPendulum-v5", "--learners", "2", "--env-steps", "40000", "--run", run,
                  "--endpoint", endpoint, "--run-dir", str(tmp_path), "--eval-every", "2000", "--seed", "1",
                  "--hidden", "64", "64"])
    procs.append(p)
    curve = learn_until(p, tmp_path / run / "curve.csv", 900, timeout=900)
    assert [s for s, _ in curve] == list(range(2000, 2000 * len(curve) + 1, 2000)) and curve[-1][0] <= 40000
    assert max(ret for _, ret in curve) >= 900, f"IPE-TD3 did not learn InvertedPendulum-v5: curve {curve}"
