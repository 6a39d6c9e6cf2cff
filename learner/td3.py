"""TD3 with the IPE policy term: eq. (4), (5), (6) of the paper (Appendix A.1 for TD3 itself).

The transport is nowhere in here: `TD3.update` takes one mini-batch of tensors and a reference
policy. Actions live in the policy's normalised space [-1, 1]^act_dim (the learner maps env actions
in and out), so sigma, sigma~, c and the distance of eq. (4) mean the same on every env.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from learner.nets import Batch, Checkpointed, TwinQ, adam, mlp, policy_distance, twin_q

if TYPE_CHECKING:
    from learner.envs import EnvDims
    from proto import RunConfig


@dataclass
class TD3Params:
    """TD3's settings; a run's come from its flags (from_config; defaults: proto/config.py)."""

    hidden: tuple[int, ...]
    lr: float
    gamma: float
    tau: float
    policy_delay: int  # d
    target_noise: float  # sigma~
    noise_clip: float  # c
    distance: str  # "sum": eq. (4) as printed; "mean": per-dimension mean (P3S code)
    batched_critic: bool = True  # Q_theta1, Q_theta2 as one batched network (nets.TwinCritic); False: two MLPs


class Actor(nn.Module):
    """pi_phi(s): ReLU hidden layers, tanh output (section 4.1)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


