"""Unit tests of learner/td3.py: eq. (4) distance, eq. (5) target, eq. (6) IPE policy loss and the
TD3 class (guided update, reference policy, identical initialisation)."""

from __future__ import annotations

import math

import pytest
import torch

from learner.nets import Batch, Critic, policy_distance
from learner.td3 import TD3, Actor, TD3Params, ipe_policy_loss, td3_target

OBS, ACT = 3, 2


def tiny_params(**kw) -> TD3Params:
    base = dict(hidden=(8,), lr=1e-3, gamma=0.99, tau=0.005, policy_delay=1, target_noise=0.2,
                noise_clip=0.5, distance="sum")
    base.update(kw)
    return TD3Params(**base)


def random_batch(b: int = 16, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS, generator=g),
        action=torch.rand(b, ACT, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.2).float(),
    )


def grads(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


# --- eq. (4) -------------------------------------------------------------------------------------

def test_policy_distance_hand_computed():
    a = torch.tensor([[0.1, -0.2, 0.3], [0.5, 0.5, -1.0]], dtype=torch.float64)
    b = torch.tensor([[0.0, 0.0, 0.0], [0.5, -0.5, 1.0]], dtype=torch.float64)
    # row 0: 0.5 * (0.01 + 0.04 + 0.09) = 0.07; row 1: 0.5 * (0 + 1 + 4) = 2.5
    d_sum = policy_distance(a, b, "sum")
    assert d_sum.shape == (2,)
    torch.testing.assert_close(d_sum, torch.tensor([0.07, 2.5], dtype=torch.float64), rtol=1e-12, atol=1e-12)
    d_mean = policy_distance(a, b, "mean")
    torch.testing.assert_close(d_mean, torch.tensor([0.07 / 3, 2.5 / 3], dtype=torch.float64),
                               rtol=1e-12, atol=1e-12)
    # default mode is "sum", the distance is symmetric and zero on equal policies
    torch.testing.assert_close(policy_distance(a, b), d_sum)
    torch.testing.assert_close(policy_distance(b, a), d_sum)
    assert torch.equal(policy_distance(a, a), torch.zeros(2, dtype=torch.float64))


# --- eq. (5) -------------------------------------------------------------------------------------

def hand_set_targets() -> tuple[Actor, Critic]:
    """pi'(s) = tanh(relu(s0)); Q1'(s, a) = 2 (a + 1); Q2'(s, a) = relu(s1) + (a + 1) + 0.5."""
    actor = Actor(2, 1, (4,))
    critic = Critic(2, 1, (4,))
    with torch.no_grad():
        for p in list(actor.parameters()) + list(critic.parameters()):
            p.zero_()
        actor.net[0].weight[0, 0] = 1.0
        actor.net[2].weight[0, 0] = 1.0
        # input of the critics: [s0, s1, a]
        critic.q1[0].weight[0, 2] = 1.0
        critic.q1[0].bias[0] = 1.0
        critic.q1[2].weight[0, 0] = 2.0
        critic.q2[0].weight[0, 1] = 1.0
        critic.q2[0].weight[1, 2] = 1.0
        critic.q2[0].bias[1] = 1.0
        critic.q2[2].weight[0, 0] = 1.0
        critic.q2[2].weight[0, 1] = 1.0
        critic.q2[2].bias[0] = 0.5
    return actor.requires_grad_(False), critic.requires_grad_(False)


def target_batch(terminated: list[float]) -> Batch:
    next_obs = torch.tensor([[0.5, 0.0], [0.5, 3.0], [-1.0, 1.0]])
    return Batch(obs=torch.zeros(3, 2), action=torch.zeros(3, 1), reward=torch.tensor([1.0, -0.5, 0.25]),
                 next_obs=next_obs, terminated=torch.tensor(terminated))


def test_hand_set_target_networks():
    actor, critic = hand_set_targets()
    s = torch.tensor([[0.5, 3.0]])
    a = torch.tensor([[0.2]])
    assert actor(s).item() == pytest.approx(math.tanh(0.5), abs=1e-6)
    q1, q2 = critic(s, a)
    assert q1.item() == pytest.approx(2 * 1.2, abs=1e-6)
    assert q2.item() == pytest.approx(3.0 + 1.2 + 0.5, abs=1e-6)


def test_td3_target_bootstrap_min_of_two_critics():
    actor, critic = hand_set_targets()
    gamma = 0.9
    t5 = math.tanh(0.5)
    # row 0: Q1' = 2(t5+1) = 2.924, Q2' = 0 + t5 + 1.5 = 1.962 -> min is Q2'
    # row 1: Q1' = 2.924, Q2' = 3 + t5 + 1.5 = 4.962 -> min is Q1'
    # row 2: pi'(s') = tanh(0) = 0: Q1' = 2, Q2' = 1 + 0 + 1.5 = 2.5 -> min is Q1'
    mins = [t5 + 1.5, 2 * (t5 + 1), 2.0]
    y = td3_target(target_batch([0.0, 0.0, 0.0]), actor, critic, gamma, target_noise=0.0, noise_clip=0.5)
    expected = torch.tensor([1.0 + gamma * mins[0], -0.5 + gamma * mins[1], 0.25 + gamma * mins[2]])
    torch.testing.assert_close(y, expected, rtol=0, atol=1e-6)
    assert not y.requires_grad


def test_td3_target_termination_stops_bootstrap():
    actor, critic = hand_set_targets()
    y = td3_target(target_batch([1.0, 1.0, 1.0]), actor, critic, 0.9, target_noise=0.0, noise_clip=0.5)
    assert torch.equal(y, torch.tensor([1.0, -0.5, 0.25]))
    # mixed: only the terminated row is cut
    y = td3_target(target_batch([0.0, 1.0, 0.0]), actor, critic, 0.9, target_noise=0.0, noise_clip=0.5)
    assert y[1].item() == -0.5
    assert y[0].item() == pytest.approx(1.0 + 0.9 * (math.tanh(0.5) + 1.5), abs=1e-6)
    assert y[2].item() == pytest.approx(0.25 + 0.9 * 2.0, abs=1e-6)


def test_td3_target_truncation_is_not_termination():
    # The batch carries termination only: a truncated (time-limit) transition is stored with
    # terminated = 0 and must bootstrap like any other.
    assert "terminated" in Batch._fields
    assert "truncated" not in Batch._fields and "done" not in Batch._fields
    actor, critic = hand_set_targets()
    y = td3_target(target_batch([0.0, 0.0, 0.0]), actor, critic, 0.99, target_noise=0.0, noise_clip=0.5)
    assert (y != torch.tensor([1.0, -0.5, 0.25])).all()


def test_td3_target_noise_clipped_and_action_clamped():
    actor, critic = hand_set_targets()
    batch = target_batch([0.0, 0.0, 0.0])._replace(next_obs=torch.tensor([[3.0, 0.0], [0.5, 3.0], [-1.0, 1.0]]))
    sigma, c, gamma = 10.0, 0.5, 0.9
    y = td3_target(batch, actor, critic, gamma, sigma, c, generator=torch.Generator().manual_seed(3))
    noise = (torch.randn((3, 1), generator=torch.Generator().manual_seed(3)) * sigma).clamp(-c, c)
    a = (torch.tanh(torch.relu(batch.next_obs[:, :1])) + noise).clamp(-1.0, 1.0)
    assert (a.abs() <= 1.0).all() and (noise.abs() <= c).all()
    q1 = 2 * (a[:, 0] + 1)
    q2 = torch.relu(batch.next_obs[:, 1]) + a[:, 0] + 1.5
    torch.testing.assert_close(y, batch.reward + gamma * torch.min(q1, q2), rtol=0, atol=1e-6)


# --- eq. (6) -------------------------------------------------------------------------------------

def make_nets(seed: int = 0) -> tuple[Actor, Critic, torch.Tensor]:
    torch.manual_seed(seed)
    return Actor(OBS, ACT, (8,)), Critic(OBS, ACT, (8,)), torch.randn(5, OBS)


def test_ipe_loss_without_reference_is_minus_q1():
    actor, critic, obs = make_nets()
    loss, dist = ipe_policy_loss(actor, critic, obs, None, beta=100.0)
    assert dist is None
    loss.backward()
    g_ipe = grads(actor)
    q2_grads = [p.grad for p in critic.q2.parameters()]
    actor.zero_grad(set_to_none=True)
    critic.zero_grad(set_to_none=True)
    q1, _ = critic(obs, actor(obs))
    ref_loss = -q1.mean()
    assert loss.item() == pytest.approx(ref_loss.item(), abs=1e-7)
    ref_loss.backward()
    for g, h in zip(g_ipe, grads(actor), strict=True):
        torch.testing.assert_close(g, h, rtol=0, atol=0)
    # Q2 plays no part in the policy loss
    assert all(g is None or torch.count_nonzero(g) == 0 for g in q2_grads)


@pytest.mark.parametrize("mode,scale", [("sum", 1.0), ("mean", 1.0 / ACT)])
def test_ipe_term_gradient_wrt_action(mode, scale):
    _, critic, obs = make_nets(1)
    B = obs.shape[0]
    beta = 3.0
    a0 = torch.tanh(torch.randn(B, ACT, generator=torch.Generator().manual_seed(5)))
    a_b = torch.tanh(torch.randn(B, ACT, generator=torch.Generator().manual_seed(6)))

    def grad_wrt_action(ref):
        a = a0.clone().requires_grad_(True)  # a leaf standing for the actor output
        loss, dist = ipe_policy_loss(lambda _obs: a, critic, obs, ref, beta, mode)
        (g,) = torch.autograd.grad(loss, a)
        return g, loss, dist

    g_full, loss_full, dist = grad_wrt_action(a_b)
    g_q, loss_q, _ = grad_wrt_action(None)
    expected = beta * (a0 - a_b) * scale / B
    torch.testing.assert_close(g_full - g_q, expected, rtol=1e-5, atol=1e-6)
    # the returned distance is the batch mean of eq. (4), and the loss adds beta times it
    d_expected = (0.5 * (a0 - a_b).pow(2).sum(-1) * scale).mean()
    assert dist.item() == pytest.approx(d_expected.item(), rel=1e-5)
    assert loss_full.item() - loss_q.item() == pytest.approx(beta * d_expected.item(), rel=1e-5)


# --- the TD3 class -------------------------------------------------------------------------------

def test_reference_starts_at_the_common_initialisation():
    agent = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=0)
    obs = torch.randn(7, OBS)
    assert agent.distance_to_ref(obs) == 0.0


