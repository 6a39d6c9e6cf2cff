"""Learning checks for the other base algorithms, through the whole system (real processes, loopback
Zenoh): IPE-SAC (the paper's SAC, B = 256, with 64-64 networks instead of 256-256 to keep the suite
short: 12k steps to 1000 either way) on InvertedPendulum-v5 and DQN on CartPole-v1. Each run stops
once an evaluation reaches its target (conftest.learn_until), so the budgets are margins: an
asynchronous run is not the same run twice. Runs seen here reached their targets at 10k, 10k, 12k,
12k, 18k and 38k environment steps (IPE-SAC; one more was still short at 20k) and at 16k, 20k, 27.5k,
30k and 32k (DQN; one more was short at 30k)."""

from __future__ import annotations

import pytest
from conftest import learn_until, local_sh

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def test_ipe_sac_learns_inverted_pendulum(tmp_path, endpoint, procs):
    # tau = 0.02 instead of D.1's 5e-3: with one reward per step, the soft values rise by about tau * r
    # per update, and at 5e-3 they stay far below what balancing is worth for the first ~10k updates
    # (bench/NOTES.md, section 10). Everything else is the paper's IPE-SAC.
    run = "learn-sac"
    p = local_sh(["--algo", "sac", "--env", "InvertedPendulum-v5", "--learners", "2", "--env-steps", "60000",
                  "--tau", "0.02", "--run", run, "--endpoint", endpoint, "--run-dir", str(tmp_path),
                  "--eval-every", "2000", "--seed", "1", "--hidden", "64", "64"])
    procs.append(p)
    c = learn_until(p, tmp_path / run / "curve.csv", 900, timeout=1200)  # 38k took 420 s here
    assert [s for s, _ in c] == list(range(2000, 2000 * len(c) + 1, 2000)) and c[-1][0] <= 60000
    assert max(r for _, r in c) >= 900, f"IPE-SAC did not learn InvertedPendulum-v5: curve {c}"


def test_dqn_learns_cartpole(tmp_path, endpoint, procs):
    run = "learn-dqn"
    p = local_sh(["--algo", "dqn", "--method", "single", "--env-steps", "60000", "--run", run,
                  "--endpoint", endpoint, "--run-dir", str(tmp_path), "--eval-every", "2000", "--seed", "1"])
    procs.append(p)
    c = learn_until(p, tmp_path / run / "curve.csv", 475, timeout=900)
    assert [s for s, _ in c] == list(range(2000, 2000 * len(c) + 1, 2000)) and c[-1][0] <= 60000
    assert max(r for _, r in c) >= 475, f"DQN did not learn CartPole-v1: curve {c}"
