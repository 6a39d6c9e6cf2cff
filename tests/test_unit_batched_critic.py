"""The twin Q critic as one batched network (learner/nets.py TwinCritic) against the plain two MLPs
(Critic): the same initial parameters from the same seed, the same Q values, and in TD3 (eq. 5-6) and
both SACs (eq. 16-18) the same losses and the same parameters after K updates from the same seeds, to
float tolerance (a batched product sums in another order)."""

from __future__ import annotations

import pytest
import torch

from learner import sac, td3
from learner.nets import Batch, Critic, TwinCritic

OBS, ACT, HIDDEN, B, K = 11, 3, (64, 48), 32, 30


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread, as a learner runs (and several threads on small products only wait on each other)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def batches(n: int, seed: int = 5) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)
    return [Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                  torch.randn(B, generator=g), torch.randn(B, OBS, generator=g),
                  (torch.rand(B, generator=g) < 0.1).float()) for _ in range(n)]


def test_same_seed_same_parameters_same_values():
    torch.manual_seed(3)
    plain = Critic(OBS, ACT, HIDDEN)
    torch.manual_seed(3)
    twin = TwinCritic(OBS, ACT, HIDDEN)
    assert {k: v.shape for k, v in twin.plain_state().items()} == {k: v.shape for k, v in plain.state_dict().items()}
    assert all(torch.equal(twin.plain_state()[k], v) for k, v in plain.state_dict().items())  # bit for bit
    obs, act = torch.randn(9, OBS), torch.randn(9, ACT)
    for a, b in zip(plain(obs, act), twin(obs, act), strict=True):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(plain.first(obs, act), twin.first(obs, act))
    torch.testing.assert_close(twin.first(obs, act), twin(obs, act)[0])
    # half the parameter tensors: one weight and one bias per layer for both nets
    assert len(list(twin.parameters())) == len(list(plain.parameters())) // 2


def _pair(make):
    return make(True), make(False)


def _run(models, data: list[Batch]):
    """K updates of each model on the same batches (guided, beta = 1); each update's losses."""
    out: list[list[dict[str, float]]] = [[], []]
    for m in models:
        m.set_reference({k: v + 0.05 for k, v in m.policy_params().items()})  # a reference pi^b != pi^i
    for batch in data:
        for j, m in enumerate(models):
            out[j].append({k: float(v) for k, v in m.update(batch, 1.0, True).items()})
    return out


def _assert_same_run(batched, plain, data):
    lb, lp = _run((batched, plain), data)
    assert [sorted(x) for x in lb] == [sorted(x) for x in lp]
    for a, b in zip(lb, lp, strict=True):
        for key in a:
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-5), key
    for name in ("policy", "actor"):
        if hasattr(batched, name):
            for k, v in getattr(batched, name).state_dict().items():
                torch.testing.assert_close(v, getattr(plain, name).state_dict()[k], rtol=1e-4, atol=1e-5)
    for attr in ("critic", "critic_t"):
        if hasattr(batched, attr):
            twin, two = getattr(batched, attr), getattr(plain, attr)
            for k, v in two.state_dict().items():
                torch.testing.assert_close(twin.plain_state()[k], v, rtol=1e-4, atol=1e-5)


def test_td3_batched_critic_is_the_plain_one():
    def make(batched: bool) -> td3.TD3:
        p = td3.TD3Params(hidden=HIDDEN, lr=1e-3, gamma=0.99, tau=0.005, policy_delay=2, target_noise=0.2,
                          noise_clip=0.5, distance="sum", batched_critic=batched)
        return td3.TD3(OBS, ACT, p, init_seed=1, noise_seed=2)

    batched, plain = _pair(make)
    assert isinstance(batched.critic, TwinCritic) and isinstance(plain.critic, Critic)
    _assert_same_run(batched, plain, batches(K))


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_sac_batched_critic_is_the_plain_one(variant):
    def make(batched: bool):
        if variant == "v1":
            p = sac.SACParams(hidden=HIDDEN, lr=3e-4, gamma=0.99, tau=5e-3, reward_scale=5.0, distance="sum",
                              batched_critic=batched)
            return sac.SAC(OBS, ACT, p, init_seed=1, noise_seed=2)
        p2 = sac.SAC2Params(hidden=HIDDEN, lr=3e-4, gamma=0.99, tau=5e-3, distance="sum", batched_critic=batched)
        return sac.SAC2(OBS, ACT, p2, init_seed=1, noise_seed=2)

    batched, plain = _pair(make)
    _assert_same_run(batched, plain, batches(K))
