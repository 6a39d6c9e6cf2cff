"""deploy/slurm.py without a cluster: where the learners go, the check of an allocation too small, the
batch script it writes and the srun step of each process (tests/test_integration_slurm.py runs them)."""

from __future__ import annotations

import shlex

import pytest

from deploy import slurm


def test_learners_fill_the_first_node_then_the_others_in_order():
    lay = slurm.Layout(nodes=3, per_node=2)
    assert lay.capacity == 4 and [lay.node_of(i) for i in range(4)] == [1, 1, 2, 2]
    head = slurm.Layout(nodes=2, per_node=3, head=1)
    assert head.capacity == 4 and [head.node_of(i) for i in range(4)] == [0, 1, 1, 1]


def test_an_allocation_too_small_names_both_numbers(capsys):
    with pytest.raises(SystemExit) as exc:
        slurm.Layout(nodes=2, per_node=1).check(4)
    assert exc.value.code == 2
    assert "--learners 4 do not fit the allocation: 2 nodes hold 1 learners" in capsys.readouterr().err


def _script(tmp_path, *argv: str) -> tuple[str, list[str]]:
    ns, rest = slurm.split([*argv, "--run", "r1", "--run-dir", str(tmp_path), "--env", "Hopper-v5"])
    flags = slurm.run_flags(ns, rest)
    cfg = slurm.resolved(flags)
    layout = slurm.layout_for(ns, cfg.learners, say=lambda _m: None)
    text = slurm.batch_script(cfg, ns, layout, flags, python="/venv/bin/python")
    return text, shlex.split(text.strip().splitlines()[-1])


def test_the_batch_script_asks_for_the_nodes_a_signal_before_the_end_and_requeue(tmp_path):
    text, payload = _script(tmp_path, "--learners-per-node", "2", "--partition", "gpu", "--time", "2:00:00",
                            "--account", "rl", "--sbatch=--mem=8G", "--signal-before", "300")
    lines = text.splitlines()
    assert lines[0] == "#!/bin/bash"
    # 4 learners, 2 a node after the first: 3 nodes, each asking for 2 learners' cores (2 each), not whole nodes.
    for opt in ("--nodes=3", "--ntasks-per-node=1", "--cpus-per-task=4", "--requeue", "--no-kill",
                "--signal=B:USR1@300", "--partition=gpu", "--time=2:00:00", "--account=rl", "--mem=8G",
                "--job-name=ipe-r1", "--open-mode=append", f"--output={tmp_path}/r1/slurm/job-%j.out"):
        assert f"#SBATCH {opt}" in lines, opt
    assert "#SBATCH --exclusive" not in lines and not any("--gres" in line for line in lines)
    assert payload[:4] == ["exec", "/venv/bin/python", "-m", "deploy.slurm"] and "--in-job" in payload
    assert payload[-4:] == ["--run", "r1", "--run-dir", str(tmp_path)]
    assert "--learners-per-node=2" in payload and "--signal-before=300" in payload and "--device" not in payload
    assert "#SBATCH --exclusive" in _script(tmp_path, "--learners-per-node", "2", "--exclusive")[0].splitlines()


def test_gpus_per_learner_asks_slurm_for_them_and_runs_the_learners_on_cuda(tmp_path):
    text, payload = _script(tmp_path, "--learners-per-node", "2", "--gpus-per-learner", "1")
    lines = text.splitlines()
    # Every node holds 2 learners with a GPU each, the first one too (beside the replay server and chief).
    assert "#SBATCH --gres=gpu:2" in lines and "#SBATCH --nodes=2" in lines
    assert payload[payload.index("--device") + 1] == "cuda" and "--gpus-per-learner=1" in payload
    assert "--head-learners=2" in payload
    run = slurm.SlurmRun.__new__(slurm.SlurmRun)
    run.nodes, run.layout = ["a", "b"], slurm.Layout(2, 2, head=2, cpus=3, gpus=1)
    run.placed = {i: run.nodes[run.layout.node_of(i)] for i in range(4)}
    learner = slurm.launch.Role("learner3", "learner", ("--id", "3"))
    step = run.command(learner, ["python", "-m", "learner"])
    # Its own cores and GPU: a step without --overlap, --exact, so two on one node never share them.
    assert step[:step.index("python")] == ["srun", "--nodes=1", "--ntasks=1", "--nodelist=b", "--job-name=learner3",
                                           "--kill-on-bad-exit=0", "--quiet", "--exact", "--cpus-per-task=3",
                                           "--gpus-per-task=1"]
    chief = run.command(slurm.launch.Role("chief", "chief"), ["python", "-m", "chief"])
    assert "--nodelist=a" in chief and "--overlap" in chief and "--gres=none" in chief
    assert not any(a.startswith("--gpus") for a in chief)


def test_the_node_size_sets_the_learners_a_node_holds(monkeypatch):
    monkeypatch.setattr(slurm, "node_size", lambda partition: (32, 4))
    ns, _ = slurm.split(["--cpus-per-learner", "4"])
    assert slurm.layout_for(ns, 16) == slurm.Layout(nodes=3, per_node=8, head=0, cpus=4, gpus=0)
    ns, _ = slurm.split(["--cpus-per-learner", "4", "--gpus-per-learner", "1"])
    assert slurm.layout_for(ns, 8) == slurm.Layout(nodes=2, per_node=4, head=4, cpus=4, gpus=1)
    ns, _ = slurm.split([])  # never more a node than the run has learners
    assert slurm.layout_for(ns, 2).per_node == 2
    with pytest.raises(SystemExit) as exc:  # a first node holding GPUs it does not use
        slurm.layout_for(slurm.split(["--gpus-per-learner", "1", "--head-learners", "1"])[0], 8)
    assert exc.value.code == 2


def test_a_lost_node_s_learner_goes_where_there_is_room():
    lay = slurm.Layout(nodes=4, per_node=2, cpus=1)
    assert [lay.room(k) for k in range(4)] == [0, 2, 2, 2]
    assert [slurm.Layout(2, 1, head=1).room(k) for k in range(2)] == [1, 1]


def test_flags_of_its_own_are_checked():
    for bad in (["--learners-per-node", "0"], ["--nodes", "0"], ["--gpus-per-learner", "-1"], ["--max-requeues", "-1"],
                ["--cpus-per-learner", "0"], ["--interface", "ib0", "--endpoint-host", "h"]):
        with pytest.raises(SystemExit) as exc:
            slurm.split(bad)
        assert exc.value.code == 2
    ns, rest = slurm.split(["--learners", "8", "--nodes", "3"])  # --learners is the run's, not --learners-per-node
    assert ns.learners_per_node is None and rest == ["--learners", "8"]


def test_the_job_s_flags_keep_every_run_flag_once():
    flags = ["--env", "Hopper-v5", "--resume", "--run", "a", "--run-dir=/x", "--endpoint", "tcp/h:1", "--seed", "3"]
    assert slurm._without(flags, "--run", "--run-dir", "--endpoint") == ["--env", "Hopper-v5", "--resume", "--seed",
                                                                        "3"]
