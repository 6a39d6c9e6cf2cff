"""Unit tests of learner/sac.py: the squashed Gaussian's log-prob, eq. (16) value loss, eq. (17) target
and Q loss, eq. (18) IPE policy loss (hand-computed on hand-set networks) and acting; then the later
SAC2's (Haarnoja et al. 2018b) soft Q target, policy loss with and without the IPE term and temperature
loss by hand; then the two classes, SAC and SAC2 alike (identical initialisation and updates, the IPE
term's pull, the target step of eq. (15) / the Polyak Q targets, policy loading, distance report), and
what only SAC2 has (alpha)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from learner.nets import Batch, Critic, TwinCritic, policy_distance
from learner.sac import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    SAC,
    SAC2,
    GaussianPolicy,
    SAC2Params,
    SACParams,
    ValueNet,
    explore_action,
    greedy_action,
    sac2_alpha_loss,
    sac2_policy_loss,
    sac2_q_target,
    sac_policy_loss,
    sac_q_loss,
    sac_q_target,
    sac_value_loss,
    squashed_sample,
)

OBS, ACT = 3, 2
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def tiny_params(**kw) -> SACParams:
    base = dict(hidden=(8,), lr=1e-3, gamma=0.99, tau=0.005, reward_scale=5.0, distance="sum")
    base.update(kw)
    return SACParams(**base)


def random_batch(b: int = 16, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS, generator=g),
        action=torch.rand(b, ACT, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.2).float(),
    )


def t64(x) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64)


def params_of(*modules: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for m in modules for p in m.parameters()]


# --- the squashed Gaussian -----------------------------------------------------------------------

def test_squashed_sample_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(64, 3, generator=g, dtype=torch.float64) * 1.5
    log_std = torch.rand(64, 3, generator=g, dtype=torch.float64) * 4 - 3  # std in [e^-3, e^1]
    eps = torch.randn(64, 3, generator=g, dtype=torch.float64)
    a, log_prob = squashed_sample(mean, log_std, eps)
    assert a.shape == (64, 3) and log_prob.shape == (64,)
    tanh = TanhTransform(cache_size=1)  # the cache hands log_prob the pre-tanh u back exactly
    dist = TransformedDistribution(Normal(mean, log_std.exp()), [tanh])
    u = mean + log_std.exp() * eps
    a_ref = tanh(u)
    torch.testing.assert_close(a, a_ref, rtol=0, atol=1e-15)
    torch.testing.assert_close(log_prob, dist.log_prob(a_ref).sum(-1), rtol=1e-12, atol=1e-10)


def test_squashed_sample_one_dimension_by_hand():
    m, ls, e = 0.3, -0.5, 1.2
    u = m + math.exp(ls) * e
    expected = -0.5 * e * e - ls - HALF_LOG_2PI - math.log(1 - math.tanh(u) ** 2)
    t = lambda x: torch.tensor([[x]], dtype=torch.float64)  # noqa: E731
    a, log_prob = squashed_sample(t(m), t(ls), t(e))
    assert a.item() == pytest.approx(math.tanh(u), abs=1e-15)
    assert log_prob.item() == pytest.approx(expected, abs=1e-12)
    # two dimensions add up
    a2, lp2 = squashed_sample(torch.tensor([[m, 0.0]], dtype=torch.float64),
                              torch.tensor([[ls, 0.0]], dtype=torch.float64),
                              torch.tensor([[e, 0.0]], dtype=torch.float64))
    assert lp2.item() == pytest.approx(expected - HALF_LOG_2PI, abs=1e-12)  # N(0; 0, 1), tanh'(0) = 1
    assert a2[0, 1].item() == 0.0


def test_squashed_sample_stable_where_tanh_saturates():
    # |u| = 15: 1 - tanh(u)^2 is 3.7e-13 in float64 and exactly 0 in float32; the stable form is exact.
    for dtype in (torch.float64, torch.float32):
        mean = torch.tensor([[15.0], [-15.0]], dtype=dtype)
        zeros = torch.zeros_like(mean)
        _, log_prob = squashed_sample(mean, zeros, zeros)
        # log(1 - tanh(u)^2) = -2 log cosh u = -2 (|u| - log 2 + log1p(e^{-2|u|}))
        log_det = -2 * (15.0 - math.log(2) + math.log1p(math.exp(-30.0)))
        expected = -HALF_LOG_2PI - log_det
        assert torch.isfinite(log_prob).all()
        torch.testing.assert_close(log_prob, torch.full((2,), expected, dtype=dtype), rtol=1e-6, atol=1e-5)
        # the original log(1 - a^2 + 1e-6) would cap the correction at log 1e-6 = -13.8 instead of -28.6
        assert expected - (-HALF_LOG_2PI - math.log(1e-6)) > 14.0


def test_squashed_sample_gradient_is_the_reparameterised_one():
    # d log pi / d mean = -d/du log(1 - tanh(u)^2) = 2 tanh(u) (the Gaussian part is constant in mean
    # at fixed eps); d log pi / d log_std = -1 + 2 tanh(u) * std * eps.
    mean = torch.tensor([[0.4, -1.1]], dtype=torch.float64, requires_grad=True)
    log_std = torch.tensor([[-0.3, 0.2]], dtype=torch.float64, requires_grad=True)
    eps = torch.tensor([[0.7, -0.5]], dtype=torch.float64)
    _, log_prob = squashed_sample(mean, log_std, eps)
    g_mean, g_ls = torch.autograd.grad(log_prob.sum(), (mean, log_std))
    u = (mean + log_std.exp() * eps).detach()
    torch.testing.assert_close(g_mean, 2 * torch.tanh(u), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g_ls, -1 + 2 * torch.tanh(u) * log_std.detach().exp() * eps, rtol=1e-12, atol=1e-12)


# --- hand-set networks ---------------------------------------------------------------------------
# obs_dim 2, act_dim 2. The policy is a single linear layer:
#   mu = (0.5 s0 - 0.2, -0.3 s1 + 0.1), log_std = (0.2 s0 - 1.0, 0.1 s1 - 0.5)
# Q1(s, a) = 2 relu(s0 + a0 + a1) + relu(a0 - s1) + 0.1
# Q2(s, a) = 1.5 relu(s1 + a1 + 1) - relu(a0) - 0.2
# V(s) = relu(s0) - 2 relu(s1 - 0.5) + 0.3

def hand_policy() -> GaussianPolicy:
    pol = GaussianPolicy(2, 2, ()).double()
    with torch.no_grad():
        pol.net[0].weight.copy_(t64([[0.5, 0.0], [0.0, -0.3], [0.2, 0.0], [0.0, 0.1]]))
        pol.net[0].bias.copy_(t64([-0.2, 0.1, -1.0, -0.5]))
    return pol


def hand_critic() -> Critic:
    critic = Critic(2, 2, (2,)).double()
    with torch.no_grad():  # input [s0, s1, a0, a1]
        critic.q1[0].weight.copy_(t64([[1.0, 0.0, 1.0, 1.0], [0.0, -1.0, 1.0, 0.0]]))
        critic.q1[0].bias.zero_()
        critic.q1[2].weight.copy_(t64([[2.0, 1.0]]))
        critic.q1[2].bias.fill_(0.1)
        critic.q2[0].weight.copy_(t64([[0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]))
        critic.q2[0].bias.copy_(t64([1.0, 0.0]))
        critic.q2[2].weight.copy_(t64([[1.5, -1.0]]))
        critic.q2[2].bias.fill_(-0.2)
    return critic


def hand_value() -> ValueNet:
    v = ValueNet(2, (2,)).double()
    with torch.no_grad():
        v.net[0].weight.copy_(torch.eye(2))
        v.net[0].bias.copy_(t64([0.0, -0.5]))
        v.net[2].weight.copy_(t64([[1.0, -2.0]]))
        v.net[2].bias.fill_(0.3)
    return v


def relu(x: float) -> float:
    return max(x, 0.0)


def h_mu(s):
    return [0.5 * s[0] - 0.2, -0.3 * s[1] + 0.1], [0.2 * s[0] - 1.0, 0.1 * s[1] - 0.5]


def h_q1(s, a):
    return 2 * relu(s[0] + a[0] + a[1]) + relu(a[0] - s[1]) + 0.1


def h_q2(s, a):
    return 1.5 * relu(s[1] + a[1] + 1) - relu(a[0]) - 0.2


def h_v(s):
    return relu(s[0]) - 2 * relu(s[1] - 0.5) + 0.3


def h_sample(s, e, dmu0=0.0):
    """(a, log pi(a|s)) for one state, straight from the definitions; dmu0 shifts the first mean."""
    mu, ls = h_mu(s)
    a, logp = [], 0.0
    for m, l_, x in zip([mu[0] + dmu0, mu[1]], ls, e, strict=True):
        u = m + math.exp(l_) * x
        a.append(math.tanh(u))
        logp += -0.5 * x * x - l_ - HALF_LOG_2PI - math.log(1 - math.tanh(u) ** 2)
    return a, logp


S = [[0.5, -1.0], [-1.0, 2.0], [1.5, 0.3]]
EPS = [[0.3, -1.2], [-0.7, 0.4], [1.1, 0.0]]


def test_hand_set_networks():
    pol, critic, v = hand_policy(), hand_critic(), hand_value()
    s, a = [0.5, -1.0], [0.2, -0.4]
    mean, log_std = pol(t64([s]))
    torch.testing.assert_close(mean[0], t64(h_mu(s)[0]))
    torch.testing.assert_close(log_std[0], t64(h_mu(s)[1]))
    q1, q2 = critic(t64([s]), t64([a]))
    assert q1.item() == pytest.approx(h_q1(s, a), abs=1e-12)
    assert q2.item() == pytest.approx(h_q2(s, a), abs=1e-12)
    assert v(t64([[1.5, 2.0]])).item() == pytest.approx(1.5 - 3.0 + 0.3, abs=1e-12)
    # the fixture exercises both arms of Q-bar = min(Q1, Q2) on the sampled actions of S, EPS
    arms = set()
    for s_, e_ in zip(S, EPS, strict=True):
        a_, _ = h_sample(s_, e_)
        arms.add(h_q1(s_, a_) < h_q2(s_, a_))
    assert arms == {True, False}


def test_gaussian_policy_outputs_and_log_std_clamp():
    pol = GaussianPolicy(1, 2, ())
    with torch.no_grad():
        pol.net[0].weight.copy_(torch.tensor([[1.0], [-2.0], [0.0], [0.0]]))
        pol.net[0].bias.copy_(torch.tensor([0.5, 0.0, 5.0, -30.0]))
    mean, log_std = pol(torch.tensor([[0.25]]))
    torch.testing.assert_close(mean, torch.tensor([[0.75, -0.5]]))
    torch.testing.assert_close(log_std, torch.tensor([[LOG_STD_MAX, LOG_STD_MIN]]))
    torch.testing.assert_close(pol.mean_action(torch.tensor([[0.25]])),
                               torch.tensor([[math.tanh(0.75), math.tanh(-0.5)]]))


# --- eq. (17) target and loss --------------------------------------------------------------------

def target_batch(terminated: list[float]) -> Batch:
    return Batch(obs=t64(S), action=t64([[0.2, -0.4], [-0.9, 0.6], [0.5, 0.5]]), reward=t64([1.0, -0.5, 0.25]),
                 next_obs=t64([[1.0, 1.0], [-0.5, 0.0], [2.0, 0.7]]), terminated=t64(terminated))


def test_q_target_by_hand_with_reward_scale_and_termination():
    v = hand_value()
    gamma, scale = 0.9, 5.0
    batch = target_batch([0.0, 1.0, 0.0])
    y = sac_q_target(batch, v, gamma, scale)
    # V'(s'): [1 - 1 + 0.3, 0 - 0 + 0.3, 2 - 0.4 + 0.3] = [0.3, 0.3, 1.9]
    expected = [5 * 1.0 + 0.9 * 0.3, 5 * -0.5, 5 * 0.25 + 0.9 * 1.9]
    assert [h_v(s) for s in batch.next_obs.tolist()] == pytest.approx([0.3, 0.3, 1.9], abs=1e-12)
    torch.testing.assert_close(y, t64(expected), rtol=0, atol=1e-12)
    assert not y.requires_grad
    # terminated = 1 everywhere: no bootstrap at all, only the scaled reward
    y = sac_q_target(target_batch([1.0, 1.0, 1.0]), v, gamma, scale)
    assert torch.equal(y, t64([5.0, -2.5, 1.25]))
    # reward_scale 1, no termination
    y = sac_q_target(target_batch([0.0, 0.0, 0.0]), v, gamma, 1.0)
    torch.testing.assert_close(y, t64([1.0 + 0.27, -0.5 + 0.27, 0.25 + 0.9 * 1.9]), rtol=0, atol=1e-12)


def test_q_loss_by_hand():
    critic = hand_critic()
    batch = target_batch([0.0, 0.0, 0.0])
    y = t64([2.0, -1.0, 0.5])
    loss = sac_q_loss(critic, batch, y)
    s, a = batch.obs.tolist(), batch.action.tolist()
    expected = sum(sum(0.5 * (q(s[k], a[k]) - y[k].item()) ** 2 for k in range(3)) / 3 for q in (h_q1, h_q2))
    assert loss.item() == pytest.approx(expected, abs=1e-12)
    loss.backward()
    assert all(p.grad is not None for p in critic.parameters())


# --- eq. (16) ------------------------------------------------------------------------------------

def test_value_loss_by_hand_and_only_psi_gets_gradients():
    pol, critic, v = hand_policy(), hand_critic(), hand_value()
    loss = sac_value_loss(v, pol, critic, t64(S), t64(EPS))
    terms = []
    for s, e in zip(S, EPS, strict=True):
        a, logp = h_sample(s, e)
        terms.append(0.5 * (h_v(s) - (min(h_q1(s, a), h_q2(s, a)) - logp)) ** 2)
    assert loss.item() == pytest.approx(sum(terms) / 3, abs=1e-12)
    loss.backward()
    assert all(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in v.net[2].parameters())
    # the target side Q-bar - log pi is a constant: neither phi nor theta receives a gradient
    assert all(p.grad is None for p in pol.parameters())
    assert all(p.grad is None for p in critic.parameters())


# --- eq. (18) ------------------------------------------------------------------------------------

def h_policy_terms(ref=None, beta=0.0, mode="sum"):
    """Per-state log pi - Q-bar, and the IPE distance 1/2 ||tanh(mu) - ref||^2, by hand."""
    plain, dist = [], []
    for k, (s, e) in enumerate(zip(S, EPS, strict=True)):
        a, logp = h_sample(s, e)
        plain.append(logp - min(h_q1(s, a), h_q2(s, a)))
        if ref is not None:
            mu, _ = h_mu(s)
            d = 0.5 * sum((math.tanh(m) - r) ** 2 for m, r in zip(mu, ref[k], strict=True))
            dist.append(d / 2 if mode == "mean" else d)
    return sum(plain) / 3, (sum(dist) / 3 if ref is not None else None)


def test_policy_loss_best_learner_is_eq_14_by_hand():
    loss, dist = sac_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), None, beta=100.0)
    assert dist is None
    expected, _ = h_policy_terms()
    assert loss.item() == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("mode", ["sum", "mean"])
def test_policy_loss_ipe_term_by_hand(mode):
    ref = [[0.9, -0.9], [0.0, 0.5], [-0.3, 0.2]]
    beta = 3.0
    loss, dist = sac_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), t64(ref), beta, mode)
    plain, d = h_policy_terms(ref, beta, mode)
    assert d is not None and d > 0.1
    assert dist is not None and dist.item() == pytest.approx(d, abs=1e-12)
    assert loss.item() == pytest.approx(plain + beta * d, abs=1e-12)  # beta * 1/2||.||^2 = beta/2 ||.||^2


def test_policy_loss_ipe_term_vanishes_when_reference_is_the_policy():
    pol, critic = hand_policy(), hand_critic()
    obs, eps = t64(S), t64(EPS)
    with torch.no_grad():
        own = pol.mean_action(obs)
    loss_ref, dist = sac_policy_loss(pol, critic, obs, eps, own, beta=50.0)
    g_ref = torch.autograd.grad(loss_ref, list(pol.parameters()))
    loss_plain, _ = sac_policy_loss(pol, critic, obs, eps, None, beta=50.0)
    g_plain = torch.autograd.grad(loss_plain, list(pol.parameters()))
    assert dist is not None and dist.item() == 0.0
    assert loss_ref.item() == loss_plain.item()
    for a, b in zip(g_ref, g_plain, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-15)


def test_policy_loss_ipe_gradient_wrt_pre_tanh_mean():
    # The IPE part of d loss / d mu is beta * (tanh(mu) - ref) * (1 - tanh(mu)^2) / B per entry.
    pol, critic = hand_policy(), hand_critic()
    obs, eps = t64(S), t64(EPS)
    ref = t64([[0.9, -0.9], [0.0, 0.5], [-0.3, 0.2]])
    beta = 2.5
    bias = pol.net[0].bias  # d mu_k / d bias_k = 1 for the first two outputs
    g_full = torch.autograd.grad(sac_policy_loss(pol, critic, obs, eps, ref, beta)[0], bias)[0]
    g_plain = torch.autograd.grad(sac_policy_loss(pol, critic, obs, eps, None, beta)[0], bias)[0]
    with torch.no_grad():
        m = torch.tanh(pol(obs)[0])
    expected = (beta * (m - ref) * (1 - m * m)).sum(0) / 3
    torch.testing.assert_close((g_full - g_plain)[:2], expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close((g_full - g_plain)[2:], torch.zeros(2, dtype=torch.float64), rtol=0, atol=1e-12)


# --- acting --------------------------------------------------------------------------------------

def test_explore_and_greedy_actions_by_hand():
    pol = hand_policy().float()
    s = np.array([0.5, -1.0], dtype=np.float32)
    mu, ls = h_mu(s.tolist())
    torch.manual_seed(0)
    torch_state = torch.random.get_rng_state()
    a = explore_action(pol, s, np.random.default_rng(3))
    e = np.random.default_rng(3).standard_normal(2)
    expected = [math.tanh(m + math.exp(l_) * x) for m, l_, x in zip(mu, ls, e, strict=True)]
    assert a.dtype == np.float32 and a.shape == (2,)
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-6)
    assert torch.equal(torch.random.get_rng_state(), torch_state)  # numpy's stream only
    g = greedy_action(pol, s)
    assert g.dtype == np.float32 and g.shape == (2,)
    np.testing.assert_allclose(g, [math.tanh(m) for m in mu], rtol=0, atol=1e-6)
    # a wide policy still acts inside [-1, 1]
    with torch.no_grad():
        pol.net[0].bias[2:] = LOG_STD_MAX
    rng = np.random.default_rng(0)
    acts = np.stack([explore_action(pol, s, rng) for _ in range(200)])
    assert (np.abs(acts) <= 1.0).all() and acts.std(0).min() > 0.5


# --- SAC2 (Haarnoja et al. 2018b): the pure losses by hand ------------------------------------------

EPS_NEXT = [[-0.4, 0.9], [1.3, -0.2], [0.05, -1.5]]


def h_soft_target(batch: Batch, alpha: float, gamma: float) -> list[float]:
    """r + gamma (1 - d) (min_j Q'_j(s', a') - alpha log pi(a'|s')), a' from EPS_NEXT, by hand."""
    out = []
    for k, s2 in enumerate(batch.next_obs.tolist()):
        a2, logp2 = h_sample(s2, EPS_NEXT[k])
        soft_v = min(h_q1(s2, a2), h_q2(s2, a2)) - alpha * logp2
        out.append(batch.reward[k].item() + gamma * (1 - batch.terminated[k].item()) * soft_v)
    return out


def test_sac2_q_target_by_hand_with_alpha_entropy_and_termination():
    pol, critic_t = hand_policy(), hand_critic()
    gamma, alpha = 0.9, 0.4
    batch = target_batch([0.0, 1.0, 0.0])
    y = sac2_q_target(batch, pol, critic_t, alpha, gamma, t64(EPS_NEXT))
    assert not y.requires_grad
    expected = h_soft_target(batch, alpha, gamma)
    torch.testing.assert_close(y, t64(expected), rtol=0, atol=1e-12)
    assert y[1].item() == -0.5  # terminated: the reward alone, neither Q' nor the entropy term
    # the entropy term is there: alpha = 0 gives the plain clipped double-Q target, which differs
    y0 = sac2_q_target(batch, pol, critic_t, 0.0, gamma, t64(EPS_NEXT))
    torch.testing.assert_close(y0, t64(h_soft_target(batch, 0.0, gamma)), rtol=0, atol=1e-12)
    logp2 = [h_sample(s2, e)[1] for s2, e in zip(batch.next_obs.tolist(), EPS_NEXT, strict=True)]
    for k in (0, 2):  # y - y0 = -gamma alpha log pi(a'|s') where the bootstrap is on
        assert (y - y0)[k].item() == pytest.approx(-gamma * alpha * logp2[k], abs=1e-12)
        assert abs(logp2[k]) > 0.1
    # the fixture's samples exercise both arms of min(Q'_1, Q'_2)
    arms = {h_q1(s2, a2) < h_q2(s2, a2) for s2, a2 in
            ((s2, h_sample(s2, e)[0]) for s2, e in zip(batch.next_obs.tolist(), EPS_NEXT, strict=True))}
    assert arms == {True, False}
    # terminated everywhere: y = r exactly
    y = sac2_q_target(target_batch([1.0, 1.0, 1.0]), pol, critic_t, alpha, gamma, t64(EPS_NEXT))
    assert torch.equal(y, t64([1.0, -0.5, 0.25]))
    # alpha as a 0-d tensor (the class passes exp(log alpha)) gives the same values
    y_t = sac2_q_target(batch, pol, critic_t, t64(alpha), gamma, t64(EPS_NEXT))
    torch.testing.assert_close(y_t, t64(expected), rtol=0, atol=1e-12)


def h_sac2_policy_terms(alpha: float, dmu0: float = 0.0) -> tuple[float, list[float]]:
    """E[alpha log pi(a|s) - min_j Q_j(s, a)] over S with EPS, and the per-state log pi, by hand."""
    vals, logps = [], []
    for s, e in zip(S, EPS, strict=True):
        a, logp = h_sample(s, e, dmu0)
        vals.append(alpha * logp - min(h_q1(s, a), h_q2(s, a)))
        logps.append(logp)
    return sum(vals) / 3, logps


def test_sac2_policy_loss_without_ipe_term_by_hand():
    alpha = 0.3
    loss, dist, log_pi = sac2_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), alpha, None, beta=100.0)
    expected, logps = h_sac2_policy_terms(alpha)
    assert dist is None
    assert loss.item() == pytest.approx(expected, abs=1e-12)
    torch.testing.assert_close(log_pi, t64(logps), rtol=0, atol=1e-12)
    # alpha = 1 is the paper's SAC policy loss, eq. (14)
    loss1, _, _ = sac2_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), 1.0, None, beta=0.0)
    loss_sac, _ = sac_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), None, beta=0.0)
    assert loss1.item() == pytest.approx(loss_sac.item(), abs=1e-12)


@pytest.mark.parametrize("mode", ["sum", "mean"])
def test_sac2_policy_loss_ipe_term_by_hand(mode):
    ref = [[0.9, -0.9], [0.0, 0.5], [-0.3, 0.2]]
    alpha, beta = 0.3, 3.0
    loss, dist, _ = sac2_policy_loss(hand_policy(), hand_critic(), t64(S), t64(EPS), alpha, t64(ref), beta, mode)
    plain, _ = h_sac2_policy_terms(alpha)
    _, d = h_policy_terms(ref, beta, mode)  # 1/2 ||tanh(mu(s)) - ref||^2 averaged over S, by hand
    assert d is not None and d > 0.1
    assert dist is not None and dist.item() == pytest.approx(d, abs=1e-12)
    assert loss.item() == pytest.approx(plain + beta * d, abs=1e-12)  # beta * 1/2||.||^2 = beta/2 ||.||^2


def test_sac2_policy_loss_gradient_reaches_phi_through_the_sample():
    # d/d mu of alpha log pi - Q-bar at fixed eps: alpha * 2 tanh(u) - dQ-bar/da * (1 - tanh(u)^2).
    # Checked on the first state's mean bias against a finite difference of the hand formula.
    alpha = 0.3
    pol = hand_policy()
    loss, _, _ = sac2_policy_loss(pol, hand_critic(), t64(S), t64(EPS), alpha, None, beta=0.0)
    g = torch.autograd.grad(loss, pol.net[0].bias)[0]
    h = 1e-6
    fd = (h_sac2_policy_terms(alpha, h)[0] - h_sac2_policy_terms(alpha, -h)[0]) / (2 * h)
    assert g[0].item() == pytest.approx(fd, abs=1e-6)


def test_sac2_alpha_loss_value_and_gradient_sign():
    target = -2.0
    # entropy below the target: -E[log pi] = -3 < -2, so alpha must rise (gradient in log alpha < 0)
    log_alpha = torch.tensor(math.log(0.5), dtype=torch.float64, requires_grad=True)
    low_entropy = t64([2.0, 4.0, 3.0]).requires_grad_(True)  # E[log pi] = 3
    loss = sac2_alpha_loss(log_alpha, low_entropy, target)
    assert loss.item() == pytest.approx(-math.log(0.5) * (3.0 - 2.0), abs=1e-12)
    (g,) = torch.autograd.grad(loss, log_alpha, retain_graph=True)
    assert g.item() == pytest.approx(-(3.0 - 2.0), abs=1e-12)  # -(E[log pi] + H-bar)
    assert g.item() < 0
    # log pi is a constant of this loss: no gradient reaches the policy
    assert torch.autograd.grad(loss, low_entropy, allow_unused=True)[0] is None
    # entropy above the target: -E[log pi] = 0.5 > -2, so alpha must fall
    high_entropy = t64([-1.0, 0.0, -0.5])  # E[log pi] = -0.5
    loss = sac2_alpha_loss(log_alpha, high_entropy, target)
    assert loss.item() == pytest.approx(-math.log(0.5) * (-0.5 - 2.0), abs=1e-12)
    (g,) = torch.autograd.grad(loss, log_alpha)
    assert g.item() == pytest.approx(-(-0.5 - 2.0), abs=1e-12)
    assert g.item() > 0
    # at the target the gradient vanishes
    (g,) = torch.autograd.grad(sac2_alpha_loss(log_alpha, t64([2.0, 2.0]), target), log_alpha)
    assert g.item() == 0.0


# --- the two classes: each test runs for SAC and for SAC2 -----------------------------------------
# Both share _PolicySide (the distance report, phi in and out) and the shape of update: losses from
# the start-of-update parameters, one Adam step each, then a Polyak step of the target. What differs is
# one row of KINDS: which networks there are, which loss trains which parameters, the pure losses.

def tiny_params2(**kw) -> SAC2Params:
    base = dict(hidden=(8,), lr=1e-3, gamma=0.99, tau=0.005, init_alpha=1.0, target_entropy=None, distance="sum")
    base.update(kw)
    return SAC2Params(**base)


def sac_losses(agent: SAC, batch: Batch, g: torch.Generator, beta: float, guided: bool) -> dict[str, torch.Tensor]:
    """(16), (17), (18) by the pure functions, on the eps update draws from its noise generator `g`."""
    p, obs = agent.p, batch.obs
    eps = torch.randn((obs.shape[0], ACT), generator=g)
    y = sac_q_target(batch, agent.value_t, p.gamma, p.reward_scale)
    ref = agent.ref.mean_action(obs).detach() if guided else None
    return {"loss/value": sac_value_loss(agent.value, agent.policy, agent.critic, obs, eps),
            "loss/q": sac_q_loss(agent.critic, batch, y),
            "loss/policy": sac_policy_loss(agent.policy, agent.critic, obs, eps, ref, beta, p.distance)[0]}


def sac2_losses(agent: SAC2, batch: Batch, g: torch.Generator, beta: float, guided: bool) -> dict[str, torch.Tensor]:
    """The Q, policy and temperature losses by the pure functions, on eps' then eps as update draws them
    from `g`; and log pi(a|s) of the sample."""
    p, obs = agent.p, batch.obs
    eps_next, eps = torch.randn((obs.shape[0], ACT), generator=g), torch.randn((obs.shape[0], ACT), generator=g)
    alpha = agent.log_alpha.detach().exp()
    y = sac2_q_target(batch, agent.policy, agent.critic_t, alpha, p.gamma, eps_next)
    ref = agent.ref.mean_action(obs).detach() if guided else None
    lp, _, log_pi = sac2_policy_loss(agent.policy, agent.critic, obs, eps, alpha, ref, beta, p.distance)
    return {"loss/q": sac_q_loss(agent.critic, batch, y), "loss/policy": lp,
            "loss/alpha": sac2_alpha_loss(agent.log_alpha, log_pi, agent.target_entropy), "log_pi": log_pi}


@dataclass(frozen=True)
class Kind:
    """One of the two classes, as the tests of both see it."""

    cls: type[SAC] | type[SAC2]
    params: Callable[..., SACParams | SAC2Params]
    trained: tuple[str, ...]  # the networks update changes, policy first (the reference pi^b aside)
    online: str  # the network whose Polyak average is `target`
    target: str
    others: tuple[str, ...]  # the optimisers besides the policy's
    scalars: tuple[str, ...]  # trained tensors outside the networks
    out: frozenset[str]  # update's keys, guided
    losses: Callable[..., dict[str, torch.Tensor]]  # the pure losses as update computes them
    groups: Callable[[Any], dict[str, list[torch.Tensor]]]  # update's loss key -> the parameters it trains

    def make(self, init_seed: int, noise_seed: int, init_alpha: float = 1.0, **kw: Any) -> SAC | SAC2:
        """init_alpha: SAC2's starting temperature (SAC's is fixed, folded into reward_scale: unused)."""
        if self.cls is SAC2:
            kw["init_alpha"] = init_alpha
        return self.cls(OBS, ACT, self.params(**kw), init_seed=init_seed, noise_seed=noise_seed)

    def nets(self, agent: SAC | SAC2) -> list[torch.nn.Module]:
        return [getattr(agent, name) for name in (*self.trained, "ref")]


def plist(m: torch.nn.Module) -> list[torch.Tensor]:
    return list(m.parameters())


KINDS = {
    "SAC": Kind(SAC, tiny_params, trained=("policy", "value", "value_t", "critic"), online="value", target="value_t",
                others=("value_opt", "critic_opt"), scalars=(),
                out=frozenset({"loss/value", "loss/q", "loss/policy", "q", "ipe/distance"}), losses=sac_losses,
                groups=lambda ag: {"loss/value": plist(ag.value), "loss/q": plist(ag.critic),
                                   "loss/policy": plist(ag.policy)}),
    "SAC2": Kind(SAC2, tiny_params2, trained=("policy", "critic", "critic_t"), online="critic", target="critic_t",
                 others=("critic_opt", "alpha_opt"), scalars=("log_alpha",),
                 out=frozenset({"loss/q", "loss/policy", "loss/alpha", "alpha", "ipe/distance"}), losses=sac2_losses,
                 groups=lambda ag: {"loss/q": plist(ag.critic), "loss/policy": plist(ag.policy),
                                    "loss/alpha": [ag.log_alpha]}),
}


@pytest.fixture(params=list(KINDS.values()), ids=list(KINDS))
def kind(request: pytest.FixtureRequest) -> Kind:
    return request.param


def test_same_init_seed_gives_identical_networks_and_equal_targets(kind):
    torch.manual_seed(123)
    a = kind.make(init_seed=7, noise_seed=1)
    torch.rand(100)  # disturb the global RNG in between
    b = kind.make(init_seed=7, noise_seed=2)
    for ma, mb in zip(kind.nets(a), kind.nets(b), strict=True):
        for pa, pb in zip(ma.parameters(), mb.parameters(), strict=True):
            assert torch.equal(pa, pb)
    # the target (SAC's V_psi', SAC2's Q nets') and the reference pi^b start equal to their networks
    target = getattr(a, kind.target)
    for po, pt in zip(getattr(a, kind.online).parameters(), target.parameters(), strict=True):
        assert torch.equal(po, pt)
    for k, v in a.policy_params().items():
        assert torch.equal(v, a.ref.state_dict()[k])
    assert not any(p.requires_grad for p in [*target.parameters(), *a.ref.parameters()])
    c = kind.make(init_seed=8, noise_seed=1)
    assert not torch.equal(c.policy_params()["net.0.weight"], a.policy_params()["net.0.weight"])
    # building one leaves the global generator where it was
    torch.manual_seed(5)
    x = torch.rand(3)
    torch.manual_seed(5)
    kind.make(init_seed=9, noise_seed=9)
    assert torch.equal(torch.rand(3), x)


def test_update_returns_detached_scalars_and_counts(kind):
    agent = kind.make(init_seed=0, noise_seed=0, init_alpha=0.5)
    out = agent.update(random_batch(8), 1.0, True)
    assert set(out) == kind.out  # guided: the IPE distance too
    assert all(v.dim() == 0 and not v.requires_grad and torch.isfinite(v) for v in out.values())
    agent.update(random_batch(8, seed=1), 1.0, False)
    assert agent.updates == 2 and agent.policy_steps == 2
    agent.end_of_step(5)  # a no-op
    assert agent.updates == 2 and agent.policy_steps == 2


def test_same_seeds_identical_after_updates_bit_for_bit(kind):
    batches = [random_batch(32, seed=s) for s in range(5)]
    a = kind.make(init_seed=3, noise_seed=11)
    b = kind.make(init_seed=3, noise_seed=11)
    c = kind.make(init_seed=3, noise_seed=12)
    ref = {k: v + 0.3 for k, v in a.policy_params().items()}
    for ag in (a, b, c):
        ag.set_reference(ref)
    for k, batch in enumerate(batches):
        oa, ob = a.update(batch, 2.0, k % 2 == 0), b.update(batch, 2.0, k % 2 == 0)
        c.update(batch, 2.0, k % 2 == 0)
        for key in oa:
            assert torch.equal(oa[key], ob[key])
    for ma, mb in zip(kind.nets(a), kind.nets(b), strict=True):
        for pa, pb in zip(ma.parameters(), mb.parameters(), strict=True):
            assert torch.equal(pa, pb)
    assert all(torch.equal(getattr(a, name), getattr(b, name)) for name in kind.scalars)
    # the noise seed drives the samples a ~ pi: another noise seed gives another policy
    assert not torch.equal(a.policy.net[0].weight, c.policy.net[0].weight)
    # and the updates did change the networks (and SAC2's log alpha)
    fresh = kind.make(init_seed=3, noise_seed=11)
    for m, f in zip(kind.nets(a)[:-1], kind.nets(fresh)[:-1], strict=True):
        assert not torch.equal(next(m.parameters()), next(f.parameters()))
    assert not any(torch.equal(getattr(a, name), getattr(fresh, name)) for name in kind.scalars)


def test_update_losses_and_gradients_are_each_losses_own(kind):
    """update's losses are the pure functions' on the noise seed's eps, and each parameter holds its own
    loss's gradient only: SAC's psi that of (16), theta of (17), phi of (18); SAC2's theta the Q loss's,
    phi the policy loss's, log alpha the temperature loss's. In particular the policy loss's gradient,
    which does reach theta through Q-bar, is not added to theta's."""
    batch, beta, seed = random_batch(16), 4.0, 21
    agent = kind.make(init_seed=2, noise_seed=seed, init_alpha=0.7)
    plain = kind.make(init_seed=2, noise_seed=seed, init_alpha=0.7)
    ref = {k: v - 0.2 for k, v in agent.policy_params().items()}
    agent.set_reference(ref)
    plain.set_reference(ref)
    out = agent.update(batch, beta, True)
    losses = kind.losses(plain, batch, torch.Generator().manual_seed(seed), beta, True)
    got, want = kind.groups(agent), kind.groups(plain)
    for key, params in want.items():
        assert out[key].item() == pytest.approx(losses[key].item(), rel=1e-6)
        expected = torch.autograd.grad(losses[key], params, retain_graph=True)
        for p, g in zip(got[key], expected, strict=True):
            assert p.grad is not None
            torch.testing.assert_close(p.grad, g, rtol=1e-6, atol=1e-7)
    if kind.cls is SAC2:  # the temperature's gradient, -(E[log pi] + H-bar) (2018b eq. (18))
        expected_alpha = -(losses["log_pi"].mean().item() + agent.target_entropy)
        assert agent.log_alpha.grad.item() == pytest.approx(expected_alpha, rel=1e-6)
    # the policy loss does depend on theta, so the check above is not vacuous
    g_theta = torch.autograd.grad(losses["loss/policy"], plist(plain.critic), allow_unused=True)
    assert any(g is not None and torch.count_nonzero(g) > 0 for g in g_theta)
    assert all(p.grad is None for p in [*getattr(agent, kind.target).parameters(), *agent.ref.parameters()])


