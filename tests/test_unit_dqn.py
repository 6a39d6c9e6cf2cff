"""Unit tests of learner/dqn.py: the double-DQN y of eq. (19), the KL distance of Appendix E, the
IPE-DQN loss of eq. (19), the DQN class (target copy every d time steps, reloading, reference Q^b,
identical initialisation) and the acting/update schedule of Algorithm 3."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from learner.dqn import (
    DQN,
    DQNParams,
    QNet,
    double_dqn_target,
    epsilon_at,
    explore_action,
    greedy_action,
    ipe_dqn_loss,
    q_kl,
    updates_at,
)
from learner.nets import Batch

OBS, NA = 3, 4


def tiny_params(**kw) -> DQNParams:
    base = dict(hidden=(8,), lr=1e-2, gamma=0.99, target_update=3, loss="mse")
    base.update(kw)
    return DQNParams(**base)


def random_batch(b: int = 16, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, OBS, generator=g),
        action=torch.randint(0, NA, (b, 1), generator=g).float(),
        reward=torch.randn(b, generator=g),
        next_obs=torch.randn(b, OBS, generator=g),
        terminated=(torch.rand(b, generator=g) < 0.2).float(),
    )


def same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --- hand-set networks ------------------------------------------------------------------------------

def hand_qnet(w_out: list[list[float]], b_out: list[float]) -> QNet:
    """Q(s, .) = W relu(s) + b for a 2-d state: the hidden layer is the identity."""
    q = QNet(2, 2, (2,))
    with torch.no_grad():
        q.net[0].weight.copy_(torch.eye(2))
        q.net[0].bias.zero_()
        q.net[2].weight.copy_(torch.tensor(w_out))
        q.net[2].bias.copy_(torch.tensor(b_out))
    return q


def online_q() -> QNet:
    """Q(s, .) = [relu(s0), relu(s1)]."""
    return hand_qnet([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])


def target_q() -> QNet:
    """Q'(s, .) = [2 relu(s0) + 1, relu(s1) - 0.5]."""
    return hand_qnet([[2.0, 0.0], [0.0, 1.0]], [1.0, -0.5])


NEXT_OBS = torch.tensor([[1.0, 2.0], [3.0, 0.5], [-1.0, 1.0]])
REWARD = torch.tensor([1.0, -0.5, 0.25])


def target_batch(terminated: list[float]) -> Batch:
    return Batch(obs=torch.zeros(3, 2), action=torch.zeros(3, 1), reward=REWARD, next_obs=NEXT_OBS,
                 terminated=torch.tensor(terminated))


def test_hand_set_networks():
    q, q_t = online_q(), target_q()
    torch.testing.assert_close(q(NEXT_OBS), torch.tensor([[1.0, 2.0], [3.0, 0.5], [0.0, 1.0]]))
    torch.testing.assert_close(q_t(NEXT_OBS), torch.tensor([[3.0, 1.5], [7.0, 0.0], [1.0, 0.5]]))


# --- y of eq. (19): double DQN ------------------------------------------------------------------------

def test_double_dqn_target_hand_computed():
    gamma = 0.9
    y = double_dqn_target(target_batch([0.0, 0.0, 0.0]), online_q(), target_q(), gamma)
    # row 0: argmax Q(s') = 1 (2 > 1), Q'(s', 1) = 1.5, while max Q'(s') = 3 (action 0)
    # row 1: argmax Q(s') = 0, Q'(s', 0) = 7 = max Q'(s')
    # row 2: argmax Q(s') = 1 (1 > 0), Q'(s', 1) = 0.5, while max Q'(s') = 1 (action 0)
    expected = torch.tensor([1.0 + gamma * 1.5, -0.5 + gamma * 7.0, 0.25 + gamma * 0.5])
    torch.testing.assert_close(y, expected, rtol=0, atol=1e-6)
    assert y.shape == (3,) and not y.requires_grad
    # plain DQN's r + gamma max_a Q'(s', a) gives other numbers on rows 0 and 2
    plain = REWARD + gamma * target_q()(NEXT_OBS).max(dim=-1).values
    assert abs(plain[0].item() - y[0].item()) == pytest.approx(gamma * 1.5, abs=1e-6)
    assert abs(plain[2].item() - y[2].item()) == pytest.approx(gamma * 0.5, abs=1e-6)


