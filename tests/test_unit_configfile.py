"""--config FILE (proto/configfile.py, proto/runtime.parse) and where deploy/local.sh puts a run
(deploy/launch.place): TOML, YAML and JSON files under the flags, over the presets; config.json of a run
is itself a config; one line naming the key for each bad value; unique run names, runs/latest, a free port."""

from __future__ import annotations

import dataclasses
import json
import os
import socket

import pytest

from deploy import launch
from proto import RunConfig
from proto.config import LearnerConfig
from proto.configfile import ConfigFileError, load
from proto.runtime import EXIT_BAD_INPUT, parse


def cli(*args: str) -> RunConfig:
    return parse(RunConfig, "test", list(args))


def bad(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as exc:
        cli(*args)
    assert exc.value.code == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err  # one line
    return err


@pytest.mark.parametrize("suffix, text", [
    (".toml", 'env = "Walker2d-v5"\nenv-steps = 20_000\nhidden = [64, 32]\nbarrier = false\nreward_scale = 3\n'),
    (".yaml", "env: Walker2d-v5\nenv-steps: 20000\nhidden: [64, 32]\nbarrier: false\nreward_scale: 3\n"),
    (".json", '{"env": "Walker2d-v5", "env_steps": 20000, "hidden": [64, 32], "barrier": false, '
              '"reward_scale": 3}'),
])
def test_a_file_gives_the_defaults_and_the_flags_win(tmp_path, suffix, text):
    f = tmp_path / f"exp{suffix}"
    f.write_text(text)
    cfg = cli("--config", str(f), "--seed", "3")
    assert (cfg.env, cfg.env_steps, cfg.hidden, cfg.barrier, cfg.reward_scale) == ("Walker2d-v5", 20000, (64, 32),
                                                                                    False, 3.0)
    assert cfg.seed == 3 and cfg.period == 250  # a flag on top; RunConfig's own default where neither says
    assert cli("--config", str(f), "--env-steps", "500").env_steps == 500
    assert cfg.run == "Walker2d-v5__td3-ipe__s3"  # the default name (deploy/local.sh adds the time)


def test_the_presets_of_the_files_algo_method_and_env_apply_under_the_file(tmp_path):
    f = tmp_path / "single.toml"
    f.write_text('method = "single"\nenv = "Ant-v5"\n')
    cfg = cli("--config", str(f))
    assert (cfg.learners, cfg.t_initial) == (1, 10000)  # TD3 alone on Ant: Fujimoto et al.'s 10,000 steps
    f.write_text('method = "single"\nenv = "Ant-v5"\nt-initial = 77\n')
    assert cli("--config", str(f)).t_initial == 77  # the file over the preset
    assert cli("--config", str(f), "--env", "Hopper-v5").env == "Hopper-v5"


def test_a_runs_config_json_repeats_it_exactly(tmp_path):
    run = cli("--algo", "sac", "--env", "Walker2d-v5", "--seed", "4", "--learners", "3", "--hidden", "32", "32",
              "--run", "orig", "--run-dir", str(tmp_path), "--no-barrier", "--updates-per-step", "2")
    run.write(tmp_path / "orig" / "config.json")
    again = cli("--config", str(tmp_path / "orig" / "config.json"))
    assert dataclasses.replace(again, config=None) == run
    assert again.digest() == run.digest()
    saved = json.loads((tmp_path / "orig" / "config.json").read_text())
    assert "config" not in saved  # the values, not where they came from
    # learners read the same file (with their --id on top)
    learner = parse(LearnerConfig, "test", ["--config", str(tmp_path / "orig" / "config.json"), "--id", "2"])
    assert learner.id == 2 and learner.digest() == run.digest()


@pytest.mark.parametrize("text, message", [
    ("lrr = 0.1\n", "unknown key 'lrr' (did you mean 'lr'?)"),
    ('lr = "fast"\n', "key 'lr' must be a number, got 'fast'"),
    ("env-steps = 1.5\n", "key 'env-steps' must be an integer, got 1.5"),
    ('method = "fancy"\n', "key 'method' must be one of ipe, reload, eso, drl, single, got 'fancy'"),
    ('hidden = ["a"]\n', "key 'hidden' must be an integer, got ['a']"),
    ("barrier = 1\n", "key 'barrier' must be true or false, got 1"),
    ('config = "other.toml"\n', "key 'config': a config file cannot name another"),
    ("period = [0\n", "not valid TOML"),
    ("[flags]\nlr = 1\n", "unknown key 'flags'"),
])
def test_each_bad_key_gets_one_line_naming_it(tmp_path, capsys, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    err = bad(capsys, "--config", str(f))
    assert err.startswith(f"error: --config {f}: ") and message in err


def test_impossible_values_and_unreadable_files(tmp_path, capsys):
    f = tmp_path / "zero.yaml"
    f.write_text("period: 0\n")
    assert bad(capsys, "--config", str(f)) == "error: --period must be at least 1, got 0"
    f.write_text("- a list\n")
    assert "must be a table of flags, not a list" in bad(capsys, "--config", str(f))
    assert "cannot read it" in bad(capsys, "--config", str(tmp_path / "none.toml"))
    (tmp_path / "x.ini").write_text("")
    assert "unknown file type '.ini'" in bad(capsys, "--config", str(tmp_path / "x.ini"))
    with pytest.raises(ConfigFileError, match="unknown key 'id'"):  # a run's file: no learner's own id
        load(_write(tmp_path / "id.toml", "id = 1\n"), RunConfig)


def _write(path, text):
    path.write_text(text)
    return path


# --- deploy/local.sh: the run's folder and endpoint -------------------------------------------------

def test_a_run_without_a_name_gets_a_fresh_folder_and_latest_points_at_it(tmp_path, monkeypatch):
    # Both runs start within the same second (the clock is held: a real second boundary between the two
    # would give the second run a name of its own without the suffix this checks).
    monkeypatch.setattr(launch.time, "strftime", lambda fmt: "20261217-120000")
    args = ["--run-dir", str(tmp_path), "--env", "InvertedPendulum-v5", "--seed", "2"]
    first = cli(*args)
    argv, _ = launch.place(first, args)
    assert first.run == "InvertedPendulum-v5__td3-ipe__s2__20261217-120000" and argv[-4:-2] == ["--run", first.run]
    second = cli(*args)
    launch.place(second, args)  # the same second: the name gets -2
    assert second.run == first.run + "-2"
    assert os.readlink(tmp_path / "latest") == second.run  # relative: the folder may move
    assert json.loads((tmp_path / second.run / "config.json").read_text())["run"] == second.run


def test_a_named_run_never_lands_in_an_old_runs_folder(tmp_path, capsys):
    args = ["--run-dir", str(tmp_path), "--run", "mine"]
    launch.place(cli(*args), args)
    with pytest.raises(SystemExit) as exc:
        launch.place(cli(*args), args)
    assert exc.value.code == EXIT_BAD_INPUT and "holds run mine already: --resume" in capsys.readouterr().err
    resumed = cli(*args, "--resume")
    launch.place(resumed, [*args, "--resume"])
    assert resumed.run == "mine"
    # a --config file's name (a run's config.json, repeated): a new folder beside it, not refused
    cfg_file = str(tmp_path / "mine" / "config.json")
    again = cli("--config", cfg_file)
    launch.place(again, ["--config", cfg_file])
    assert again.run == "mine-2"


def test_the_endpoint_moves_to_a_free_port_only_when_ours_and_taken(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        taken = f"tcp/127.0.0.1:{port}"
        moved = launch.free_endpoint(taken)
        assert moved.startswith("tcp/127.0.0.1:") and moved != taken
        f = _write(tmp_path / "e.toml", f'endpoint = "{taken}"\nrun-dir = "{tmp_path}"\n')
        cfg = cli("--config", str(f))
        _, ours = launch.place(cfg, ["--config", str(f)])
        assert ours and cfg.endpoint != taken  # a file's endpoint on this machine: moved
        given = cli("--run-dir", str(tmp_path), "--endpoint", taken)
        _, ours = launch.place(given, ["--run-dir", str(tmp_path), "--endpoint", taken])
        assert not ours and given.endpoint == taken  # the user's own: kept (and the replay server says why not)
    assert launch.free_endpoint("tls/10.0.0.5:7447") == "tls/10.0.0.5:7447"  # another machine's: not ours


def test_resume_needs_the_run_named(tmp_path, capsys):
    args = ["--run-dir", str(tmp_path), "--resume"]
    with pytest.raises(SystemExit) as exc:
        launch.place(cli(*args), args)
    assert exc.value.code == EXIT_BAD_INPUT and "--resume goes on with a run: name it" in capsys.readouterr().err