def test_set_reference_and_distance_to_ref():
    agent = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=0)
    other = TD3(OBS, ACT, tiny_params(), init_seed=1, noise_seed=0)
    agent.set_reference(other.policy_params())
    obs = torch.randn(9, OBS)
    with torch.no_grad():
        expected = policy_distance(agent.actor(obs), other.actor(obs)).mean().item()
    assert expected > 0
    assert agent.distance_to_ref(obs) == pytest.approx(expected, rel=1e-6)
    # policy_params is a detached copy: changing the agent later does not change it
    snap = agent.policy_params()
    with torch.no_grad():
        next(agent.actor.parameters()).add_(1.0)
    assert not torch.equal(snap["net.0.weight"], agent.actor.state_dict()["net.0.weight"])


def test_distance_to_ref_mean_mode():
    a = TD3(OBS, ACT, tiny_params(distance="mean"), init_seed=0, noise_seed=0)
    s = TD3(OBS, ACT, tiny_params(distance="sum"), init_seed=0, noise_seed=0)
    ref = TD3(OBS, ACT, tiny_params(), init_seed=1, noise_seed=0).policy_params()
    a.set_reference(ref)
    s.set_reference(ref)
    obs = torch.randn(9, OBS)
    assert a.distance_to_ref(obs) == pytest.approx(s.distance_to_ref(obs) / ACT, rel=1e-6)


