"""Checkpoints: the atomic files of proto/checkpoint.py, and an algorithm restored from its state doing
the same next updates as the one that was saved, bit for bit, for every --algo."""

from __future__ import annotations

import json

import pytest
import torch

from learner.algorithm import build_algorithm
from learner.envs import EnvDims
from learner.nets import Batch
from proto import RunConfig, checkpoint
from proto.runtime import parse


def _write(text: str):
    return lambda f: f.write(text.encode())


def test_a_checkpoint_is_complete_or_absent(tmp_path):
    folder = tmp_path / "ck"
    assert checkpoint.find(folder) is None
    checkpoint.save(folder, {"a.txt": _write("one")}, {"t": 1}, "d1")
    assert checkpoint.find(folder) == folder
    assert checkpoint.load_marker(folder, "d1")["t"] == 1
    checkpoint.save(folder, {"a.txt": _write("two")}, {"t": 2}, "d1")
    assert (folder / "a.txt").read_text() == "two" and checkpoint.load_marker(folder, "d1")["t"] == 2
    assert not (tmp_path / "ck.old").exists() and not (tmp_path / "ck.new").exists()
    # Cut between its two renames: the previous checkpoint (now ck.old) is found.
    (tmp_path / "ck").rename(tmp_path / "ck.old")
    assert checkpoint.find(folder) == tmp_path / "ck.old"
    # A folder without its marker (cut before it was written) is no checkpoint.
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "a.txt").write_text("x")
    assert checkpoint.find(bare) is None


def test_a_damaged_or_foreign_checkpoint_is_refused(tmp_path):
    folder = checkpoint.save(tmp_path / "ck", {"a.txt": _write("one")}, {"t": 1}, "d1")
    with pytest.raises(checkpoint.CheckpointError, match="other flags"):
        checkpoint.load_marker(folder, "d2")
    (folder / "a.txt").write_text("changed")
    with pytest.raises(checkpoint.CheckpointError, match="damaged: a.txt"):
        checkpoint.load_marker(folder, "d1")
    assert json.loads((folder / checkpoint.MARKER).read_text())["config_digest"] == "d1"


def test_a_checkpoint_of_another_protocol_version_is_refused_by_name(tmp_path):
    """A checkpoint holds encoded messages (kept transitions, the guide): one of protocol version 1, with no
    format in its marker, is refused with its version named, not half read."""
    folder = checkpoint.save(tmp_path / "ck", {"a.txt": _write("one")}, {"t": 1}, "d1")
    marker = json.loads((folder / checkpoint.MARKER).read_text())
    assert marker["format"] == checkpoint.FORMAT == 3
    del marker["format"]
    (folder / checkpoint.MARKER).write_text(json.dumps(marker))
    with pytest.raises(checkpoint.CheckpointError, match="format 1 .protocol version 1.; this version reads format 3"):
        checkpoint.load_marker(folder, "d1")
    marker["format"] = 2  # version 2: the step accounting rode on the learners' statuses
    (folder / checkpoint.MARKER).write_text(json.dumps(marker))
    with pytest.raises(checkpoint.CheckpointError, match="format 2 .protocol version 2.; this version reads format 3"):
        checkpoint.load_marker(folder, "d1")


def test_the_run_digest_ignores_each_process_s_own_flags():
    base = RunConfig()
    same = RunConfig(device="cpu", endpoint="tcp/10.0.0.1:7447", status_period=2.0, run_dir="elsewhere")
    assert base.digest() == same.digest()
    assert RunConfig(lr=3e-4).digest() != base.digest() and RunConfig(learners=2).digest() != base.digest()


def _batch(seed: int, obs: int, act: int, n_actions: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    a = (torch.randint(0, n_actions, (16, 1), generator=g).float() if n_actions
         else torch.rand(16, act, generator=g) * 2 - 1)
    return Batch(torch.randn(16, obs, generator=g), a, torch.randn(16, generator=g), torch.randn(16, obs, generator=g),
                 (torch.rand(16, generator=g) < 0.1).float())


@pytest.mark.parametrize("args", [["--algo", "td3"], ["--algo", "sac"], ["--algo", "sac", "--sac-variant", "v2"],
                                  ["--algo", "dqn", "--target-update", "3"]])
def test_a_restored_algorithm_does_the_same_next_updates(args):
    cfg = parse(RunConfig, "test", [*args, "--hidden", "16", "16"])
    n_actions = 2 if cfg.algo == "dqn" else 0
    dims = EnvDims(5, 1 if n_actions else 2, n_actions)
    cpu = torch.device("cpu")
    a = build_algorithm(cfg, dims, cpu, noise_seed=11)
    for k in range(7):  # optimiser moments, target nets and generators away from their start
        a.update(_batch(k, 5, dims.act_dim, n_actions), 0.5, guided=k % 2 == 0)
        a.end_of_step(k + 1)
    saved = a.state_dict()
    b = build_algorithm(cfg, dims, cpu, noise_seed=99)  # another noise stream: the state must replace it
    b.load_state_dict(saved)
    assert (b.updates, b.policy_steps) == (a.updates, a.policy_steps)
    for k in range(7, 12):
        batch = _batch(k, 5, dims.act_dim, n_actions)
        out_a, out_b = a.update(batch, 0.5, True), b.update(batch, 0.5, True)
        a.end_of_step(k + 1)
        b.end_of_step(k + 1)
        assert {n: v.item() for n, v in out_a.items()} == {n: v.item() for n, v in out_b.items()}
    sa, sb = a.state_dict(), b.state_dict()
    for name, s in sa.items():
        if isinstance(s, dict) and "state" not in s:  # a module's state dict
            assert all(torch.equal(s[k], sb[name][k]) for k in s), name


def test_an_algorithm_state_without_a_network_is_refused():
    cfg = parse(RunConfig, "test", ["--hidden", "8"])
    a = build_algorithm(cfg, EnvDims(3, 1, 0), torch.device("cpu"), 0)
    state = a.state_dict()
    del state["critic"]
    with pytest.raises(checkpoint.CheckpointError, match="critic"):
        a.load_state_dict(state)
