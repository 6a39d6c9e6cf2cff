"""Bad input gets one clear error and a non-zero exit before anything is half-started; malformed
messages on any key are dropped and counted, never crash a process, never enter the buffer."""

from __future__ import annotations

import socket

import numpy as np
import pytest
import torch
from conftest import Observer, events, finish, local_sh, module

from proto import EpisodeReward, Guide, Keys, SampleReply, SampleRequest, Transitions
from proto.rows import RowLayout
from proto.runtime import EXIT_BAD_INPUT, EXIT_PEER_MISSING, EXIT_TRANSPORT
from proto.transport import BLOCK

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def _refused(tmp_path, args, code, needle):
    p = local_sh(["--run", "bad", "--run-dir", str(tmp_path), *args])
    rc, out = finish(p, timeout=120)
    assert rc == code, out
    assert needle in out, out
    assert out.count("error:") == 1, out
    assert not (tmp_path / "bad" / "replay.log").exists(), "a process was started"


def test_unknown_env(tmp_path, endpoint):
    _refused(tmp_path, ["--env", "NoSuchEnv-v0", "--endpoint", endpoint], EXIT_BAD_INPUT, "does not know env")


def test_discrete_env_for_td3(tmp_path, endpoint):
    _refused(tmp_path, ["--env", "CartPole-v1", "--endpoint", endpoint], EXIT_BAD_INPUT, "continuous")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: --device cuda is valid here")
def test_cuda_without_a_gpu(tmp_path, endpoint):
    _refused(tmp_path, ["--device", "cuda", "--endpoint", endpoint], EXIT_BAD_INPUT, "sees no CUDA device")


def test_zero_learners(tmp_path, endpoint):
    _refused(tmp_path, ["--learners", "0", "--endpoint", endpoint], EXIT_BAD_INPUT, "--learners")


def test_unknown_flag(tmp_path, endpoint):
    p = local_sh(["--run", "bad", "--run-dir", str(tmp_path), "--endpoint", endpoint, "--no-such-flag", "3"])
    rc, out = finish(p, timeout=120)
    assert rc == EXIT_BAD_INPUT, out
    assert "no-such-flag" in out
    assert not (tmp_path / "bad" / "replay.log").exists()