def test_double_dqn_target_termination_stops_bootstrap():
    y = double_dqn_target(target_batch([1.0, 1.0, 1.0]), online_q(), target_q(), 0.9)
    assert torch.equal(y, REWARD)
    y = double_dqn_target(target_batch([1.0, 0.0, 1.0]), online_q(), target_q(), 0.9)
    assert y[0].item() == 1.0 and y[2].item() == 0.25
    assert y[1].item() == pytest.approx(-0.5 + 0.9 * 7.0, abs=1e-6)


def test_double_dqn_target_has_no_truncation_field():
    # A time-limit truncation is stored with terminated = 0 and bootstraps like any other step.
    assert "terminated" in Batch._fields and "truncated" not in Batch._fields
    y = double_dqn_target(target_batch([0.0, 0.0, 0.0]), online_q(), target_q(), 0.99)
    assert (y != REWARD).all()


# --- D of Appendix E: KL of the softmaxes ------------------------------------------------------------

KL_P_U = 0.25 * math.log(0.25 / 0.5) + 0.75 * math.log(0.75 / 0.5)  # KL([.25, .75] || [.5, .5])
KL_U_P = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)  # KL([.5, .5] || [.25, .75])


def test_q_kl_hand_computed_and_asymmetric():
    q = torch.tensor([[0.0, math.log(3.0)]], dtype=torch.float64)  # softmax [0.25, 0.75]
    ref = torch.tensor([[0.0, 0.0]], dtype=torch.float64)  # softmax [0.5, 0.5]
    kl = q_kl(q, ref)
    assert kl.shape == (1,)
    assert kl.item() == pytest.approx(KL_P_U, abs=1e-12)
    assert KL_P_U == pytest.approx(0.1308, abs=1e-4)
    assert q_kl(ref, q).item() == pytest.approx(KL_U_P, abs=1e-12)
    assert KL_U_P == pytest.approx(0.5 * math.log(4 / 3), abs=1e-12) and abs(KL_U_P - KL_P_U) > 0.01


def test_q_kl_per_state_three_actions():
    q = torch.tensor([[0.0, 0.0, 0.0], [0.0, math.log(3.0), -50.0]], dtype=torch.float64)
    ref = torch.tensor([[math.log(2.0), 0.0, 0.0], [0.0, 0.0, -50.0]], dtype=torch.float64)
    # row 0: [1/3, 1/3, 1/3] vs [1/2, 1/4, 1/4]; row 1: the third action has ~0 mass in both
    expected0 = (1 / 3) * math.log((1 / 3) / 0.5) + (2 / 3) * math.log((1 / 3) / 0.25)
    kl = q_kl(q, ref)
    assert kl.shape == (2,)
    assert kl[0].item() == pytest.approx(expected0, abs=1e-12)
    assert kl[1].item() == pytest.approx(KL_P_U, abs=1e-12)


def test_q_kl_zero_for_equal_and_shifted_q_and_stable_for_large_q():
    q = torch.randn(5, NA, generator=torch.Generator().manual_seed(1))
    assert torch.equal(q_kl(q, q), torch.zeros(5))
    # softmax ignores a per-state constant: Q + c is at distance 0 from Q
    torch.testing.assert_close(q_kl(q + 7.0, q), torch.zeros(5), rtol=0, atol=1e-6)
    # Q values far beyond exp's range: log_softmax keeps the value finite and exact
    big = torch.tensor([[1000.0, 1000.0 + math.log(3.0)]])
    small = torch.tensor([[-500.0, -500.0]])
    kl = q_kl(big, small)
    assert torch.isfinite(kl).all()
    assert kl.item() == pytest.approx(KL_P_U, abs=1e-4)


# --- eq. (19) -------------------------------------------------------------------------------------

