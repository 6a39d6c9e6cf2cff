"""--algo and --method: each algorithm's defaults from the paper, the action layouts D stores, and one
acting path for every algorithm (learner/algorithm.py, learner/acting.py, learner/envs.py, proto/config.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from learner.acting import DQNActing
from learner.algorithm import ALGORITHMS, build_acting, build_algorithm
from learner.envproc import choose_action
from learner.envs import ActionScale, DiscreteActions, EnvError, action_scale, env_dims, make_env
from proto import LearnerConfig
from proto.runtime import parse


def cfg(*args: str) -> LearnerConfig:
    return parse(LearnerConfig, "test", list(args))


def test_each_algorithm_starts_from_the_papers_values_and_a_flag_still_wins():
    td3 = cfg()
    assert (td3.hidden, td3.lr, td3.batch_size, td3.t_initial, td3.period, td3.d_search) == (
        (400, 300), 1e-3, 100, 250, 250, 0.04)
    sac = cfg("--algo", "sac")  # Appendix D.1
    assert (sac.hidden, sac.lr, sac.tau, sac.batch_size, sac.t_initial, sac.period, sac.d_search) == (
        (256, 256), 3e-4, 5e-3, 256, 250, 500, 0.01)
    assert sac.sac_reward_scale == 5.0 and cfg("--algo", "sac", "--env", "Humanoid-v5").sac_reward_scale == 10.0
    assert cfg("--algo=sac", "--reward-scale", "3").sac_reward_scale == 3.0
    assert cfg("--algo", "sac", "--batch-size", "64", "--period", "100").batch_size == 64
    assert cfg("--algo", "dqn").env == "CartPole-v1"
    assert cfg("--method", "reload").period == 5000  # M' of section 4.3
    assert cfg("--method", "reload", "--period", "700").period == 700
    assert cfg("--method", "single").learners == 1
    # The two sides of each method agree on whether it exchanges periods: only IPE and Re-TD3 do.
    from chief.methods import METHODS as CHIEF
    from learner.methods import METHODS as LEARNER

    assert set(CHIEF) == set(LEARNER) == {"ipe", "reload", "eso", "drl", "single"}
    assert {m for m in CHIEF if CHIEF[m].periods} == {m for m in LEARNER if LEARNER[m].exchanges_periods} == {
        "ipe", "reload"}


@pytest.mark.parametrize("args, message", [
    (["--method", "single", "--learners", "3"], "--method single is one learner alone"),
    (["--train-freq", "0"], "--train-freq must be at least 1"),
    (["--actor-sync", "0"], "--actor-sync must be at least 1"),
    (["--eps-end", "1.5"], "--eps-start and --eps-end must be in [0, 1]"),
    (["--algo", "sac", "--reward-scale", "0"], "--reward-scale must be > 0"),
])
def test_bad_method_and_algorithm_flags_get_one_clear_error(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        cfg(*args)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_each_algorithm_refuses_envs_it_cannot_act_in():
    with pytest.raises(EnvError, match="dqn needs a discrete action space"):
        make_env("Hopper-v5", "dqn")
    with pytest.raises(EnvError, match="sac needs a continuous"):
        make_env("CartPole-v1", "sac")
    make_env("CartPole-v1", "dqn").close()


def test_a_discrete_action_travels_as_its_index_in_a_float_vector():
    space = gym.spaces.Discrete(3, start=-1)  # actions -1, 0, 1
    scale = action_scale(space)
    assert isinstance(scale, DiscreteActions) and scale.identity
    assert np.array_equal(scale.store(np.int64(1)), np.array([2.0], np.float32))  # index 2 of [-1, 0, 1]
    assert scale.step_action(np.array([2.0], np.float32)) == 1
    assert scale.step_action(np.array([0.0], np.float32)) == -1
    box = action_scale(gym.spaces.Box(-2.0, 2.0, (2,), np.float32))
    assert isinstance(box, ActionScale) and not box.identity
    assert np.array_equal(box.to_env(np.array([0.5, -1.0], np.float32)), np.array([1.0, -2.0], np.float32))


def test_dqn_acting_is_epsilon_greedy_from_t_initial_on():
    acting = DQNActing(4, 2, (8,), eps_start=1.0, eps_end=0.0, eps_decay=100, t_initial=50)
    assert acting.epsilon(10) == 1.0 and acting.epsilon(50) == 1.0
    assert acting.epsilon(100) == pytest.approx(0.5) and acting.epsilon(150) == 0.0 and acting.epsilon(10**6) == 0.0
    torch.manual_seed(0)
    q = acting.make_policy()
    env = make_env("CartPole-v1", "dqn")
    obs = env.reset(seed=0)[0]
    greedy = int(torch.argmax(q(torch.as_tensor(obs, dtype=torch.float32))))
    scale = action_scale(env.action_space)
    rng = np.random.default_rng(0)
    # epsilon 0 after the schedule: always the argmax, stored as [a], stepped as the int a
    for _ in range(20):
        a = choose_action(acting, q, obs, False, env.action_space, rng, 10**6, scale)
        assert a.dtype == np.float32 and a.shape == (1,) and a[0] == greedy
        assert scale.step_action(a) == greedy
    # before T_initial: uniform over both actions
    seen = {int(choose_action(acting, q, obs, True, env.action_space, rng, 1, scale)[0]) for _ in range(50)}
    assert seen == {0, 1}
    env.close()


def _algo(*args: str):
    c = cfg(*args, "--hidden", "8", "8")
    return build_algorithm(c, env_dims(make_env(c.env, c.algo)), torch.device("cpu"), 1)


def test_dqn_updates_every_f_th_opportunity_and_the_others_every_one():
    dqn = _algo("--algo", "dqn", "--train-freq", "4")
    assert [dqn.updates_at(t, 1) for t in range(1, 9)] == [0, 0, 0, 1, 0, 0, 0, 1]
    assert [dqn.updates_at(t, 4) for t in range(1, 4)] == [1, 1, 1]
    for algo in ("td3", "sac"):
        assert [_algo("--algo", algo, "--env", "InvertedPendulum-v5").updates_at(t, 4) for t in range(1, 4)] == [4] * 3


@pytest.mark.parametrize("algo, env, extra", [("td3", "InvertedPendulum-v5", ()), ("sac", "InvertedPendulum-v5", ()),
                                              ("sac", "InvertedPendulum-v5", ("--sac-variant", "v2")),
                                              ("dqn", "CartPole-v1", ())])
def test_every_algorithm_has_the_interface_the_learner_uses(algo, env, extra):
    c = cfg("--algo", algo, "--env", env, "--hidden", "16", "16", "--batch-size", "8", *extra)
    e = make_env(env, algo)
    dims = env_dims(e)
    obs_dim, act_dim, n = dims
    assert act_dim == (1 if algo == "dqn" else e.action_space.shape[0]) and (n > 0) == (algo == "dqn")
    assert set(ALGORITHMS) == {"td3", "sac", "dqn"}
    a = build_algorithm(c, dims, torch.device("cpu"), 1)
    assert type(a).__name__ == {"td3": "TD3", "dqn": "DQN"}.get(algo, "SAC2" if extra else "SAC")
    b = build_algorithm(c, dims, torch.device("cpu"), 2)
    # Algorithm 1-3, line 1: every learner of a run starts from the same parameters
    pa, pb = a.policy_params(), b.policy_params()
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    g = torch.Generator().manual_seed(0)
    act = (torch.randint(0, max(n, 1), (8, 1), generator=g).float() if n
           else torch.rand(8, act_dim, generator=g) * 2 - 1)
    from learner.nets import Batch

    batch = Batch(torch.randn(8, obs_dim, generator=g), act, torch.randn(8, generator=g),
                  torch.randn(8, obs_dim, generator=g), torch.zeros(8))
    steps = a.policy_steps
    for t in range(1, 5):
        losses = a.update(batch, 1.0, guided=True)
        a.end_of_step(t)
    assert a.updates == 4 and a.policy_steps > steps
    assert all(torch.isfinite(v) for v in losses.values())
    assert a.distance_to_ref(batch.obs) > 0  # moved away from the common start
    a.set_reference(a.policy_params())
    assert a.distance_to_ref(batch.obs) == 0.0
    b.load_policy(a.policy_params(), reset_optimizer=True)
    pa, pb = a.policy_params(), b.policy_params()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    # the policy module children processes rebuild takes the same parameters
    acting = build_acting(c, dims)
    assert acting.algo == algo
    m = acting.make_policy()
    m.load_state_dict(pa)
    x = e.reset(seed=0)[0]
    assert acting.greedy(m, x).shape == (act_dim,)
    e.close()


@pytest.mark.parametrize("t_initial, period, first", [(250, 250, 1), (2500, 250, 10), (0, 250, 1), (251, 250, 2),
                                                      (150, 50, 3), (250, 5000, 1)])
def test_the_first_period_step_is_the_first_kM_at_or_after_t_initial(t_initial, period, first):
    assert cfg("--t-initial", str(t_initial), "--period", str(period)).first_period == first


@pytest.mark.parametrize("args, t_initial", [
    ([], 250), (["--env", "Walker2d-v5"], 250), (["--env", "Ant-v5"], 2500), (["--env=HalfCheetah-v5"], 2500),
    (["--env", "HalfCheetah-v5", "--method", "eso"], 2500), (["--env", "Ant-v5", "--method", "drl"], 2500),
    (["--env", "InvertedPendulum-v5"], 250),  # any other env: the Hopper/Walker2d value
    (["--method", "single"], 1000), (["--method", "single", "--env", "Ant-v5"], 10000),  # TD3's own start-up
    (["--method", "single", "--env", "Ant-v5", "--t-initial", "7"], 7),  # a flag still wins
    (["--algo", "sac"], 250), (["--algo", "sac", "--method", "single"], 1000),
    (["--algo", "sac", "--env", "Ant-v5"], 250),
    (["--algo", "dqn"], 1000),
])
def test_t_initial_presets_follow_algo_method_and_env(args, t_initial):
    """Section 4.1 (IPE-TD3 per env), Fujimoto et al. 2018 (TD3 alone), Appendix D.1 (SAC)."""
    assert cfg(*args).t_initial == t_initial


def test_the_docs_show_every_preset():
    """docs/configuration.md ("Presets") is PRESETS rendered (proto/config.py presets_table): one source for both."""
    from conftest import ROOT

    from proto.config import presets_table

    assert presets_table() in (ROOT / "docs" / "configuration.md").read_text()