def test_endpoint_that_cannot_be_bound(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = local_sh(["--run", "busy", "--run-dir", str(tmp_path), "--env", "InvertedPendulum-v5",
                      "--endpoint", f"tcp/127.0.0.1:{port}"])
        rc, out = finish(p, timeout=120)
    assert rc == EXIT_TRANSPORT, out
    assert "cannot listen on" in out and str(port) in out, out
    assert not (tmp_path / "busy" / "chief.log").exists(), "the chief was started"


def test_learner_without_replay_server(endpoint):
    p = module("learner", ["--run", "lonely", "--env", "InvertedPendulum-v5", "--endpoint", endpoint,
                           "--peer-timeout", "2"])
    rc, out = finish(p, timeout=60)
    assert rc == EXIT_PEER_MISSING, out
    assert "replay server" in out


def test_learner_whose_chief_never_appears(tmp_path, endpoint, procs):
    replay = module("replay", ["--run", "nochief", "--endpoint", endpoint, "--run-dir", str(tmp_path)])
    procs.append(replay)
    p = module("learner", ["--run", "nochief", "--env", "InvertedPendulum-v5", "--endpoint", endpoint,
                           "--peer-timeout", "3", "--run-dir", str(tmp_path)])
    procs.append(p)
    rc, out = finish(p, timeout=60)
    assert rc == EXIT_PEER_MISSING, out
    assert [e["timeout"] for e in events(tmp_path / "nochief", "learner0", "waiting_for_chief")] == [3.0]
    assert "the chief of run nochief did not appear within 3 s" in out


def test_malformed_messages_are_dropped_and_counted(endpoint, procs):
    run = "garbage"
    keys = Keys(run)
    # InvertedPendulum-v5: the buffer is laid out for 4-dim observations and 1-dim actions.
    replay = module("replay", ["--run", run, "--endpoint", endpoint, "--learners", "2", "--status-period", "0.1",
                               "--env", "InvertedPendulum-v5"])
    procs.append(replay)
    obs = Observer(run, endpoint)
    try:
        s = obs.session
        obs.wait(lambda: len(obs.replay) > 0, 30, "the replay server's status")
        def step(t: int = 1, learner: int = 0, obs_dim: int = 4, reward: float = 1.0, incarnation: str = "",
                 terminated: float = 0.0) -> Transitions:
            """A group of one transition: obs 0, action 0, next_obs 1 (proto/rows.py's layout)."""
            r = np.concatenate([np.zeros(obs_dim + 1), [reward], np.ones(obs_dim), [terminated]]).astype(np.float32)
            return Transitions(learner=learner, t=t, rows=r[None], truncated=np.ones(1, bool), incarnation=incarnation)

        pub0 = s.declare_publisher(keys.transitions(0), congestion_control=BLOCK)
        bad = [
            b"\xc1 not msgpack",
            b"\x93\x01\x02\x03",  # a msgpack list, not a map
            step(reward=float("nan")).encode(),
            step(terminated=0.5).encode(),  # terminated neither 0 nor 1
            step(learner=1).encode(),  # id does not match the key
        ]
        pub0.put(step().encode())
        for b in bad:
            pub0.put(b)
        s.put(keys.transitions(7), step(learner=7).encode(), congestion_control=BLOCK)
        # A transition with other dimensions than the env's.
        pub0.put(step(obs_dim=3).encode())
        s.put(keys.control, b"\x00garbage", congestion_control=BLOCK)
        pub0.put(step(t=2).encode())
        obs.wait(lambda: obs.replay[-1].inserts == 2 and obs.replay[-1].rejected.get("transitions", 0) == 7, 30,
                 "2 inserts and 7 rejected transitions")
        assert obs.replay[-1].size == 2
        assert obs.replay[-1].rejected.get("control") == 1
        # Queries: a garbage request gets an error reply; a good one gets 2 batches of 4 of the 2 transitions.
        replies = list(s.get(keys.replay_sample, payload=b"\xff\xff", timeout=5))
        assert len(replies) == 1 and replies[0].err is not None
        replies = list(s.get(keys.replay_sample, payload=SampleRequest(learner=0, batches=2, batch_size=4).encode(),
                             timeout=5))
        batch = SampleReply.decode(replies[0].ok.payload.to_bytes())
        f = RowLayout.of_width(batch.rows.shape[-1], batch.obs_dim).fields(batch.rows)
        assert f.obs.shape == (2, 4, 4) and batch.size == 2
        assert np.all(f.next_obs == 1.0) and np.all(f.terminated == 0.0)
        # A transition sent again (the same incarnation, a t not above the last taken) is a duplicate, not a row.
        for t in (9, 9, 8, 10):
            pub0.put(step(t=t, incarnation="x").encode())
        obs.wait(lambda: obs.replay[-1].inserts == 4 and obs.replay[-1].duplicates == 2, 30, "2 duplicates")
        assert obs.replay[-1].received == {"0": 10} and obs.replay[-1].incarnations == {"0": "x"}
        assert replay.poll() is None, "the replay server died"
    finally:
        obs.close()


def test_chief_survives_garbage(tmp_path, endpoint, procs):
    run = "garbage2"
    keys = Keys(run)
    procs.append(module("replay", ["--run", run, "--endpoint", endpoint]))
    chief = module("chief", ["--run", run, "--endpoint", endpoint, "--learners", "2", "--status-period", "0.1",
                             "--run-dir", str(tmp_path)])
    procs.append(chief)
    obs = Observer(run, endpoint)
    try:
        obs.wait(lambda: len(obs.chief) > 0, 30, "the chief's status")
        s = obs.session
        for key in (keys.episode(0), keys.report(1), keys.evaluation(0), keys.learner_status(1), keys.episode(9)):
            s.put(key, b"\x82\xa1v\x01\xa4kind\xa3bad", congestion_control=BLOCK)
        s.put(keys.episode(0), EpisodeReward(learner=1, t=1, episode=1, reward=1.0, length=1).encode(),
              congestion_control=BLOCK)  # learner id does not match the key
        s.put(keys.episode(1), EpisodeReward(learner=1, t=5, episode=1, reward=42.0, length=5).encode(),
              congestion_control=BLOCK)
        obs.wait(lambda: obs.chief[-1].learners[1].last_reward == 42.0, 30, "the valid episode reward")
        row0 = obs.chief[-1].learners[0]
        assert row0.episodes == 0 and row0.last_reward is None
        assert chief.poll() is None, "the chief died"
    finally:
        obs.close()


def test_a_bad_guide_does_not_kill_a_learner(observed_run):
    run = "badguide"
    p, obs = observed_run(run, 1, 2000)
    obs.wait(lambda: max(obs.guides, default=-1) >= 2, 120, "guide 2")
    good = obs.guides[max(obs.guides)]
    k = good.period + 1
    wrong_names = Guide(period=k, t=k * 50, best=0, beta=1.0, params={"bad": np.zeros(3, np.float32)}, budget_seq=1)
    wrong_shapes = Guide(period=k, t=k * 50, best=0, beta=1.0, budget_seq=1,
                         params={n: np.zeros((2, 2), np.float32) for n in good.params})
    stray = Guide(period=10**6, t=0, best=0, beta=1.0, params=dict(good.params), budget_seq=1)
    for g in (wrong_names, wrong_shapes, stray):
        obs.session.put(Keys(run).guide, g.encode(), congestion_control=BLOCK)
    obs.wait(lambda: obs.learners[0][-1].rejected.get("guide") == 3, 60, "the learner to reject 3 guides")
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    assert obs.learners[0][-1].phase == "done"


def test_a_second_chief_of_the_same_run_is_refused(tmp_path, endpoint, procs):
    run = "twochiefs"
    procs.append(module("replay", ["--run", run, "--endpoint", endpoint]))
    first = module("chief", ["--run", run, "--endpoint", endpoint, "--run-dir", str(tmp_path)])
    procs.append(first)
    obs = Observer(run, endpoint)
    try:
        obs.wait(lambda: len(obs.chief) > 0, 30, "the first chief's status")
        second = module("chief", ["--run", run, "--endpoint", endpoint, "--run-dir", str(tmp_path)])
        procs.append(second)
        rc, out = finish(second, timeout=60)
        assert rc == EXIT_BAD_INPUT, out
        assert "a chief of run twochiefs is already running" in out
        assert first.poll() is None
    finally:
        obs.close()


def test_a_learner_with_other_flags_is_refused(tmp_path, endpoint, procs):
    """A learner whose run flags differ from the chief's would learn another problem: it exits 2 naming
    each flag, and the run never sees it (only each process's own flags, like --device, may differ)."""
    run = "foreign"
    common = ["--run", run, "--endpoint", endpoint, "--env", "InvertedPendulum-v5", "--run-dir", str(tmp_path)]
    procs.append(module("replay", common))
    procs.append(module("chief", [*common, "--learners", "1", "--status-period", "0.1"]))
    obs = Observer(run, endpoint)
    try:
        obs.wait(lambda: len(obs.chief) > 0, 30, "the chief's status")
        p = module("learner", [*common, "--id", "0", "--learners", "1", "--period", "500", "--seed", "7",
                               "--device", "cpu", "--torch-threads", "1"])
        procs.append(p)
        rc, out = finish(p, timeout=120)
        assert rc == EXIT_BAD_INPUT, out
        assert "flags differ from those of run foreign" in out, out
        assert "--period 500 (the run: 250)" in out and "--seed 7 (the run: 0)" in out, out
        assert "--device" not in out and "--torch-threads" not in out, out
        assert obs.chief[-1].learners[0].alive is False and obs.chief[-1].phase == "start"
    finally:
        obs.close()