LOSS_OBS = torch.tensor([[1.0, 2.0], [3.0, 0.5], [-1.0, 1.0]])  # Q(s, .) = [[1, 2], [3, .5], [0, 1]]
LOSS_ACTION = torch.tensor([[1.0], [0.0], [0.0]])  # Q(s, a) = [2, 3, 0]
LOSS_Y = torch.tensor([2.5, 1.0, 0.25])  # Q(s, a) - y = [-0.5, 2, -0.25]
MSE = 0.5 * (0.25 + 4.0 + 0.0625) / 3
HUBER = (0.5 * 0.25 + (2.0 - 0.5) + 0.5 * 0.0625) / 3


def loss_batch() -> Batch:
    return Batch(obs=LOSS_OBS, action=LOSS_ACTION, reward=torch.zeros(3), next_obs=torch.zeros(3, 2),
                 terminated=torch.zeros(3))


def softmax_kl_to_uniform(row: list[float]) -> float:
    z = sum(math.exp(v) for v in row)
    return sum(math.exp(v) / z * math.log(math.exp(v) / z * len(row)) for v in row)


def test_ipe_dqn_loss_best_learner_mse_and_huber():
    loss, kl = ipe_dqn_loss(online_q(), loss_batch(), LOSS_Y, None, beta=100.0)
    assert kl is None
    assert loss.item() == pytest.approx(MSE, abs=1e-6)
    assert MSE == pytest.approx(0.71875)
    loss_h, kl_h = ipe_dqn_loss(online_q(), loss_batch(), LOSS_Y, None, beta=100.0, loss="huber")
    assert kl_h is None
    assert loss_h.item() == pytest.approx(HUBER, abs=1e-6)
    assert HUBER == pytest.approx(0.5520833, abs=1e-6)
    with pytest.raises(ValueError, match="unknown DQN loss"):
        ipe_dqn_loss(online_q(), loss_batch(), LOSS_Y, None, 1.0, loss="l1")


@pytest.mark.parametrize("kind,base", [("mse", MSE), ("huber", HUBER)])
def test_ipe_dqn_loss_guided_adds_beta_times_mean_kl(kind, base):
    beta = 3.0
    ref = torch.zeros(3, 2)  # Q^b(s, .) = 0: a uniform softmax
    loss, kl = ipe_dqn_loss(online_q(), loss_batch(), LOSS_Y, ref, beta, loss=kind)
    kls = [softmax_kl_to_uniform(r) for r in ([1.0, 2.0], [3.0, 0.5], [0.0, 1.0])]
    mean_kl = sum(kls) / 3
    assert kl is not None
    assert kl.item() == pytest.approx(mean_kl, abs=1e-6)
    assert loss.item() == pytest.approx(base + beta * mean_kl, abs=1e-5)
    # a reference equal to Q itself adds nothing
    same, kl0 = ipe_dqn_loss(online_q(), loss_batch(), LOSS_Y, online_q()(LOSS_OBS).detach(), beta, loss=kind)
    assert kl0 is not None and kl0.item() == pytest.approx(0.0, abs=1e-7)
    assert same.item() == pytest.approx(base, abs=1e-6)


def test_ipe_dqn_loss_gradient_of_the_kl_term():
    # d/dQ(s,.) of beta/B KL(softmax Q || softmax Q^b) = beta/B p * (log p - log p~ - KL)
    beta = 2.0
    q_vals = torch.tensor([[0.3, -0.4, 1.1], [2.0, 0.0, -1.0]], dtype=torch.float64)
    ref = torch.tensor([[0.0, 0.5, 0.0], [-1.0, 1.0, 0.0]], dtype=torch.float64)
    batch = Batch(obs=q_vals, action=torch.zeros(2, 1), reward=torch.zeros(2), next_obs=q_vals,
                  terminated=torch.zeros(2))

    def grad(ref_q):
        leaf = q_vals.clone().requires_grad_(True)
        loss, _ = ipe_dqn_loss(lambda _obs: leaf, batch, torch.zeros(2, dtype=torch.float64), ref_q, beta)
        (g,) = torch.autograd.grad(loss, leaf)
        return g

    p = torch.softmax(q_vals, -1)
    lp, lr = torch.log_softmax(q_vals, -1), torch.log_softmax(ref, -1)
    kl = (p * (lp - lr)).sum(-1, keepdim=True)
    expected = beta / 2 * p * (lp - lr - kl)
    torch.testing.assert_close(grad(ref) - grad(None), expected, rtol=1e-10, atol=1e-12)