@pytest.mark.parametrize("guided", [False, True])
def test_update_matches_the_plain_step(kind, guided):
    """The update is its losses ((16), (17), (18) for SAC; Q, policy, temperature for SAC2) from the
    start-of-update parameters, one Adam step each, then the target step (eq. (15); SAC2: the Q
    targets'), written the plain way (the pure loss functions, single-tensor Adam, a loop)."""
    batches = [random_batch(32, seed=s) for s in range(6)]
    fast = kind.make(init_seed=3, noise_seed=5, init_alpha=0.3, tau=0.05)
    plain = kind.make(init_seed=3, noise_seed=5, init_alpha=0.3, tau=0.05)
    for agent in (fast, plain):
        agent.set_reference({k: v + 0.1 for k, v in agent.policy_params().items()})
    for b in batches:
        fast.update(b, 2.0, guided)
    p, groups = plain.p, kind.groups(plain)
    opts = [torch.optim.Adam(ps, lr=p.lr, foreach=False) for ps in groups.values()]
    g = torch.Generator().manual_seed(5)
    for b in batches:
        losses = kind.losses(plain, b, g, 2.0, guided)
        grads = [torch.autograd.grad(losses[key], ps, retain_graph=True) for key, ps in groups.items()]
        for ps, gs, opt in zip(groups.values(), grads, opts, strict=True):
            for prm, gr in zip(ps, gs, strict=True):
                prm.grad = gr
            opt.step()
        with torch.no_grad():
            online, target = getattr(plain, kind.online), getattr(plain, kind.target)
            for o, t in zip(online.parameters(), target.parameters(), strict=True):
                t.mul_(1 - p.tau).add_(p.tau * o)
    for name in kind.trained:
        for a, b_ in zip(getattr(fast, name).parameters(), getattr(plain, name).parameters(), strict=True):
            torch.testing.assert_close(a, b_, rtol=1e-5, atol=1e-6, msg=name)
    for name in kind.scalars:
        torch.testing.assert_close(getattr(fast, name), getattr(plain, name), rtol=1e-6, atol=1e-7)


