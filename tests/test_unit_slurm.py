"""deploy/slurm.py without a cluster: where the learners go, the check of an allocation too small, and
the batch script it writes (GPUs included, which no test here can run)."""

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
    text = slurm.batch_script(cfg, ns, flags, nodes=3, python="/venv/bin/python")
    return text, shlex.split(text.strip().splitlines()[-1])


def test_the_batch_script_asks_for_the_nodes_a_signal_before_the_end_and_requeue(tmp_path):
    text, payload = _script(tmp_path, "--learners-per-node", "2", "--partition", "gpu", "--time", "2:00:00",
                            "--account", "rl", "--sbatch=--mem=8G", "--signal-before", "300")
    lines = text.splitlines()
    assert lines[0] == "#!/bin/bash"
    for opt in ("--nodes=3", "--exclusive", "--requeue", "--no-kill", "--signal=B:USR1@300", "--partition=gpu",
                "--time=2:00:00", "--account=rl", "--mem=8G", "--job-name=ipe-r1", "--open-mode=append",
                f"--output={tmp_path}/r1/slurm/job-%j.out"):
        assert f"#SBATCH {opt}" in lines, opt
    assert payload[:4] == ["exec", "/venv/bin/python", "-m", "deploy.slurm"] and "--in-job" in payload
    assert payload[-4:] == ["--run", "r1", "--run-dir", str(tmp_path)]
    assert "--learners-per-node=2" in payload and "--device" not in payload


def test_gpus_per_learner_asks_slurm_for_them_and_runs_the_learners_on_cuda(tmp_path):
    text, payload = _script(tmp_path, "--learners-per-node", "2", "--gpus-per-learner", "1")
    assert "#SBATCH --gres=gpu:2" in text.splitlines()  # two learners a node, one GPU each
    assert payload[payload.index("--device") + 1] == "cuda" and "--gpus-per-learner=1" in payload
    run = slurm.SlurmRun.__new__(slurm.SlurmRun)
    run.nodes, run.layout, run.gpus = ["a", "b"], slurm.Layout(2, 2), 1
    learner = slurm.launch.Role("learner1", "learner", ("--id", "1"))
    step = run.command(learner, ["python", "-m", "learner"])
    assert step[:step.index("python")] == ["srun", "--overlap", "--nodes=1", "--ntasks=1", "--nodelist=b",
                                           "--job-name=learner1", "--kill-on-bad-exit=0", "--quiet", "--gpus=1"]
    chief = run.command(slurm.launch.Role("chief", "chief"), ["python", "-m", "chief"])
    assert "--nodelist=a" in chief and not any(a.startswith("--gpus") for a in chief)


def test_flags_of_its_own_are_checked():
    for bad in (["--learners-per-node", "0"], ["--nodes", "0"], ["--gpus-per-learner", "-1"]):
        with pytest.raises(SystemExit) as exc:
            slurm.split(bad)
        assert exc.value.code == 2
    ns, rest = slurm.split(["--learners", "8", "--nodes", "3"])  # --learners is the run's, not --learners-per-node
    assert ns.learners_per_node == 1 and rest == ["--learners", "8"]


def test_the_job_s_flags_keep_every_run_flag_once():
    flags = ["--env", "Hopper-v5", "--resume", "--run", "a", "--run-dir=/x", "--endpoint", "tcp/h:1", "--seed", "3"]
    assert slurm._without(flags, "--run", "--run-dir", "--endpoint") == ["--env", "Hopper-v5", "--resume", "--seed",
                                                                        "3"]