def td3_target(batch: Batch, actor_t: Actor, critic_t: TwinQ, gamma: float, target_noise: float,
               noise_clip: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * min_j Q'_j(s', pi'(s') + eps), eps ~ clip(N(0, s~^2), -c, c).

    Eq. (5). Only termination stops the bootstrap: a time-limit truncation is not an end of the MDP.
    """
    with torch.no_grad():
        a_next = actor_t(batch.next_obs)
        noise = torch.randn(a_next.shape, generator=generator, dtype=a_next.dtype, device=a_next.device)
        noise = (noise * target_noise).clamp(-noise_clip, noise_clip)
        a_next = (a_next + noise).clamp(-1.0, 1.0)
        q1_t, q2_t = critic_t(batch.next_obs, a_next)
        return batch.reward + gamma * (1.0 - batch.terminated) * torch.min(q1_t, q2_t)


def ipe_policy_loss(actor: Actor, critic: TwinQ, obs: torch.Tensor, ref_action: torch.Tensor | None,
                    beta: float, distance: str = "sum") -> tuple[torch.Tensor, torch.Tensor | None]:
    """Eq. (6): E_s[-Q_theta1(s, pi(s)) + 1{i != b} (beta/2) ||pi(s) - pi^b(s)||^2].

    `ref_action` = pi^b(s) for a non-best learner, None for the best one (the term is absent).
    Returns the loss and the mean distance (None for the best learner).
    """
    a = actor(obs)
    q1 = critic.first(obs, a)  # Q_theta1 only: eq. (6) has no Q_theta2
    loss = -q1.mean()
    dist = None
    if ref_action is not None:
        dist = policy_distance(a, ref_action, distance).mean()
        loss = loss + beta * dist  # beta * 1/2 ||.||^2 = (beta/2) ||.||^2
    return loss, dist


class TD3(Checkpointed):
    """One learner's TD3 networks, targets and optimisers, with the IPE reference policy pi^b."""

    STATE = ("actor", "critic", "actor_t", "critic_t", "ref", "actor_opt", "critic_opt", "gen", "updates",
             "policy_steps")

    def __init__(self, obs_dim: int, act_dim: int, params: TD3Params, init_seed: int,
                 noise_seed: int, device: str | torch.device = "cpu"):
        self.p = params
        self.device = torch.device(device)
        # Algorithm 1, line 1: every learner starts from the same parameters, drawn from the run seed.
        with torch.random.fork_rng(devices=[]):  # leave the process's global generator alone
            torch.manual_seed(init_seed)
            self.actor = Actor(obs_dim, act_dim, params.hidden).to(self.device)
            self.critic = twin_q(obs_dim, act_dim, params.hidden, params.batched_critic).to(self.device)
        self.policy = self.actor  # the algorithm interface's name for phi (learner/algorithm.py)
        self.actor_t = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        # The reference pi^b: phi^b of the latest guide (guide 0: the common initialisation).
        self.ref = copy.deepcopy(self.actor).requires_grad_(False)
        self.actor_opt = adam(self.actor.parameters(), params.lr)
        self.critic_opt = adam(self.critic.parameters(), params.lr)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(noise_seed)
        self.updates = 0
        self.policy_steps = 0  # changes whenever phi does (bump it when loading phi from outside)
        self._actor_params = list(self.actor.parameters())
        self._online: list[torch.Tensor] = [*self._actor_params, *self.critic.parameters()]
        self._target: list[torch.Tensor] = [*self.actor_t.parameters(), *self.critic_t.parameters()]

    def update(self, batch: Batch, beta: float, guided: bool) -> dict[str, torch.Tensor]:
        """One gradient update (Algorithm 1, lines 18-23). `guided`: i != b, add the IPE term.

        Returns 0-d tensors, not floats: reading a value (.item()) would make every update wait for
        the device; the learner averages them over a period and reads them once. Keys: loss/critic
        (eq. 5), q (mean Q_theta1(s, a) of the batch), and on a policy step loss/policy (eq. 6) and,
        when guided, ipe/distance (the mean D(pi^i, pi^b) of eq. 4 inside the IPE term).
        """
        self.updates += 1
        # Critics, eq. (5): both Q nets regress onto the clipped double-Q target.
        y = td3_target(batch, self.actor_t, self.critic_t, self.p.gamma, self.p.target_noise,
                       self.p.noise_clip, self.gen)
        q1, q2 = self.critic(batch.obs, batch.action)
        critic_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        out = {"loss/critic": critic_loss.detach(), "q": q1.detach().mean()}
        # Delayed policy update, eq. (6), and soft target update, eq. (10), every d-th update.
        if self.updates % self.p.policy_delay == 0:
            ref_a = None
            if guided:
                with torch.no_grad():
                    ref_a = self.ref(batch.obs)
            actor_loss, dist = ipe_policy_loss(self.actor, self.critic, batch.obs, ref_a, beta, self.p.distance)
            self.actor_opt.zero_grad(set_to_none=True)
            # Gradients for phi only: the critic is a fixed function in eq. (6), so autograd skips
            # its weight gradients (a sixth of the policy step's matrix products).
            actor_loss.backward(inputs=self._actor_params)
            self.actor_opt.step()
            self.policy_steps += 1
            with torch.no_grad():
                torch._foreach_lerp_(self._target, self._online, self.p.tau)
            out["loss/policy"] = actor_loss.detach()
            if dist is not None:
                out["ipe/distance"] = dist.detach()
        return out

    @torch.inference_mode()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.to(self.device))

    def updates_at(self, t: int, n: int) -> int:
        """Every opportunity updates: N per time step (Algorithm 1, lines 17-24)."""
        return n

    def end_of_step(self, t: int) -> None:
        """Per-time-step work besides the updates: none for TD3."""

    def load_policy(self, params: dict[str, torch.Tensor], reset_optimizer: bool = True) -> None:
        """phi <- params, and its target phi' too (the reloading method, section 4.3; a late joiner):
        the target would otherwise pull the new policy's TD targets back towards the old one.
        `reset_optimizer`: a fresh Adam state for phi, whose moments belonged to the old parameters.
        The critics, their targets and optimiser are kept."""
        self.actor.load_state_dict(params)
        self.actor_t.load_state_dict(params)
        if reset_optimizer:
            self.actor_opt = adam(self.actor.parameters(), self.p.lr)
        self.policy_steps += 1

    @torch.no_grad()
    def distance_to_ref(self, obs: torch.Tensor) -> float:
        """E_{s~D}[D(pi^i(s), pi^b(s))] over the given states: the distance report (eq. 3)."""
        return policy_distance(self.actor(obs), self.ref(obs), self.p.distance).mean().item()

    def policy_params(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.actor.state_dict().items()}

    def set_reference(self, params: dict[str, torch.Tensor]) -> None:
        self.ref.load_state_dict(params)


def params_of(cfg: RunConfig) -> TD3Params:
    """TD3's settings from the run's flags."""
    return TD3Params(hidden=tuple(cfg.hidden), lr=cfg.lr, gamma=cfg.gamma, tau=cfg.tau,
                     policy_delay=cfg.policy_delay, target_noise=cfg.target_noise, noise_clip=cfg.noise_clip,
                     distance=cfg.distance)


def from_config(cfg: RunConfig, dims: EnvDims, device: torch.device, noise_seed: int) -> TD3:
    """Learner i's TD3 as the run's flags define it (also the benchmark's tight loop)."""
    return TD3(dims.obs_dim, dims.act_dim, params_of(cfg), init_seed=cfg.seed, noise_seed=noise_seed, device=device)