def far_reference(agent: SAC | SAC2) -> dict[str, torch.Tensor]:
    """pi^b with the mean outputs' bias moved by +-2: mean actions near +-tanh(2) = +-0.96."""
    ref = agent.policy_params()
    last = max(k for k in ref if k.endswith(".bias"))
    ref[last][:ACT] += torch.tensor([2.0, -2.0])
    return ref


def test_guided_update_pulls_the_mean_action_toward_the_reference(kind):
    batches = [random_batch(32, seed=s) for s in range(20)]
    obs = torch.cat([b.obs for b in batches])
    runs = {}
    for guided in (False, True):
        ag = kind.make(init_seed=0, noise_seed=0)
        ag.set_reference(far_reference(ag))
        d0 = ag.distance_to_ref(obs)
        for b in batches:
            ag.update(b, 50.0, guided)
        runs[guided] = ag.distance_to_ref(obs)
    assert d0 > 0.5
    assert runs[True] < d0
    assert runs[True] < runs[False] - 0.02


def test_guided_with_zero_beta_equals_unguided(kind):
    batch = random_batch(16)
    agents = []
    for beta, guided in ((0.0, True), (1e3, False), (1e3, True)):
        ag = kind.make(init_seed=0, noise_seed=4)
        ag.set_reference(far_reference(ag))
        ag.update(batch, beta, guided)
        agents.append(ag.policy_params())
    assert all(torch.equal(v, agents[1][k]) for k, v in agents[0].items())
    assert any(not torch.equal(v, agents[0][k]) for k, v in agents[2].items())  # while beta > 0 does pull