# --- the DQN class -------------------------------------------------------------------------------

def test_same_init_seed_identical_after_updates():
    batches = [random_batch(16, seed=s) for s in range(5)]
    torch.manual_seed(123)
    a = DQN(OBS, NA, tiny_params(), init_seed=7)
    torch.rand(100)  # disturb the global RNG in between
    b = DQN(OBS, NA, tiny_params(), init_seed=7)
    assert same_state(a.policy_params(), b.policy_params())
    ref = DQN(OBS, NA, tiny_params(), init_seed=8).policy_params()
    assert not same_state(ref, a.policy_params())
    for ag in (a, b):
        ag.set_reference(ref)
    for t, batch in enumerate(batches, start=1):
        for ag in (a, b):
            ag.update(batch, beta=0.5, guided=t % 2 == 0)
            ag.end_of_step(t)
    assert same_state(a.policy_params(), b.policy_params())
    assert same_state(a.target.state_dict(), b.target.state_dict())
    assert a.updates == 5 and a.policy_steps == 5
    fresh = DQN(OBS, NA, tiny_params(), init_seed=7)
    assert not same_state(a.policy_params(), fresh.policy_params())


def test_networks_start_equal_and_frozen():
    ag = DQN(OBS, NA, tiny_params(), init_seed=0)
    p = ag.policy_params()
    assert same_state(ag.target.state_dict(), p) and same_state(ag.ref.state_dict(), p)
    assert all(not t.requires_grad for t in ag.target.parameters())
    assert all(not t.requires_grad for t in ag.ref.parameters())
    assert ag.policy(torch.zeros(2, OBS)).shape == (2, NA)


def test_update_returns_detached_losses():
    ag = DQN(OBS, NA, tiny_params(), init_seed=0)
    ag.set_reference(DQN(OBS, NA, tiny_params(), init_seed=1).policy_params())
    out = ag.update(random_batch(), beta=1.0, guided=False)
    assert set(out) == {"loss/q"}
    out = ag.update(random_batch(), beta=1.0, guided=True)
    assert set(out) == {"loss/q", "ipe/distance"}
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad for v in out.values())
    assert out["ipe/distance"].item() > 0


