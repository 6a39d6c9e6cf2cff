"""The learner's env copy E^i stepped in a child process, so the step overlaps the updates.

A Hopper step is ~0.25 ms of Python and MuJoCo plus the policy's forward pass; next to one
~6 ms update per time step (N = 1) that is most of what keeps a learner below its tight-loop rate
(bench/NOTES.md). A thread cannot take it off the critical path (the GIL: measured slower), a
process can: the learner sends a_t, runs the time step's updates, then collects s_{t+1}. The
updates' mini-batches were drawn from D before a_t existed (the sampler's prefetch), so they are
the same either way. Same env, same seeds, same transitions as stepping in-process.
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from learner.child import child_setup, stop_child


class EnvProcessError(RuntimeError):
    """The env process died or failed; the message says why."""


def _child(conn, env_id: str, seed: int) -> None:
    child_setup("ipe-env")
    from learner.envs import make_env

    env = make_env(env_id)
    try:
        conn.send(env.reset(seed=seed)[0])
        while True:
            action = conn.recv()
            if action is None:
                return
            next_obs, reward, terminated, truncated, _ = env.step(action)
            # At an episode's end the reset state travels with the final one: one round trip a step.
            reset_obs = env.reset()[0] if terminated or truncated else None
            conn.send((next_obs, float(reward), bool(terminated), bool(truncated), reset_obs))
    except (EOFError, OSError):
        return
    except Exception as exc:  # an env error: the learner reports it
        conn.send(exc)
    finally:
        env.close()


class EnvProcess:
    """`first = EnvProcess(env_id, seed).initial`; then `step_async(a)` ... `step_wait()`."""

    def __init__(self, env_id: str, seed: int):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_child, args=(child, env_id, seed), daemon=True, name="env")
        self.proc.start()
        child.close()
        self.initial: np.ndarray = self._recv()

    def _recv(self):
        try:
            got = self.conn.recv()
        except (EOFError, OSError):
            raise EnvProcessError(f"the env process ended (exit code {self.proc.exitcode})") from None
        if isinstance(got, Exception):
            raise EnvProcessError(f"the env failed: {got!r}") from got
        return got

    def step_async(self, action: np.ndarray) -> None:
        try:
            self.conn.send(action)
        except (OSError, ValueError):
            raise EnvProcessError(f"the env process ended (exit code {self.proc.exitcode})") from None

    def step_wait(self) -> tuple[np.ndarray, float, bool, bool, np.ndarray | None]:
        """(s_{t+1}, r_t, terminated, truncated, the next episode's first state or None)."""
        return self._recv()

    def close(self) -> None:
        stop_child(self.proc, self.conn)
