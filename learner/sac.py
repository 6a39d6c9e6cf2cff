"""SAC with the IPE policy term: eq. (16), (17), (18) of the paper (Appendix A.2 / C for SAC itself).

Two SACs live here, with the same policy, the same acting and the same IPE term:

`SAC` (the default, the paper's) is the original SAC (Haarnoja et al. 2018, "Soft Actor-Critic:
Off-Policy Maximum Entropy Deep Reinforcement Learning with a Stochastic Actor"), the one the paper's
eq. (12)-(15) write out: a state-value net V_psi with a target V_psi' (the only target network), two
Q nets Q_theta1, Q_theta2 regressing onto r/alpha + gamma V_psi'(s'), and a tanh-squashed Gaussian
policy pi_phi. The temperature is fixed and folded into the reward scale r/alpha; there is no
automatic entropy tuning and there are no target Q nets. The original code's small L2 penalty (1e-3)
on the policy's mean and log std outputs is left out: eq. (14) and (18) have no such term.

`SAC2` is the later SAC (Haarnoja et al. 2018b, "Soft Actor-Critic Algorithms and Applications"): no
V net; twin Q nets with Polyak-averaged target Q nets, regressing onto the soft Bellman target with
the entropy inside, r + gamma (min_j Q'_j(s', a') - alpha log pi(a'|s')) (2018b eq. (2), (3), (5));
the policy objective E[alpha log pi(a|s) - Q(s, a)] of 2018b eq. (7); and a learned temperature alpha
(2018b section 5, eq. (18)) that drives the policy's entropy to a target, -act_dim by default (its
hyperparameter table: -dim(A)). It is not the algorithm the paper ran. Its IPE term is the paper's
eq. (18) term, unchanged.

As in learner/td3.py the transport is nowhere in here, and actions live in the policy's normalised
space [-1, 1]^act_dim (the learner maps env actions in and out). The IPE distance of Appendix C is
1/2 ||mean{pi^i(.|s)} - mean{pi^b(.|s)}||^2 with mean{pi(.|s)} = tanh(mu(s)), the deterministic
action of the squashed Gaussian, so it is measured in the same space as TD3's eq. (4).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from learner.envs import EnvDims
    from proto import RunConfig

from learner.nets import Batch, Checkpointed, TwinQ, adam, mlp, policy_distance, twin_q


@dataclass
class SACParams:
    """Appendix D.1's SAC settings (the reward scale there is 10 for Humanoid; 5 is SAC's default for
    the smaller MuJoCo tasks)."""

    hidden: tuple[int, ...]
    lr: float
    gamma: float
    tau: float
    reward_scale: float  # r/alpha of eq. (17)
    distance: str  # as nets.policy_distance: "sum" = 1/2 ||.||^2 (paper), "mean" = / act_dim
    batched_critic: bool = True  # the twin Q nets as one batched network (nets.TwinCritic); False: two MLPs


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


class GaussianPolicy(nn.Module):
    """pi_phi(.|s): one ReLU MLP with 2 * act_dim linear outputs, the pre-tanh mean and log std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.act_dim = act_dim
        self.net = mlp(obs_dim, hidden, 2 * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).split(self.act_dim, dim=-1)
        # The clamp keeps exp(log_std) away from 0 and inf (the original implementation's bounds).
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mu(s)): the deterministic action, and mean{pi(.|s)} of eq. (18)."""
        return torch.tanh(self.forward(obs)[0])


class ValueNet(nn.Module):
    """V_psi(s): ReLU hidden layers, a linear output; one value per state ([B])."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