def test_update_is_the_plain_double_dqn_step():
    batches = [random_batch(32, seed=s) for s in range(4)]
    fast = DQN(OBS, NA, tiny_params(), init_seed=3)
    plain = DQN(OBS, NA, tiny_params(), init_seed=3)
    for b in batches:
        fast.update(b, 1.0, False)
    opt = torch.optim.Adam(plain.policy.parameters(), lr=plain.p.lr, foreach=False)
    for b in batches:
        with torch.no_grad():
            a_next = plain.policy(b.next_obs).argmax(-1)
            q_next = plain.target(b.next_obs)[torch.arange(32), a_next]
            y = b.reward + plain.p.gamma * (1 - b.terminated) * q_next
        q_sa = plain.policy(b.obs)[torch.arange(32), b.action[:, 0].long()]
        opt.zero_grad()
        (0.5 * (q_sa - y).pow(2).mean()).backward()
        opt.step()
    for x, z in zip(fast.policy.parameters(), plain.policy.parameters(), strict=True):
        torch.testing.assert_close(x, z, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(fast.policy.net[0].weight, DQN(OBS, NA, tiny_params(), init_seed=3).policy.net[0].weight)


def test_end_of_step_copies_target_every_d_time_steps():
    ag = DQN(OBS, NA, tiny_params(target_update=3), init_seed=0)
    last_copy = ag.policy_params()
    for t in range(1, 10):
        ag.update(random_batch(seed=t), 1.0, False)
        before = {k: v.clone() for k, v in ag.target.state_dict().items()}
        ag.end_of_step(t)
        if t % 3 == 0:
            assert same_state(ag.target.state_dict(), ag.policy_params())  # an exact copy
            assert not same_state(before, ag.target.state_dict())
            last_copy = ag.policy_params()
        else:
            assert same_state(ag.target.state_dict(), last_copy)  # untouched since the last copy
            assert not same_state(ag.target.state_dict(), ag.policy_params())
    # the target is a copy, not an alias: a later update leaves it alone
    ag.update(random_batch(seed=99), 1.0, False)
    assert same_state(ag.target.state_dict(), last_copy)


def test_load_policy_sets_policy_and_target_bit_for_bit():
    ag = DQN(OBS, NA, tiny_params(), init_seed=0)
    for s in range(3):
        ag.update(random_batch(seed=s), 1.0, False)
    params = DQN(OBS, NA, tiny_params(), init_seed=5).policy_params()
    steps = ag.policy_steps
    assert len(ag.opt.state) > 0
    ag.load_policy(params)
    assert same_state(ag.policy_params(), params)
    assert same_state({k: v.cpu() for k, v in ag.target.state_dict().items()}, params)
    assert ag.policy_steps == steps + 1
    assert len(ag.opt.state) == 0  # Adam moments of the replaced parameters are gone
    # the loaded parameters are copies: training on does not change the caller's dict
    ag.update(random_batch(seed=7), 1.0, False)
    assert not same_state(ag.policy_params(), params)
    assert same_state(params, DQN(OBS, NA, tiny_params(), init_seed=5).policy_params())
    assert ag.policy_steps == steps + 2
    # keeping the optimiser state
    opt = ag.opt
    ag.load_policy(params, reset_optimizer=False)
    assert ag.opt is opt and len(ag.opt.state) > 0 and ag.policy_steps == steps + 3
    assert same_state(ag.policy_params(), params)


def test_distance_to_ref():
    ag = DQN(OBS, NA, tiny_params(), init_seed=0)
    obs = torch.randn(9, OBS, generator=torch.Generator().manual_seed(2))
    assert ag.distance_to_ref(obs) == 0.0  # the reference starts at the common initialisation
    other = DQN(OBS, NA, tiny_params(), init_seed=1)
    ag.set_reference(other.policy_params())
    with torch.no_grad():
        expected = q_kl(ag.policy(obs), other.policy(obs)).mean().item()
    assert expected > 0
    assert ag.distance_to_ref(obs) == pytest.approx(expected, rel=1e-6)
    for s in range(3):
        ag.update(random_batch(seed=s), 1.0, True)
    ag.set_reference(ag.policy_params())
    assert ag.distance_to_ref(obs) == 0.0
    # policy_params is a detached copy
    snap = ag.policy_params()
    with torch.no_grad():
        ag.policy.net[0].weight.add_(1.0)
    assert not torch.equal(snap["net.0.weight"], ag.policy.net[0].weight)


def test_guided_update_moves_toward_reference():
    batch = random_batch(32)
    far = {k: 5.0 * v for k, v in DQN(OBS, NA, tiny_params(), init_seed=1).policy_params().items()}
    dists = {}
    for guided in (False, True):
        ag = DQN(OBS, NA, tiny_params(), init_seed=0)
        ag.set_reference(far)
        d0 = ag.distance_to_ref(batch.obs)
        for _ in range(5):
            ag.update(batch, beta=10.0, guided=guided)
        dists[guided] = ag.distance_to_ref(batch.obs)
    assert d0 > 0.1
    assert dists[True] < d0
    assert d0 - dists[True] > d0 - dists[False] + 0.05


def test_guided_with_zero_beta_equals_unguided():
    batch = random_batch(16)
    ref = DQN(OBS, NA, tiny_params(), init_seed=1).policy_params()
    states = []
    for beta, guided in ((0.0, True), (1e3, False)):
        ag = DQN(OBS, NA, tiny_params(), init_seed=0)
        ag.set_reference(ref)
        ag.update(batch, beta=beta, guided=guided)
        states.append(ag.policy_params())
    assert same_state(states[0], states[1])


# --- Algorithm 3's schedule ----------------------------------------------------------------------

def test_updates_at():
    assert [updates_at(t, 4, 1) for t in range(1, 6)] == [4] * 5
    assert [updates_at(t, 4, 4) for t in range(1, 6)] == [1] * 5
    assert [updates_at(t, 4, 2) for t in range(1, 6)] == [2] * 5
    assert [updates_at(t, 1, 4) for t in range(1, 13)] == [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1]
    assert [updates_at(t, 1, 1) for t in range(1, 4)] == [1, 1, 1]
    # N = 3, f = 2: opportunities 1..3 hold one multiple of 2, 4..6 hold two, ...
    assert [updates_at(t, 3, 2) for t in range(1, 5)] == [1, 2, 1, 2]
    for n, f in ((1, 4), (3, 2), (4, 3), (2, 5), (5, 1), (4, 4)):
        for T in (1, 7, 30, 101):
            assert sum(updates_at(t, n, f) for t in range(1, T + 1)) == (T * n) // f


def test_epsilon_at():
    assert epsilon_at(0, 1.0, 0.05, 1000) == 1.0
    assert epsilon_at(500, 1.0, 0.05, 1000) == pytest.approx(0.525)
    assert epsilon_at(250, 1.0, 0.0, 1000) == pytest.approx(0.75)
    assert epsilon_at(1000, 1.0, 0.05, 1000) == 0.05
    assert epsilon_at(10**6, 1.0, 0.05, 1000) == 0.05
    assert epsilon_at(5, 1.0, 0.05, 0) == 0.05
    eps = [epsilon_at(t, 1.0, 0.05, 100) for t in range(0, 150)]
    assert all(x >= y for x, y in zip(eps, eps[1:], strict=False))


def test_explore_action_reproducible_and_draws():
    torch.manual_seed(0)
    qnet = QNet(OBS, NA, (8,))
    obs = np.random.default_rng(0).standard_normal((200, OBS)).astype(np.float32)
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(42)
        runs.append([explore_action(qnet, o, rng, 0.3, NA) for o in obs])
    for a, b in zip(*runs, strict=True):
        assert a.dtype == np.float32 and a.shape == (1,)
        assert np.array_equal(a, b)
    # the draws are exactly: one random() per call, integers() only when exploring
    rng, mirror = np.random.default_rng(42), np.random.default_rng(42)
    n_explore = 0
    for o in obs:
        a = explore_action(qnet, o, rng, 0.3, NA)
        if mirror.random() < 0.3:
            n_explore += 1
            assert a[0] == mirror.integers(NA)
        else:
            assert a[0] == greedy_action(qnet, o)[0]
    assert 30 < n_explore < 90
    assert rng.random() == mirror.random()  # both generators are at the same place


def test_explore_action_epsilon_zero_is_greedy_and_one_is_uniform():
    q = online_q()
    rng = np.random.default_rng(0)
    for o, best in (([1.0, 2.0], 1), ([3.0, 0.5], 0), ([-1.0, 1.0], 1)):
        o = np.array(o, dtype=np.float32)
        assert greedy_action(q, o).tolist() == [float(best)]
        assert greedy_action(q, o).dtype == np.float32
        assert all(explore_action(q, o, rng, 0.0, 2)[0] == best for _ in range(50))
    torch.manual_seed(0)
    qnet = QNet(OBS, 3, (8,))
    rng = np.random.default_rng(1)
    o = np.zeros(OBS, dtype=np.float32)
    counts = np.bincount([int(explore_action(qnet, o, rng, 1.0, 3)[0]) for _ in range(3000)], minlength=3)
    assert counts.sum() == 3000 and len(counts) == 3
    assert np.all(np.abs(counts / 3000 - 1 / 3) < 0.04)


def test_bad_params_are_refused():
    with pytest.raises(ValueError, match="target_update"):
        DQN(OBS, NA, tiny_params(target_update=0), init_seed=0)
    with pytest.raises(ValueError, match="unknown DQN loss"):
        DQN(OBS, NA, tiny_params(loss="l2"), init_seed=0)