def test_guided_step_moves_policy_toward_reference():
    agent = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=0)
    agent.set_reference(TD3(OBS, ACT, tiny_params(), init_seed=1, noise_seed=0).policy_params())
    batch = random_batch(32)
    d0 = agent.distance_to_ref(batch.obs)
    out = agent.update(batch, beta=1e3, guided=True)
    assert {"loss/critic", "loss/policy", "q", "ipe/distance"} <= set(out)
    # The policy step's IPE distance is measured on the batch before the step: d0 after the critic step.
    assert out["ipe/distance"].item() == pytest.approx(d0, rel=1e-5)
    d1 = agent.distance_to_ref(batch.obs)
    assert d1 < d0


def test_guided_with_zero_beta_equals_unguided_and_unguided_ignores_beta():
    batch = random_batch(16)
    ref = TD3(OBS, ACT, tiny_params(), init_seed=1, noise_seed=0).policy_params()
    agents = []
    for beta, guided in ((0.0, True), (1e3, False), (5.0, False)):
        ag = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=4)
        ag.set_reference(ref)
        ag.update(batch, beta=beta, guided=guided)
        agents.append(ag)
    p0 = agents[0].policy_params()
    for ag in agents[1:]:
        for k, v in ag.policy_params().items():
            torch.testing.assert_close(v, p0[k], rtol=0, atol=0)
    # a guided update with a large beta does differ
    ag = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=4)
    ag.set_reference(ref)
    ag.update(batch, beta=1e3, guided=True)
    assert any(not torch.equal(v, p0[k]) for k, v in ag.policy_params().items())