def test_target_moves_by_tau(kind):
    tau = 0.1
    agent = kind.make(init_seed=0, noise_seed=0, tau=tau)
    online, target = getattr(agent, kind.online), getattr(agent, kind.target)
    agent.update(random_batch(8), 1.0, False)  # the target and its network now differ
    target0, online0 = params_of(target), params_of(online)
    assert any(not torch.equal(t, v) for t, v in zip(target0, online0, strict=True))
    agent.update(random_batch(8, seed=1), 1.0, False)
    online1 = params_of(online)
    assert any(not torch.equal(a, b) for a, b in zip(online0, online1, strict=True))
    for t1, t0, v1 in zip(target.parameters(), target0, online1, strict=True):
        # psi' <- (1 - tau) psi' + tau psi, with psi after this update's step (eq. (15)); SAC2's Q targets
        # alike: bit for bit the lerp t' + tau (v - t'), and (1 - tau) t' + tau v to rounding
        assert torch.equal(t1, torch.lerp(t0, v1, tau))
        torch.testing.assert_close(t1, (1 - tau) * t0 + tau * v1, rtol=1e-6, atol=1e-8)
    # the modules are the ones moved (not only the cached lists), and only they: no policy target
    assert all(a is b for a, b in zip(agent._target, target.parameters(), strict=True))
    assert all(a is b for a, b in zip(agent._online, online.parameters(), strict=True))


