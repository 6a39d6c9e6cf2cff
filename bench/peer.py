"""Peer measurement: gradient updates per second of Stable-Baselines3 TD3, configured as the paper's TD3.

Two figures, each measured in a fresh interpreter so that SB3's torch thread setting and global state
stay out of the caller:

* ``sb3_td3_rate``: SB3's full training loop (``model.learn``: env stepping, replay buffer, logger),
  one gradient update per environment step.
* ``sb3_train_rate``: only ``model.train`` on a pre-filled replay buffer, the tight-loop cost of an update.

SB3 is the optional ``bench`` extra: ``pip install -c constraints.txt -e ".[bench]"``.

    python -m bench.peer [--env Hopper-v5] [--updates 2000] [--threads 1]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

INSTALL_HINT = 'pip install -c constraints.txt -e ".[bench]"'
ROOT = Path(__file__).resolve().parent.parent


def sb3_available() -> bool:
    return importlib.util.find_spec("stable_baselines3") is not None


def _run_worker(cfg: dict) -> dict:
    if not sb3_available():
        raise RuntimeError(f"stable-baselines3 is not installed; install the bench extra: {INSTALL_HINT}")
    r = subprocess.run([sys.executable, "-m", "bench.peer", "--worker", json.dumps(cfg)],
                       cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"SB3 worker failed (rc {r.returncode}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def sb3_td3_rate(env_id: str = "Hopper-v5", measure_updates: int = 2000, learning_starts: int = 250,
                 threads: int = 1, seed: int = 0, batch_size: int = 100, hidden=(400, 300),
                 warmup: int = 200) -> dict:
    """Updates/s of ``model.learn`` over ``measure_updates`` updates, after ``warmup`` updates past learning_starts."""
    return _run_worker(dict(locals(), loop="learn", hidden=list(hidden)))  # the arguments, as JSON for the worker


def sb3_train_rate(env_id: str = "Hopper-v5", measure_updates: int = 2000, learning_starts: int = 250,
                   threads: int = 1, seed: int = 0, batch_size: int = 100, hidden=(400, 300),
                   warmup: int = 200, fill: int = 5000) -> dict:
    """Updates/s of one ``model.train(measure_updates)`` call, after ``warmup`` updates, on a buffer of ``fill``
    random-action transitions (``fill`` takes the place of ``learning_starts`` here)."""
    return _run_worker(dict(locals(), loop="train", hidden=list(hidden)))


def _worker(cfg: dict) -> dict:
    # Thread count first, before any torch work, so SB3 runs under the caller's setting only.
    import torch

    torch.set_num_threads(cfg["threads"])

    import gymnasium as gym
    import numpy as np
    import stable_baselines3
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    env = gym.make(cfg["env_id"])
    n_act = gym.spaces.flatdim(env.action_space)
    L, W, M = cfg["learning_starts"], cfg["warmup"], cfg["measure_updates"]
    # In the train-only loop the buffer is filled by learn() with learning_starts == fill, so no update happens there.
    starts = cfg["fill"] if cfg["loop"] == "train" else L
    model = TD3(
        "MlpPolicy", env,
        # A list gives both the actor and each of the n_critics=2 critics the same hidden layers (ReLU by default).
        policy_kwargs=dict(net_arch=cfg["hidden"], n_critics=2),
        learning_rate=1e-3, buffer_size=1_000_000, learning_starts=starts, batch_size=cfg["batch_size"],
        tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_delay=2,
        target_policy_noise=0.2, target_noise_clip=0.5,
        # SB3 adds this noise to the action rescaled to [-1, 1], as the paper does on normalised actions.
        action_noise=NormalActionNoise(np.zeros(n_act), 0.1 * np.ones(n_act)),
        device="cpu", seed=cfg["seed"], verbose=0,
    )

    if cfg["loop"] == "train":
        model.learn(total_timesteps=starts)  # random actions only: fills the buffer, no update
        assert model._n_updates == 0
        model.train(gradient_steps=W, batch_size=cfg["batch_size"])
        n0, t0 = model._n_updates, time.perf_counter()
        model.train(gradient_steps=M, batch_size=cfg["batch_size"])
        n1, t1 = model._n_updates, time.perf_counter()
    else:
        marks: dict[int, float] = {}

        class Clock(BaseCallback):
            # on_step runs right after each env step; the step's update (train) follows it. Between the two marks
            # there are as many env steps as updates, so the interval is exactly M iterations of the loop.
            def _on_step(self) -> bool:
                marks.setdefault(self.model._n_updates, time.perf_counter())
                return True

        # SB3 trains after a step only once num_timesteps > learning_starts, so step L + 1 + k sees k updates done.
        model.learn(total_timesteps=L + 1 + W + M, callback=Clock())
        n0, t0 = W, marks[W]
        n1, t1 = W + M, marks[W + M]

    n, s = n1 - n0, t1 - t0
    return {"loop": cfg["loop"], "updates_per_s": n / s, "updates": n, "seconds": s,
            "sb3_version": stable_baselines3.__version__, "torch_threads": torch.get_num_threads(),
            "env": cfg["env_id"]}


def main() -> None:
    p = argparse.ArgumentParser(description="Stable-Baselines3 TD3 update rate, paper TD3 configuration")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--worker", help=argparse.SUPPRESS)  # JSON config: run in this process, print one JSON line
    a = p.parse_args()
    if a.worker:
        print(json.dumps(_worker(json.loads(a.worker))), flush=True)
        return
    kw = dict(env_id=a.env, measure_updates=a.updates, threads=a.threads, seed=a.seed)
    for r in (sb3_td3_rate(**kw), sb3_train_rate(**kw)):
        print(json.dumps(r))


if __name__ == "__main__":
    main()