def test_policy_delay_and_soft_target_update():
    tau = 0.1
    agent = TD3(OBS, ACT, tiny_params(policy_delay=2, tau=tau), init_seed=0, noise_seed=0)
    batch = random_batch(8)
    actor0 = agent.policy_params()
    targets0 = [p.clone() for p in agent._target]
    out = agent.update(batch, beta=1.0, guided=False)
    assert "loss/policy" not in out
    for k, v in agent.policy_params().items():
        assert torch.equal(v, actor0[k])  # policy untouched on update 1
    for p, q in zip(agent._target, targets0, strict=True):
        assert torch.equal(p, q)  # targets untouched on update 1
    out = agent.update(batch, beta=1.0, guided=False)
    assert "loss/policy" in out
    online = list(agent.actor.parameters()) + list(agent.critic.parameters())
    for t_new, t_old, o in zip(agent._target, targets0, online, strict=True):
        torch.testing.assert_close(t_new, (1 - tau) * t_old + tau * o.detach(), rtol=1e-6, atol=1e-7)
    # the target modules are the ones updated
    assert torch.equal(agent.actor_t.net[0].weight, agent._target[0])


def test_same_init_seed_gives_identical_networks():
    torch.manual_seed(123)
    a = TD3(OBS, ACT, tiny_params(), init_seed=7, noise_seed=1)
    torch.rand(100)  # disturb the global RNG in between
    b = TD3(OBS, ACT, tiny_params(), init_seed=7, noise_seed=2)
    for (ka, va), (kb, vb) in zip(a.policy_params().items(), b.policy_params().items(), strict=True):
        assert ka == kb
        assert torch.equal(va, vb)
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
        assert torch.equal(pa, pb)
    for pa, pb in zip(a._target, b._target, strict=True):
        assert torch.equal(pa, pb)
    # the targets start equal to the online networks
    for po, pt in zip(list(a.actor.parameters()) + list(a.critic.parameters()), a._target, strict=True):
        assert torch.equal(po, pt)
    # a different init seed gives a different policy
    c = TD3(OBS, ACT, tiny_params(), init_seed=8, noise_seed=1)
    assert not torch.equal(c.policy_params()["net.0.weight"], a.policy_params()["net.0.weight"])