def test_load_policy_replaces_phi_and_resets_its_optimiser_only(kind):
    agent = kind.make(init_seed=0, noise_seed=0)
    for s in range(3):
        agent.update(random_batch(8, seed=s), 1.0, False)
    new = kind.make(init_seed=9, noise_seed=0).policy_params()

    def rest() -> list[torch.Tensor]:  # SAC: V, V', Q; SAC2: Q, Q', log alpha
        nets = [getattr(agent, name) for name in kind.trained if name != "policy"]
        return params_of(*nets) + [getattr(agent, name).detach().clone() for name in kind.scalars]

    rest_before, others = rest(), [getattr(agent, name) for name in kind.others]
    steps = agent.policy_steps
    assert len(agent.policy_opt.state) == len(list(agent.policy.parameters()))
    agent.load_policy(new)
    got = agent.policy_params()
    assert got.keys() == new.keys()
    assert all(torch.equal(got[k], new[k]) for k in new)  # bit-equal
    assert len(agent.policy_opt.state) == 0  # a fresh Adam
    assert agent.policy_steps == steps + 1
    for a, b in zip(rest_before, rest(), strict=True):
        assert torch.equal(a, b)
    # the other optimisers are the same, their moments 3 steps old
    assert all(getattr(agent, name) is o for name, o in zip(kind.others, others, strict=True))
    for o in others:
        assert [int(o.state[p]["step"]) for p in o.param_groups[0]["params"]] == [3] * len(o.param_groups[0]["params"])
    # the fresh optimiser drives the policy's own parameters
    agent.update(random_batch(8, seed=5), 1.0, False)
    assert any(not torch.equal(agent.policy_params()[k], new[k]) for k in new)
    assert [int(agent.policy_opt.state[p]["step"]) for p in agent.policy.parameters()] == [1] * len(new)
    # reset_optimizer=False keeps the moments
    agent.load_policy(new, reset_optimizer=False)
    assert [int(agent.policy_opt.state[p]["step"]) for p in agent.policy.parameters()] == [1] * len(new)
    assert all(torch.equal(agent.policy_params()[k], new[k]) for k in new)


