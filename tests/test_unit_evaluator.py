"""The evaluation process (learner/evaluator.py): the same returns as inline, nothing lost if it dies."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import torch

from learner.acting import TD3Acting
from learner.envs import ActionScale, make_env
from learner.evaluator import EvalJob, Evaluator, run_episodes
from learner.td3 import Actor

ENV, HIDDEN, EPISODES = "InvertedPendulum-v5", (16, 16), 2
ACTING = TD3Acting(4, 1, HIDDEN, 0.1)


def _policy(seed: int) -> Actor:
    torch.manual_seed(seed)
    return Actor(4, 1, HIDDEN)


def _job(index: int, actor: Actor) -> EvalJob:
    return EvalJob(index=index, t=100 * index, env_steps=200 * index,
                   params={k: v.numpy().copy() for k, v in actor.state_dict().items()}, seed=1000 + index)


def _inline(actor: Actor, seed: int) -> list[float]:
    env = make_env(ENV)
    return run_episodes(env, ACTING, actor, ActionScale(env.action_space), seed, EPISODES)


def test_the_process_returns_what_an_inline_evaluation_returns_in_order():
    actors = [_policy(s) for s in (1, 2, 3)]
    ev = Evaluator(ENV, ACTING, EPISODES)
    try:
        for k, a in enumerate(actors):
            ev.submit(_job(k, a))
        done = ev.drain(timeout=120.0)
    finally:
        ev.close()
    assert [d.index for d in done] == [0, 1, 2]
    assert [(d.t, d.env_steps) for d in done] == [(0, 0), (100, 200), (200, 400)]
    for d, a in zip(done, actors, strict=True):
        assert d.returns == _inline(a, 1000 + d.index)
        assert len(d.returns) == EPISODES and all(np.isfinite(d.returns))
    assert not ev.owed


def test_jobs_owed_by_a_dead_process_come_back_as_orphans():
    ev = Evaluator(ENV, ACTING, EPISODES)
    try:
        ev.proc.kill()
        ev.proc.join(timeout=30)
        job = _job(5, _policy(4))
        ev.submit(job)
        deadline = time.monotonic() + 30
        while ev.alive and time.monotonic() < deadline:
            ev.poll()
        assert not ev.alive
        assert ev.poll() == []
        orphans = ev.orphans()
        assert [j.index for j in orphans] == [5]
        assert ev.orphans() == []
    finally:
        ev.close()


def test_an_evaluation_is_the_policy_frozen_at_its_instant_acting_deterministically():
    """Section 4.2: the policy as it is at the evaluation instant (later updates do not reach it),
    deterministic actions (a = pi(s), no noise), 10 episodes by default."""
    from proto import RunConfig

    assert (RunConfig().eval_episodes, RunConfig().eval_every) == (10, 4000)
    actor = _policy(7)
    frozen = {k: v.clone() for k, v in actor.state_dict().items()}
    job = _job(0, actor)
    with torch.no_grad():  # an update after the instant: the job holds its own copy
        for p in actor.parameters():
            p.add_(0.5)
    ev = Evaluator(ENV, ACTING, EPISODES)
    try:
        ev.submit(job)
        (done,) = ev.drain(timeout=120.0)
    finally:
        ev.close()
    ref = _policy(0)
    ref.load_state_dict(frozen)
    # The same returns by hand: a = pi(s) with no exploration noise (mapped from [-1, 1] to the env's
    # action range), reset seeds job.seed + e.
    env = make_env(ENV)
    scale = ActionScale(env.action_space)
    by_hand = []
    for e in range(EPISODES):
        obs, _ = env.reset(seed=job.seed + e)
        total, over = 0.0, False
        while not over:
            with torch.no_grad():
                a = ref(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            obs, r, term, trunc, _ = env.step(scale.to_env(a))
            total, over = total + float(r), term or trunc
        by_hand.append(total)
    assert done.returns == by_hand
    assert done.returns != _inline(actor, job.seed)  # the updated policy would have scored otherwise


class _Sent:
    """Stands in for the learner/<i>/eval publisher: keeps what is put."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def _evaluations(process: Evaluator | None, actor: Actor):
    from learner.evaluator import Evaluations
    from proto.config import LearnerConfig

    cfg = LearnerConfig(id=1, env=ENV, learners=2, eval_every=400, eval_episodes=EPISODES, eval_inline=process is None)
    env = make_env(ENV)
    sent = _Sent()
    params = lambda: {k: v.detach().clone() for k, v in actor.state_dict().items()}  # noqa: E731
    return Evaluations(cfg, ACTING, params, env, ActionScale(env.action_space), 50, sent, process), sent


