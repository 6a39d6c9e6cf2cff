"""The acting half in its child process (learner/envproc.py) acts exactly as the learner does in-process."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.acting import TD3Acting
from learner.envproc import ActingSpec, EnvProcess, EnvProcessError, choose_action
from learner.envs import ActionScale, make_env
from learner.seeds import derived_seed
from learner.td3 import Actor

ENV = "Hopper-v5"


ENV_SEED = 7  # the first reset's


def inline_steps(spec: ActingSpec, actor: Actor, explore: list[bool], changes: dict[int, int]) -> list[tuple]:
    """What Learner.run does without the env process (same seeds and streams)."""
    env = make_env(spec.env_id)
    env.action_space.seed(spec.action_seed)
    rng = np.random.default_rng(spec.noise_seed)
    scale = ActionScale(env.action_space)
    obs = env.reset(seed=ENV_SEED)[0]
    out = []
    for t, ex in enumerate(explore):
        if t in changes:
            perturb(actor, changes[t])
        a = choose_action(spec.acting, actor, obs, ex, env.action_space, rng, t, scale)
        nxt, r, term, trunc, _ = env.step(a)
        out.append((a, nxt, float(r), term, trunc))
        obs = env.reset()[0] if term or trunc else nxt
    env.close()
    return out


def perturb(actor: Actor, seed: int) -> None:
    """An update of phi between two time steps."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def test_the_env_process_gives_the_in_process_transitions():
    spec = ActingSpec(ENV, action_seed=derived_seed(0, 1, 3), noise_seed=derived_seed(0, 1, 2),
                      acting=TD3Acting(11, 3, (64, 64), expl_noise=0.1))
    explore = [True] * 30 + [False] * 170  # T_initial = 30, then the policy plus noise
    changes = {40: 1, 41: 2, 100: 3}  # phi^i changes between time steps, as updates change it
    torch.manual_seed(0)
    ref_actor = Actor(11, 3, spec.acting.hidden)
    actor = Actor(11, 3, spec.acting.hidden)
    actor.load_state_dict(ref_actor.state_dict())
    want = inline_steps(spec, ref_actor, explore, changes)

    proc = EnvProcess(spec, actor)
    try:
        env = make_env(ENV)
        assert np.array_equal(proc.reset(ENV_SEED), env.reset(seed=ENV_SEED)[0])
        got, ends = [], 0
        version = 0
        for t, ex in enumerate(explore):
            if t in changes:
                perturb(actor, changes[t])
                version += 1  # as TD3.policy_steps counts the policy's steps
            proc.act(ex, version, t)
            # The learner's updates change phi^i while the child acts: a_t must not see them.
            saved = {k: v.clone() for k, v in actor.state_dict().items()}
            perturb(actor, 1000 + t)
            a, nxt, r, term, trunc, reset_obs = proc.collect()
            actor.load_state_dict(saved)
            got.append((a, nxt, r, term, trunc))
            ends += bool(term or trunc)
            assert (reset_obs is not None) == bool(term or trunc)
    finally:
        proc.close()
    assert ends >= 2, "the episodes should end a few times in 200 steps of Hopper"
    for t, (w, g) in enumerate(zip(want, got, strict=True)):
        assert np.array_equal(w[0], g[0]), f"a_{t} differs"
        assert np.array_equal(w[1], g[1]) and w[2:] == g[2:], f"transition {t} differs"
    assert not proc.proc.is_alive()


def test_a_dead_env_process_is_one_clear_error():
    spec = ActingSpec(ENV, 1, 2, TD3Acting(11, 3, (32,), 0.1))
    proc = EnvProcess(spec, Actor(11, 3, spec.acting.hidden))
    try:
        proc.reset(0)
        proc.proc.kill()
        proc.proc.join(10)
        with pytest.raises(EnvProcessError, match="env process ended"):
            proc.act(False)
            proc.collect()
    finally:
        proc.close()


def test_the_env_process_outlives_a_sigint_to_its_group():
    """A Ctrl-C reaches the learner's whole process group: the child acts on, the learner stops it."""
    import os
    import signal

    spec = ActingSpec(ENV, 1, 2, TD3Acting(11, 3, (32,), 0.1))
    proc = EnvProcess(spec, Actor(11, 3, spec.acting.hidden))
    try:
        proc.reset(0)
        os.kill(proc.proc.pid, signal.SIGINT)
        for t in range(3):
            proc.act(True, None, t)
            a, nxt, *_ = proc.collect()
            assert a.shape == (3,) and nxt.shape == (11,)
        assert proc.proc.is_alive()
    finally:
        proc.close()
    assert not proc.proc.is_alive()