def test_distance_to_ref_report(kind):
    agent = kind.make(init_seed=0, noise_seed=0)
    obs = torch.randn(9, OBS, generator=torch.Generator().manual_seed(1))
    assert agent.distance_to_ref(obs) == 0.0  # pi^b starts at the common initialisation
    other = kind.make(init_seed=1, noise_seed=0)
    agent.set_reference(other.policy_params())
    with torch.no_grad():
        expected = policy_distance(torch.tanh(agent.policy(obs)[0]), torch.tanh(other.policy(obs)[0])).mean()
    assert expected.item() > 0
    assert agent.distance_to_ref(obs) == pytest.approx(expected.item(), rel=1e-6)
    for s in range(3):
        agent.update(random_batch(8, seed=s), 1.0, True)
    assert agent.distance_to_ref(obs) > 0
    agent.set_reference(agent.policy_params())
    assert agent.distance_to_ref(obs) == 0.0
    # "mean" divides by act_dim
    m = kind.make(init_seed=0, noise_seed=0, distance="mean")
    s_ = kind.make(init_seed=0, noise_seed=0, distance="sum")
    for ag in (m, s_):
        ag.set_reference(other.policy_params())
    assert m.distance_to_ref(obs) == pytest.approx(s_.distance_to_ref(obs) / ACT, rel=1e-6)