def test_noise_seed_drives_target_smoothing_noise():
    batch = random_batch(16)
    a = TD3(OBS, ACT, tiny_params(), init_seed=7, noise_seed=1)
    b = TD3(OBS, ACT, tiny_params(), init_seed=7, noise_seed=2)
    c = TD3(OBS, ACT, tiny_params(), init_seed=7, noise_seed=1)
    la = a.update(batch, 1.0, False)["loss/critic"]
    lb = b.update(batch, 1.0, False)["loss/critic"]
    lc = c.update(batch, 1.0, False)["loss/critic"]
    assert la == lc
    assert la != lb


# --- the fast update is the plain one --------------------------------------------------------------

def _plain_td3_steps(agent: TD3, batches: list[Batch], beta: float, guided: bool) -> None:
    """TD3 + eq. (6) written the plain way: single-tensor Adam, full backward, a loop for eq. (10)."""
    p = agent.p
    actor_opt = torch.optim.Adam(agent.actor.parameters(), lr=p.lr, foreach=False)
    critic_opt = torch.optim.Adam(agent.critic.parameters(), lr=p.lr, foreach=False)
    for k, batch in enumerate(batches, start=1):
        y = td3_target(batch, agent.actor_t, agent.critic_t, p.gamma, p.target_noise, p.noise_clip, agent.gen)
        q1, q2 = agent.critic(batch.obs, batch.action)
        critic_opt.zero_grad()
        ((q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()).backward()
        critic_opt.step()
        if k % p.policy_delay == 0:
            ref = agent.ref(batch.obs) if guided else None
            loss, _ = ipe_policy_loss(agent.actor, agent.critic, batch.obs, ref, beta, p.distance)
            actor_opt.zero_grad()
            loss.backward()
            actor_opt.step()
            with torch.no_grad():
                for online, target in zip(agent._online, agent._target, strict=True):
                    target.mul_(1 - p.tau).add_(p.tau * online)


@pytest.mark.parametrize("guided", [False, True])
def test_fused_update_matches_the_plain_td3_step(guided):
    batches = [random_batch(32, seed=s) for s in range(6)]
    fast = TD3(OBS, ACT, tiny_params(policy_delay=2), init_seed=3, noise_seed=5)
    plain = TD3(OBS, ACT, tiny_params(policy_delay=2), init_seed=3, noise_seed=5)
    for agent in (fast, plain):  # a reference policy away from the initialisation
        agent.set_reference({k: v + 0.1 for k, v in agent.policy_params().items()})
    for b in batches:
        fast.update(b, 2.0, guided)
    _plain_td3_steps(plain, batches, 2.0, guided)
    for name, mods in (("actor", (fast.actor, plain.actor)), ("critic", (fast.critic, plain.critic)),
                       ("actor_t", (fast.actor_t, plain.actor_t)), ("critic_t", (fast.critic_t, plain.critic_t))):
        for a, b in zip(mods[0].parameters(), mods[1].parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    # and the run changed them (the comparison is not between two untouched copies)
    fresh = TD3(OBS, ACT, tiny_params(), init_seed=3, noise_seed=5)
    assert not torch.allclose(fast.actor.net[0].weight, fresh.actor.net[0].weight)


def test_devices_resolve_and_cuda_is_never_required():
    from learner.device import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda")
    dev = resolve_device("auto")
    agent = TD3(OBS, ACT, tiny_params(), init_seed=0, noise_seed=0, device=dev)
    out = agent.update(Batch(*(t.to(dev) for t in random_batch(8))), 1.0, True)
    assert set(out) == {"loss/critic", "q", "loss/policy", "ipe/distance"} and all(v.dim() == 0 for v in out.values())