def test_eval_inline_publishes_what_the_evaluation_process_publishes():
    """--eval-inline (Evaluations without a process) runs each evaluation in the learner's loop, at the
    instant it is due: the same results, in the same order, as the evaluation process."""
    from proto import EvalResult

    results = {}
    for inline in (True, False):
        actor = _policy(11)
        ev = Evaluator(ENV, ACTING, EPISODES) if not inline else None
        evals, sent = _evaluations(ev, actor)
        try:
            for t in range(1, 601):  # 2 learners, R_eval = 400 environment steps: due at t = 200, 400, 600
                if evals.due(t):
                    evals.evaluate(t, evals.index + 1)
                    if inline:  # published before the loop goes on
                        assert len(sent.payloads) == evals.index
                if t == 300:  # phi moves between evaluations
                    with torch.no_grad():
                        for p in actor.parameters():
                            p.mul_(1.5)
            evals.collect(wait=120.0)
        finally:
            evals.close()
        results[inline] = [EvalResult.decode(p) for p in sent.payloads]
    inline, process = results[True], results[False]
    assert [(r.index, r.t, r.env_steps) for r in inline] == [(1, 200, 400), (2, 400, 800), (3, 600, 1200)]
    assert [(r.index, r.t, r.env_steps) for r in process] == [(r.index, r.t, r.env_steps) for r in inline]
    assert [r.returns for r in process] == [r.returns for r in inline]
    assert [r.seed for r in inline] == [50 + 1000 * k for k in (1, 2, 3)]
    assert {r.learner for r in inline + process} == {1}
    assert inline[0].returns != inline[1].returns  # the policy changed between the first two


def test_a_checkpoint_keeps_the_evaluation_in_flight_and_the_last_results():
    """A stop between an evaluation's instant and its result (a learner checkpointed at a signal, its
    evaluation process still running the episodes): the restored learner evaluates the same phi with the
    same seeds and publishes it, and publishes the last results again for a chief that missed them."""
    import io

    from proto import EvalResult

    actor = _policy(12)
    ev = Evaluator(ENV, ACTING, EPISODES)
    evals, sent = _evaluations(ev, actor)
    try:
        evals.evaluate(200, 1)
        evals.collect(wait=120.0)
        os.kill(ev.proc.pid, signal.SIGSTOP)  # the episodes of evaluation 2 never finish before the stop
        evals.evaluate(400, 2)
        buf = io.BytesIO()
        torch.save(evals.state_dict(), buf)  # as learner/checkpoint.py writes it
    finally:
        os.kill(ev.proc.pid, signal.SIGCONT)
        evals.close()
    assert [EvalResult.decode(p).index for p in sent.payloads] == [1]
    with torch.no_grad():  # the restored learner's phi is not the one of the instant
        for p in actor.parameters():
            p.add_(1.0)
    restored, resent = _evaluations(None, actor)
    state = torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    restored.load_state_dict(state)
    assert resent.payloads == []  # nothing before resume() (the learner's chief is not heard yet)
    # Its status announces its predecessor's newest result (the chief waits for what is announced).
    assert restored.published_index == 1
    restored.resume()
    got = [EvalResult.decode(p) for p in resent.payloads]
    assert [(r.index, r.t) for r in got] == [(1, 200), (2, 400)]
    assert resent.payloads[0] == sent.payloads[0]  # evaluation 1 again, as it was sent
    frozen = _policy(12)
    assert got[1].returns == _inline(frozen, 50 + 1000 * 2)  # phi of t = 400, not the one restored
    assert (restored.index, restored.last) == (2, got[1].mean_return)
    assert (restored.published, restored.published_index) == (1, 2)  # sent again: not counted as published



def test_the_budget_end_takes_its_own_evaluation_only_where_no_regular_one_fell():
    # Seen in the Slurm lost-node test: N = 3, R_eval = 1000, t_stop = 28334 after a respread. N t = 85002
    # crosses 85000 there, so evaluation 85 fell at t = 28334, and the end's own made a second row (86)
    # at the same environment steps.
    from learner.evaluator import crosses_eval

    assert crosses_eval(28334, 3, 1000) and not crosses_eval(28333, 3, 1000) and not crosses_eval(28335, 3, 1000)
    assert crosses_eval(1000, 1, 1000) and not crosses_eval(999, 1, 1000)  # N t a multiple: crossed there
    assert crosses_eval(1500, 2, 3000) and not crosses_eval(1501, 2, 3000)