def test_policy_params_is_a_detached_copy(kind):
    agent = kind.make(init_seed=0, noise_seed=0)
    snap = agent.policy_params()
    assert all(not v.requires_grad for v in snap.values())
    with torch.no_grad():
        agent.policy.net[0].weight.add_(1.0)
    assert not torch.equal(snap["net.0.weight"], agent.policy.state_dict()["net.0.weight"])


# --- what only the SAC2 class has ----------------------------------------------------------------

def test_sac2_defaults_and_initial_state():
    # the fields without a flag keep 2018b's values: alpha starts at 1, the target entropy is -act_dim
    p = SAC2Params(hidden=(256, 256), lr=3e-4, gamma=0.99, tau=5e-3, distance="sum")
    assert (p.init_alpha, p.target_entropy) == (1.0, None)
    agent = SAC2(OBS, ACT, tiny_params2(init_alpha=0.2), init_seed=0, noise_seed=0)
    assert agent.target_entropy == -ACT  # None: -act_dim
    assert SAC2(OBS, ACT, tiny_params2(target_entropy=-0.5), init_seed=0, noise_seed=0).target_entropy == -0.5
    assert agent.log_alpha.requires_grad and agent.log_alpha.dim() == 0
    assert agent.log_alpha.item() == pytest.approx(math.log(0.2))
    assert agent.alpha.item() == pytest.approx(0.2) and not agent.alpha.requires_grad
    assert agent.alpha_opt.param_groups[0]["params"] == [agent.log_alpha]
    assert all(o.defaults["fused"] for o in (agent.policy_opt, agent.critic_opt, agent.alpha_opt))
    # the same policy class as SAC's: acting, evaluation and the env process work unchanged
    assert type(agent.policy) is GaussianPolicy and type(agent.ref) is GaussianPolicy
    assert type(agent.critic) is TwinCritic and type(agent.critic_t) is TwinCritic
    assert not hasattr(agent, "value")  # no V net in the later SAC
    a = explore_action(agent.policy, np.zeros(OBS, np.float32), np.random.default_rng(0))
    assert a.shape == (ACT,) and greedy_action(agent.policy, np.zeros(OBS, np.float32)).shape == (ACT,)