def squashed_sample(mean: torch.Tensor, log_std: torch.Tensor,
                    eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(u), u = mean + exp(log_std) * eps, and log pi(a|s) summed over the action dims.

    Change of variables through tanh: log pi(a|s) = log N(u; mean, std) - sum log(1 - tanh(u)^2),
    with log(1 - tanh(u)^2) in the numerically stable form 2 (log 2 - u - softplus(-2u)) (exact for
    every u; the original code's log(1 - a^2 + 1e-6) saturates at log 1e-6 once |u| > ~7).
    log N(u; mean, std) is written with (u - mean) / std = eps, so the gradient is the
    reparameterised one of eq. (18). Returns (a [B, act_dim], log_prob [B]).
    """
    u = mean + log_std.exp() * eps
    log_normal = -0.5 * eps.pow(2) - log_std - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (log_normal - log_det).sum(dim=-1)


def _sample_min_q(policy: GaussianPolicy, critic: TwinQ, obs: torch.Tensor,
                  eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """a ~ pi_phi(.|s) reparameterised by eps; returns (pre-tanh mean, log pi(a|s), Q-bar(s, a))."""
    mean, log_std = policy(obs)
    a, log_pi = squashed_sample(mean, log_std, eps)
    q1, q2 = critic(obs, a)
    return mean, log_pi, torch.min(q1, q2)


def _value_loss(v: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return 0.5 * (v - target).pow(2).mean()


def _policy_loss(mean: torch.Tensor, log_pi: torch.Tensor, q_min: torch.Tensor, ref_mean: torch.Tensor | None,
                 beta: float, distance: str) -> tuple[torch.Tensor, torch.Tensor | None]:
    loss = (log_pi - q_min).mean()
    dist = None
    if ref_mean is not None:
        dist = policy_distance(torch.tanh(mean), ref_mean, distance).mean()
        loss = loss + beta * dist  # beta * 1/2 ||.||^2 = (beta/2) ||.||^2
    return loss, dist


def sac_q_target(batch: Batch, value_t: nn.Module, gamma: float, reward_scale: float) -> torch.Tensor:
    """y = reward_scale * r + gamma * (1 - terminated) * V_psi'(s'): the regression target of eq. (17).

    reward_scale is the r/alpha of eq. (17). Only termination stops the bootstrap: a time-limit
    truncation is not an end of the MDP. No gradient ([B]).
    """
    with torch.no_grad():
        return reward_scale * batch.reward + gamma * (1.0 - batch.terminated) * value_t(batch.next_obs)


def sac_value_loss(value: nn.Module, policy: GaussianPolicy, critic: TwinQ, obs: torch.Tensor,
                   eps: torch.Tensor) -> torch.Tensor:
    """Eq. (16): E_s[1/2 (V_psi(s) - (Q-bar(s, a) - log pi(a|s)))^2], a ~ pi_phi(.|s) freshly drawn.

    The target side is a constant (computed without gradient): only psi is trained by (16).
    """
    with torch.no_grad():
        _, log_pi, q_min = _sample_min_q(policy, critic, obs, eps)
    return _value_loss(value(obs), q_min - log_pi)


def sac_q_loss(critic: TwinQ, batch: Batch, y: torch.Tensor) -> torch.Tensor:
    """Eq. (17) for j = 1, 2, summed: E[1/2 (Q_theta1(s, a) - y)^2] + E[1/2 (Q_theta2(s, a) - y)^2]."""
    q1, q2 = critic(batch.obs, batch.action)
    return 0.5 * (q1 - y).pow(2).mean() + 0.5 * (q2 - y).pow(2).mean()


def sac_policy_loss(policy: GaussianPolicy, critic: TwinQ, obs: torch.Tensor, eps: torch.Tensor,
                    ref_mean: torch.Tensor | None, beta: float,
                    distance: str = "sum") -> tuple[torch.Tensor, torch.Tensor | None]:
    """Eq. (18): E_s[log pi(a|s) - Q-bar(s, a) + 1{i != b} (beta/2) ||tanh(mu^i(s)) - tanh(mu^b(s))||^2].

    a = tanh(mu + std * eps) is reparameterised, so the gradient reaches phi through a. `ref_mean` =
    tanh(mu^b(s)), pi^b's mean action, for a non-best learner; None for the best one (the term is
    absent and the loss is eq. (14)). Returns the loss and the mean distance (None for the best).
    """
    mean, log_pi, q_min = _sample_min_q(policy, critic, obs, eps)
    return _policy_loss(mean, log_pi, q_min, ref_mean, beta, distance)


class _PolicySide(Checkpointed):
    """What both SACs do with their policy phi alone (learner/algorithm.py's interface): the distance
    report, phi's parameters in and out. Needs policy, ref, device, p (distance, lr), _policy_params,
    policy_opt and policy_steps."""

    policy: GaussianPolicy
    ref: GaussianPolicy
    device: torch.device
    p: Any  # SACParams or SAC2Params: distance and lr
    _policy_params: list[torch.Tensor]
    policy_opt: torch.optim.Adam
    policy_steps: int

    def updates_at(self, t: int, n: int) -> int:
        """Every opportunity updates: N per time step (Algorithm 2, lines 16-22)."""
        return n

    def end_of_step(self, t: int) -> None:
        """Called once per time step by the learner loop; SAC has nothing to do there."""

    @torch.no_grad()
    def distance_to_ref(self, obs: torch.Tensor) -> float:
        """E_{s~D}[D(pi^i(.|s), pi^b(.|s))] over the given states, D of Appendix C: the distance
        report (eq. 3)."""
        obs = obs.to(self.device)
        return policy_distance(self.policy.mean_action(obs), self.ref.mean_action(obs),
                               self.p.distance).mean().item()

    def policy_params(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()}

    def set_reference(self, params: dict[str, torch.Tensor]) -> None:
        self.ref.load_state_dict(params)

    def load_policy(self, params: dict[str, torch.Tensor], reset_optimizer: bool = True) -> None:
        """phi <- params (the reloading method, a late-joining learner). With `reset_optimizer` the
        policy's Adam moments start afresh: those of the old phi do not describe the new one. The
        rest (SAC: V and Q; SAC2: the Q nets, their targets and alpha) and their optimisers are left
        as they are; there is no target policy to reload."""
        self.policy.load_state_dict(params)  # in place: self._policy_params stay the same tensors
        if reset_optimizer:
            self.policy_opt = adam(self._policy_params, self.p.lr)
        self.policy_steps += 1


class SAC(_PolicySide):
    """One learner's SAC networks, the target V_psi', optimisers and the IPE reference policy pi^b."""

    STATE = ("policy", "value", "critic", "value_t", "ref", "policy_opt", "value_opt", "critic_opt", "gen",
             "updates", "policy_steps")

    def __init__(self, obs_dim: int, act_dim: int, params: SACParams, init_seed: int, noise_seed: int,
                 device: str | torch.device = "cpu"):
        self.p = params
        self.act_dim = act_dim
        self.device = torch.device(device)
        # Algorithm 2, line 1: every learner starts from the same psi, theta_j, phi, from the run seed.
        with torch.random.fork_rng(devices=[]):  # leave the process's global generator alone
            torch.manual_seed(init_seed)
            self.policy = GaussianPolicy(obs_dim, act_dim, params.hidden).to(self.device)
            self.value = ValueNet(obs_dim, params.hidden).to(self.device)
            self.critic = twin_q(obs_dim, act_dim, params.hidden, params.batched_critic).to(self.device)
        self.value_t = copy.deepcopy(self.value).requires_grad_(False)
        # The reference pi^b: phi^b of the latest guide (guide 0: the common initialisation).
        self.ref = copy.deepcopy(self.policy).requires_grad_(False)
        self.policy_opt = adam(self.policy.parameters(), params.lr)
        self.value_opt = adam(self.value.parameters(), params.lr)
        self.critic_opt = adam(self.critic.parameters(), params.lr)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(noise_seed)
        self.updates = 0
        self.policy_steps = 0  # changes whenever phi does
        self._policy_params = list(self.policy.parameters())
        self._vq_params = [*self.value.parameters(), *self.critic.parameters()]
        self._online: list[torch.Tensor] = list(self.value.parameters())
        self._target: list[torch.Tensor] = list(self.value_t.parameters())

    def update(self, batch: Batch, beta: float, guided: bool) -> dict[str, torch.Tensor]:
        """One gradient step of (16), (17), (18) on one mini-batch, then eq. (15) (Algorithm 2, lines
        19-20). `guided`: i != b, add the IPE term with pi^b's mean action.

        All three losses are computed from the parameters as they are at the start of the update (as
        in the original implementation, where one session run evaluates them together), and one
        sample a ~ pi_phi(.|s) per state serves both (16) and (18). Returns the losses as detached
        0-d tensors, not floats: reading a value would make every update wait for the device.
        """
        self.updates += 1
        obs = batch.obs
        eps = torch.randn((obs.shape[0], self.act_dim), generator=self.gen, dtype=obs.dtype, device=obs.device)
        y = sac_q_target(batch, self.value_t, self.p.gamma, self.p.reward_scale)
        mean, log_pi, q_min = _sample_min_q(self.policy, self.critic, obs, eps)
        # Eq. (16): the target Q-bar - log pi is a constant for psi.
        value_loss = _value_loss(self.value(obs), (q_min - log_pi).detach())
        q_loss = sac_q_loss(self.critic, batch, y)
        ref_mean = None
        if guided:
            with torch.no_grad():
                ref_mean = self.ref.mean_action(obs)
        policy_loss, dist = _policy_loss(mean, log_pi, q_min, ref_mean, beta, self.p.distance)
        self.value_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        self.policy_opt.zero_grad(set_to_none=True)
        # (16) depends on psi only and (17) on theta only: one backward for both.
        (value_loss + q_loss).backward(inputs=self._vq_params)
        # Gradients for phi only: Q-bar is a fixed function in eq. (18), so its weights get none
        # (they would otherwise add the policy loss's gradient to theta's).
        policy_loss.backward(inputs=self._policy_params)
        self.value_opt.step()
        self.critic_opt.step()
        self.policy_opt.step()
        self.policy_steps += 1
        with torch.no_grad():  # eq. (15)
            torch._foreach_lerp_(self._target, self._online, self.p.tau)
        out = {"loss/value": value_loss.detach(), "loss/q": q_loss.detach(), "loss/policy": policy_loss.detach(),
               "q": q_min.detach().mean()}
        if dist is not None:
            out["ipe/distance"] = dist.detach()
        return out


@dataclass
class SAC2Params:
    """The later SAC's settings (Haarnoja et al. 2018b, hyperparameter table).

    tau bounds how fast the soft values can grow: the target Q nets move a fraction tau of the way per
    update, so from a zero start min Q' climbs by about tau * r per update until it nears the
    return. With 5e-3 and r = 1 a step that is ~30 after 10k updates, below the values of
    InvertedPendulum-v5's states, and there the greedy return stays near 100 through 10k env steps;
    tau = 0.02 fills the values four times as fast and balances the pole within 10k.
    """

    hidden: tuple[int, ...]
    lr: float  # Q nets, policy and alpha alike
    gamma: float
    tau: float
    distance: str  # as nets.policy_distance: "sum" = 1/2 ||.||^2 (paper), "mean" = / act_dim
    batched_critic: bool = True  # the twin Q nets as one batched network (nets.TwinCritic); False: two MLPs
    init_alpha: float = 1.0  # 2018b's start (no flag)
    target_entropy: float | None = None  # None: -act_dim, 2018b's heuristic (no flag)


def sac2_q_target(batch: Batch, policy: GaussianPolicy, critic_t: TwinQ, alpha: float | torch.Tensor,
                  gamma: float, eps_next: torch.Tensor) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * (min_j Q'_j(s', a') - alpha log pi(a'|s')), a' ~ pi_phi(.|s').

    The soft state value V(s') = E[Q(s', a') - alpha log pi(a'|s')] of 2018b eq. (3), estimated by one
    sample a' = tanh(mu(s') + std(s') * eps_next) and the target Q nets, as the gradient of 2018b
    eq. (6) writes it; the min over the two target nets is the clipped double-Q of the same paper.
    Only termination stops the bootstrap: a time-limit truncation is not an end of the MDP. No
    gradient ([B]).
    """
    with torch.no_grad():
        mean, log_std = policy(batch.next_obs)
        a_next, log_pi_next = squashed_sample(mean, log_std, eps_next)
        q1_t, q2_t = critic_t(batch.next_obs, a_next)
        soft_v = torch.min(q1_t, q2_t) - alpha * log_pi_next
        return batch.reward + gamma * (1.0 - batch.terminated) * soft_v


def sac2_policy_loss(policy: GaussianPolicy, critic: TwinQ, obs: torch.Tensor, eps: torch.Tensor,
                     alpha: float | torch.Tensor, ref_mean: torch.Tensor | None, beta: float,
                     distance: str = "sum") -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """E_s[alpha log pi(a|s) - min_j Q_j(s, a)] (2018b eq. (7), reparameterised as its eq. (9)) plus
    the paper's eq. (18) IPE term 1{i != b} (beta/2) ||tanh(mu^i(s)) - tanh(mu^b(s))||^2.

    a = tanh(mu + std * eps). `alpha` is a constant here (pass it detached). `ref_mean` =
    tanh(mu^b(s)) for a non-best learner, None for the best one. Returns the loss, the mean distance
    (None for the best) and log pi(a|s) of the sample ([B]), which the temperature loss reuses.
    """
    mean, log_pi, q_min = _sample_min_q(policy, critic, obs, eps)
    loss = (alpha * log_pi - q_min).mean()
    dist = None
    if ref_mean is not None:
        dist = policy_distance(torch.tanh(mean), ref_mean, distance).mean()
        loss = loss + beta * dist  # beta * 1/2 ||.||^2 = (beta/2) ||.||^2, the paper's eq. (18) term
    return loss, dist, log_pi


def sac2_alpha_loss(log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """E[-log alpha * (log pi(a|s) + H-bar)], a ~ pi(.|s): 2018b eq. (18), written in log alpha.

    The gradient in log alpha is -(E[log pi] + H-bar) = E-entropy - H-bar with the entropy estimated
    as -E[log pi]: descending it raises alpha while the entropy is below the target H-bar and lowers it
    while above. log pi is a constant here (detached): this loss trains the temperature only.
    Parameterising by log alpha keeps alpha > 0 (as the 2018b code does).
    """
    return -(log_alpha * (log_pi.detach() + target_entropy)).mean()


class SAC2(_PolicySide):
    """One learner's later-SAC networks (Haarnoja et al. 2018b): the policy, twin Q nets and their
    Polyak targets, the temperature, the optimisers and the IPE reference policy pi^b."""

    STATE = ("policy", "critic", "critic_t", "ref", "log_alpha", "policy_opt", "critic_opt", "alpha_opt", "gen",
             "updates", "policy_steps")

    def __init__(self, obs_dim: int, act_dim: int, params: SAC2Params, init_seed: int, noise_seed: int,
                 device: str | torch.device = "cpu"):
        self.p = params
        self.act_dim = act_dim
        self.device = torch.device(device)
        # The heuristic target of 2018b: -dim(A).
        self.target_entropy = float(-act_dim if params.target_entropy is None else params.target_entropy)
        # Algorithm 2, line 1: every learner starts from the same phi and theta_j, from the run seed.
        with torch.random.fork_rng(devices=[]):  # leave the process's global generator alone
            torch.manual_seed(init_seed)
            self.policy = GaussianPolicy(obs_dim, act_dim, params.hidden).to(self.device)
            self.critic = twin_q(obs_dim, act_dim, params.hidden, params.batched_critic).to(self.device)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        # The reference pi^b: phi^b of the latest guide (guide 0: the common initialisation).
        self.ref = copy.deepcopy(self.policy).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(params.init_alpha), device=self.device, requires_grad=True)
        self.policy_opt = adam(self.policy.parameters(), params.lr)
        self.critic_opt = adam(self.critic.parameters(), params.lr)
        self.alpha_opt = adam([self.log_alpha], params.lr)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(noise_seed)
        self.updates = 0
        self.policy_steps = 0  # changes whenever phi does
        self._policy_params = list(self.policy.parameters())
        self._q_alpha_params = [*self.critic.parameters(), self.log_alpha]
        self._online: list[torch.Tensor] = list(self.critic.parameters())
        self._target: list[torch.Tensor] = list(self.critic_t.parameters())

    @property
    def alpha(self) -> torch.Tensor:
        """The temperature exp(log alpha), detached (0-d)."""
        return self.log_alpha.detach().exp()

    def update(self, batch: Batch, beta: float, guided: bool) -> dict[str, torch.Tensor]:
        """One gradient step of the Q, policy and temperature losses on one mini-batch, then the Polyak
        step of the target Q nets. `guided`: i != b, add the IPE term with pi^b's mean action.

        All three losses are computed from the parameters (alpha included) as they are at the start
        of the update, as in the 2018b implementation, where one session run evaluates them together.
        The noise is drawn as eps' for a' ~ pi(.|s') first, then eps for a ~ pi(.|s), whose one
        sample serves both the policy and the temperature loss. Returns the losses and the alpha they
        used as detached 0-d tensors, not floats: reading a value would make every update wait for the
        device.
        """
        self.updates += 1
        obs = batch.obs
        shape = (obs.shape[0], self.act_dim)
        eps_next = torch.randn(shape, generator=self.gen, dtype=obs.dtype, device=obs.device)
        eps = torch.randn(shape, generator=self.gen, dtype=obs.dtype, device=obs.device)
        alpha = self.alpha
        y = sac2_q_target(batch, self.policy, self.critic_t, alpha, self.p.gamma, eps_next)
        q_loss = sac_q_loss(self.critic, batch, y)
        ref_mean = None
        if guided:
            with torch.no_grad():
                ref_mean = self.ref.mean_action(obs)
        policy_loss, dist, log_pi = sac2_policy_loss(self.policy, self.critic, obs, eps, alpha, ref_mean, beta,
                                                     self.p.distance)
        alpha_loss = sac2_alpha_loss(self.log_alpha, log_pi, self.target_entropy)
        self.critic_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        self.policy_opt.zero_grad(set_to_none=True)
        # The Q loss depends on theta only (y is a constant) and the temperature loss on log alpha
        # only (log pi detached): one backward for both.
        (q_loss + alpha_loss).backward(inputs=self._q_alpha_params)
        # Gradients for phi only: Q is a fixed function in 2018b eq. (7), so its weights get none.
        policy_loss.backward(inputs=self._policy_params)
        self.critic_opt.step()
        self.alpha_opt.step()
        self.policy_opt.step()
        self.policy_steps += 1
        with torch.no_grad():  # theta-bar <- (1 - tau) theta-bar + tau theta
            torch._foreach_lerp_(self._target, self._online, self.p.tau)
        out = {"loss/q": q_loss.detach(), "loss/policy": policy_loss.detach(), "loss/alpha": alpha_loss.detach(),
               "alpha": alpha}
        if dist is not None:
            out["ipe/distance"] = dist.detach()
        return out


def _module_device(module: nn.Module) -> torch.device:
    return next(module.parameters()).device


def explore_action(policy: GaussianPolicy, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Acting (Algorithm 2, line 9): a ~ pi(.|s) for one state, tanh(mean + std * eps) with
    eps = rng.standard_normal(act_dim). float32 numpy [act_dim] in [-1, 1].

    The noise comes from the numpy generator, not torch's: this runs in the env child process too,
    with its own seeded stream.
    """
    with torch.inference_mode():
        mean, log_std = policy(torch.as_tensor(obs, dtype=torch.float32, device=_module_device(policy)))
        m, s = mean.cpu().numpy(), np.exp(log_std.cpu().numpy())
    eps = rng.standard_normal(m.shape[-1])
    return np.tanh(m + s * eps).astype(np.float32)


def greedy_action(policy: GaussianPolicy, obs: np.ndarray) -> np.ndarray:
    """Evaluation: tanh(mean(s)), float32 numpy [act_dim]."""
    with torch.inference_mode():
        a = policy.mean_action(torch.as_tensor(obs, dtype=torch.float32, device=_module_device(policy)))
    return a.cpu().numpy().astype(np.float32)


def from_config(cfg: RunConfig, dims: EnvDims, device: torch.device, noise_seed: int) -> SAC | SAC2:
    """Learner i's SAC as the run's flags define it: the paper's (--sac-variant v1) or the later one (v2)."""
    if cfg.sac_variant == "v2":
        return SAC2(dims.obs_dim, dims.act_dim, SAC2Params(hidden=tuple(cfg.hidden), lr=cfg.lr, gamma=cfg.gamma,
                                                           tau=cfg.tau, distance=cfg.distance),
                    init_seed=cfg.seed, noise_seed=noise_seed, device=device)
    return SAC(dims.obs_dim, dims.act_dim, SACParams(hidden=tuple(cfg.hidden), lr=cfg.lr, gamma=cfg.gamma, tau=cfg.tau,
                                                     reward_scale=cfg.sac_reward_scale, distance=cfg.distance),
               init_seed=cfg.seed, noise_seed=noise_seed, device=device)
