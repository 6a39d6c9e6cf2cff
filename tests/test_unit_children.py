"""A learner's children forked before it joins its run (learner/agent.py, fork_children; learner/child.py):
they act and evaluate exactly as children started in a fresh interpreter, share the learner's loaded
modules instead of importing them again, name themselves, and keep no copy of the learner's ends of
their pipes.

The fork runs in a fresh interpreter of its own (as a learner does it, with no other thread), not in
the test process, whose Zenoh sessions of other tests may have threads."""

from __future__ import annotations

import json
import subprocess

import pytest
from conftest import PY, ROOT

SCRIPT = r"""
import json, os
import torch

from learner.agent import fork_children
from learner.algorithm import build_acting
from learner.envproc import ActingSpec, EnvProcess
from learner.envs import env_dims, make_env
from learner.evaluator import EvalJob, Evaluator
from learner.seeds import LearnerSeeds
from learner.td3 import Actor
from proto import LearnerConfig
from proto.runtime import parse

cfg = parse(LearnerConfig, "test", ["--id", "1", "--env", "InvertedPendulum-v5", "--hidden", "16", "16",
                                    "--env-process", "on", "--eval-episodes", "2", "--seed", "3"])
kids = fork_children(cfg)
torch.manual_seed(5)
actor = Actor(4, 1, (16, 16))  # phi^i, built after the fork, as the learner builds its algorithm
kids.envproc.bind(actor)
job = EvalJob(index=1, t=50, env_steps=100, params={k: v.numpy().copy() for k, v in actor.state_dict().items()},
              seed=1000)


def links(pid):
    return {os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")}


def run(envproc, evaluator):
    steps = [envproc.reset(7).tolist()]
    for t in range(60):  # 20 uniform steps (T_initial), then the policy with its noise
        envproc.act(t < 20, 0, t)
        a, nxt, r, term, trunc, _ = envproc.collect()
        steps.append((a.tolist(), nxt.tolist(), r, term, trunc))
    evaluator.submit(job)
    return steps, [d.returns for d in evaluator.drain(timeout=120.0)]


children = (kids.envproc, kids.evaluator)
forked = run(*children)
ends = {os.readlink(f"/proc/self/fd/{c.conn.fileno()}") for c in children}
out = {
    "start_methods": [type(c.proc).__name__ for c in children],
    "names": [open(f"/proc/{c.proc.pid}/comm").read().strip() for c in children],
    "command_lines": [open(f"/proc/{c.proc.pid}/cmdline").read().replace("\0", " ").strip() for c in children],
    "pid": os.getpid(),
    "parent_ends_in_children": sorted(e for c in children for e in links(c.proc.pid) & ends),
}
kids.close()

env = make_env(cfg.env, cfg.algo)
acting = build_acting(cfg, env_dims(env))
seeds = LearnerSeeds.of(cfg.seed, cfg.id)
spawned = (EnvProcess(ActingSpec(cfg.env, seeds.actions, seeds.acting_noise, acting), actor),
           Evaluator(cfg.env, acting, cfg.eval_episodes))
try:
    out["spawned_start_methods"] = [type(c.proc).__name__ for c in spawned]
    out["same"] = json.dumps(forked) == json.dumps(run(*spawned))
finally:
    for c in spawned:
        c.close()
out["evaluations"] = forked[1]

# --eval-inline and no env process: nothing to fork, the learner evaluates in its own loop.
import multiprocessing
cfg = parse(LearnerConfig, "test", ["--env", "InvertedPendulum-v5", "--env-process", "off", "--eval-inline"])
kids = fork_children(cfg)
out["inline"] = [kids.envproc is None, kids.evaluator is None, multiprocessing.active_children() == []]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def forked() -> dict:
    p = subprocess.run([PY, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-4000:]
    return json.loads(p.stdout.splitlines()[-1])


def test_forked_children_act_and_evaluate_as_spawned_ones(forked):
    assert forked["start_methods"] == ["ForkProcess", "ForkProcess"]
    assert forked["spawned_start_methods"] == ["SpawnProcess", "SpawnProcess"]
    assert forked["names"] == ["ipe-env", "ipe-evaluator"]
    # Not the learner's command line, which a fork would copy: `pkill -f "learner --id 1"` finds the learner alone.
    assert forked["command_lines"] == [f"ipe-env of pid {forked['pid']}", f"ipe-evaluator of pid {forked['pid']}"]
    assert forked["same"], "the forked children's transitions or returns differ from the spawned ones'"
    assert len(forked["evaluations"]) == 1 and len(forked["evaluations"][0]) == 2


def test_eval_inline_forks_no_evaluation_process(forked):
    assert forked["inline"] == [True, True, True]


def test_a_forked_child_keeps_no_copy_of_the_learners_pipe_ends(forked):
    # Each pipe's end-of-file must still mean that the learner is gone (learner/child.py).
    assert forked["parent_ends_in_children"] == []