def test_sac2_draws_the_paper_sacs_policy_from_the_same_seed():
    # the same seed gives the paper's SAC the same policy (both draw it first; the V net comes between
    # the policy and SAC's Q nets, so those differ)
    a = SAC2(OBS, ACT, tiny_params2(), init_seed=7, noise_seed=1)
    sac = SAC(OBS, ACT, tiny_params(), init_seed=7, noise_seed=1)
    for k, v in a.policy_params().items():
        assert torch.equal(v, sac.policy_params()[k])


def test_sac2_update_reports_the_alpha_its_losses_used():
    agent = SAC2(OBS, ACT, tiny_params2(init_alpha=0.5), init_seed=0, noise_seed=0)
    out = agent.update(random_batch(8), 1.0, True)
    assert out["alpha"].item() == pytest.approx(0.5)  # the alpha this update's losses used
    assert agent.alpha.item() != pytest.approx(0.5, abs=1e-5)  # and the temperature has moved since


def test_sac2_alpha_rises_below_and_falls_above_the_target_entropy():
    # A fresh tiny policy has log std near 0, entropy near that of N(0, 1) squashed: about 1 nat a
    # dimension at most. A target of +10 is above it, one of -100 below it.
    batch = random_batch(32)
    rises = SAC2(OBS, ACT, tiny_params2(target_entropy=10.0), init_seed=0, noise_seed=0)
    falls = SAC2(OBS, ACT, tiny_params2(target_entropy=-100.0), init_seed=0, noise_seed=0)
    for agent in (rises, falls):
        for _ in range(3):
            agent.update(batch, 1.0, False)
    assert rises.alpha.item() > 1.0 > falls.alpha.item()
    # Adam's first steps move log alpha by about lr each
    assert rises.log_alpha.item() == pytest.approx(3 * 1e-3, rel=0.05)
    assert falls.log_alpha.item() == pytest.approx(-3 * 1e-3, rel=0.05)

