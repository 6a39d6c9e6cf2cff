"""The learner's acting half (Algorithm 1, lines 6-10) in a child process, overlapped with the updates.

Next to a time step's updates (~6 ms each here) a learner also picks a_t (the policy's forward
pass, the exploration noise) and steps its env copy E^i: ~0.8 ms of Python, torch and MuJoCo, and
the caches it leaves cold for the update after it. With a spare core that is the difference between
a learner and its tight loop (bench/NOTES.md). A thread cannot take it off the critical path (the
GIL: measured slower); a process can:

    learner:  write phi^i to shared memory -> act(t) -> N updates ............ -> collect, publish
    child:                                    a_t = pi^i(s_t) + N(0, sigma^2); s_{t+1} = E^i(a_t)

The child reads phi^i only between `act` and the reply, and the learner writes it only outside
that window, so a_t comes from the policy as it stood after step t-1's updates: the same a_t as
acting in-process. The updates' mini-batches were drawn from D before a_t existed (the sampler's
prefetch); the one difference is that transition t is published after step t's updates rather than
before them, so a query sent during them lacks one more of this learner's own newest transitions.
Same env, seeds, noise stream and transitions as the in-process path (tests/test_unit_envproc.py).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.multiprocessing  # noqa: F401  (registers the reductions that share a CPU tensor's memory)

from learner.acting import Acting
from learner.child import child_setup, start_child, stop_child


class EnvProcessError(RuntimeError):
    """The env process died or failed; the message says why."""


@dataclass(frozen=True)
class ActingSpec:
    """What the child needs to act exactly as the learner would (learner/agent.py, Learner.run). The seed
    of the first reset comes later (EnvProcess.reset): it depends on the t the run gives the learner."""

    env_id: str
    action_seed: int  # env.action_space.seed: the uniform actions before T_initial
    noise_seed: int  # the exploration stream (TD3's noise, SAC's samples, DQN's epsilon draws)
    acting: Acting  # the algorithm's policy module and exploration action


def choose_action(acting: Acting, policy, obs: np.ndarray, explore: bool, space, rng: np.random.Generator,
                  t: int, scale) -> np.ndarray:
    """a_t as D stores it (Algorithm 1-3, lines 6-10): uniform while t < T_initial (`explore`), else the
    algorithm's exploring action (learner/acting.py), in env units (a discrete action: its index as [a]).
    Both acting paths call this; env.step takes `scale.step_action` of it."""
    if explore:
        return scale.store(space.sample())
    return scale.to_env(acting.explore(policy, obs, rng, t))


def _child(conn, spec: ActingSpec, flat: torch.Tensor) -> None:
    child_setup("ipe-env")
    from learner.device import configure_torch
    from learner.envs import action_scale, make_env

    configure_torch(1)
    env = make_env(spec.env_id, spec.acting.algo)
    try:
        policy = spec.acting.make_policy()
        bind_params(policy, flat)  # phi^i lives in the learner's shared memory
        scale = action_scale(env.action_space)
        env.action_space.seed(spec.action_seed)
        rng = np.random.default_rng(spec.noise_seed)
        first = conn.recv()  # the first reset's seed (EnvProcess.reset), or None: stop before any step
        if first is None:
            return
        obs = env.reset(seed=first)[0]
        conn.send(obs)
        while True:
            msg = conn.recv()
            if msg is None:
                return
            explore, t = msg
            action = choose_action(spec.acting, policy, obs, explore, env.action_space, rng, t, scale)
            next_obs, reward, terminated, truncated, _ = env.step(scale.step_action(action))
            # At an episode's end the reset state travels with the final one: one round trip a step.
            reset_obs = env.reset()[0] if terminated or truncated else None
            conn.send((action, next_obs, float(reward), bool(terminated), bool(truncated), reset_obs))
            obs = reset_obs if reset_obs is not None else next_obs
    except (EOFError, OSError):
        return
    except Exception as exc:  # an env error: the learner reports it
        conn.send(exc)
    finally:
        env.close()


def env_process_wanted(cfg) -> bool:
    """--env-process auto: on where this machine has two cores for every learner of the run (the
    learner's updates and its acting half each get one); on a box that already runs more learners
    than that, a second process per learner only adds switches (bench/NOTES.md)."""
    if cfg.env_process != "auto":
        return cfg.env_process == "on"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return cores >= 2 * cfg.learners


def param_count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def flat_views(module: torch.nn.Module, flat: torch.Tensor) -> list[torch.Tensor]:
    """Views of `flat`, one per parameter of `module` (parameters() order) with its shape."""
    views, off = [], 0
    for p in module.parameters():
        views.append(flat[off:off + p.numel()].view(p.shape))
        off += p.numel()
    return views


def bind_params(module: torch.nn.Module, flat: torch.Tensor) -> None:
    """Make `module`'s parameters views of `flat` (in parameters() order)."""
    with torch.no_grad():
        for p, v in zip(module.parameters(), flat_views(module, flat), strict=True):
            p.data = v


class EnvProcess:
    """`proc = EnvProcess(spec, actor)`, `s_0 = proc.reset(seed)`; then per time step `act(explore)` ...
    `collect()`.

    The constructor only starts the child; `reset` is the first wait for it (a learner forks it before
    it joins its run: learner/agent.py, fork_children)."""

    def __init__(self, spec: ActingSpec, actor: torch.nn.Module, start_method: str = "spawn"):
        """`actor`: phi^i, or a module of its shapes until `bind` names phi^i (a learner forks this child
        before it builds its algorithm: learner/child.py)."""
        self.actor = actor
        self._copied: int | None = None  # version of phi^i in shared memory (act)
        self.flat = torch.zeros(param_count(actor), dtype=torch.float32).share_memory_()
        self.views = flat_views(actor, self.flat)
        self.proc, self.conn = start_child(_child, (spec, self.flat), "env", start_method)

    def bind(self, actor: torch.nn.Module) -> None:
        """Copy phi^i from `actor` from now on (of the shapes the child was started with)."""
        shapes = [tuple(p.shape) for p in actor.parameters()]
        if shapes != [tuple(v.shape) for v in self.views]:
            raise ValueError(f"the env process holds a policy of shapes {[tuple(v.shape) for v in self.views]}, "
                             f"not {shapes}")
        self.actor = actor
        self._copied = None

    def reset(self, seed: int) -> np.ndarray:
        """The first state s_0: the child's env reset with `seed` (once; it resets itself at episode ends)."""
        self._send(seed)
        return self._recv()

    def _send(self, msg) -> None:
        try:
            self.conn.send(msg)
        except (OSError, ValueError):
            raise EnvProcessError(f"the env process ended (exit code {self.proc.exitcode})") from None

    def _recv(self):
        try:
            got = self.conn.recv()
        except (EOFError, OSError):
            raise EnvProcessError(f"the env process ended (exit code {self.proc.exitcode})") from None
        if isinstance(got, Exception):
            raise EnvProcessError(f"the env failed: {got!r}") from got
        return got

    def act(self, explore: bool, version: int | None = None, t: int = 0) -> None:
        """Start time step t: a_t from phi^i as it is now (or uniform if `explore`), then E^i steps.

        `version`: a number that changes whenever phi^i does (the learner's count of policy steps);
        phi^i is copied to the child only when it differs from the last copy's. None: always copy."""
        if not explore and (version is None or version != self._copied):
            self._copied = version
            with torch.no_grad():  # phi^i -> the child's copy; the child is idle until the send below
                params = [p.detach() for p in self.actor.parameters()]
                if params[0].device.type == "cpu":
                    torch._foreach_copy_(self.views, params)
                else:  # a GPU learner: one device-to-host copy per tensor
                    for v, p in zip(self.views, params, strict=True):
                        v.copy_(p)
        self._send((explore, t))

    def collect(self) -> tuple[np.ndarray, np.ndarray, float, bool, bool, np.ndarray | None]:
        """(a_t as D stores it, s_{t+1}, r_t, terminated, truncated, the next episode's first state or None)."""
        return self._recv()

    def close(self) -> None:
        stop_child(self.proc, self.conn)
