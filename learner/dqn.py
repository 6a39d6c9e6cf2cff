"""IPE-DQN: DQN with the IPE Q-function term, Algorithm 3 and eq. (19) of the paper (Appendix E).

Each learner i has its own Q-function theta^i and target (theta^i)'. The parameters shared with the
chief as the best learner's are theta itself (the paper's theta^b takes the place of phi^b in eq. (1)
and (3)), and the distance between two learners is D(Q, Q~) = KL(softmax Q(s,.) || softmax Q~(s,.)).
As in learner/td3.py the transport is nowhere in here: `DQN.update` takes one mini-batch of tensors.
Discrete actions travel as their index stored in a float32 vector of length 1 (the replay buffer's
action format), turned back into an index with `.long()`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from learner.envs import EnvDims
    from proto import RunConfig

from learner.nets import Batch, Checkpointed, adam, mlp

# The run's DQN defaults (batch size, f, T_initial, the epsilon schedule, capacity) are in
# proto/config.py PRESETS (algo="dqn"), with where each comes from; the paper gives none for DQN.


@dataclass
class DQNParams:
    """DQN's settings; a run's come from its flags (from_config; defaults: proto/config.py)."""

    hidden: tuple[int, ...]
    lr: float
    gamma: float
    target_update: int  # d: (theta^i)' <- theta^i every d time steps (Algorithm 3, lines 24-26)
    train_freq: int = 1  # f: an update on every f-th opportunity (Algorithm 3, lines 17-21)
    loss: str = "mse"  # "mse": 1/2 (Q - y)^2 as eq. (19) prints it; "huber": smooth L1 (SB3's choice; no flag)


class QNet(nn.Module):
    """Q_theta(s, .): ReLU hidden layers, one linear output per action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def double_dqn_target(batch: Batch, q: nn.Module, q_t: nn.Module, gamma: float) -> torch.Tensor:
    """y = r + gamma (1 - terminated) Q_theta'(s', argmax_a Q_theta(s', a)), no grad, [B].

    The y of eq. (19): the online network theta^i picks the action, the target (theta^i)' values it
    (double DQN). Only termination stops the bootstrap: a time-limit truncation is not an end of the MDP.
    """
    with torch.no_grad():
        a_next = q(batch.next_obs).argmax(dim=-1, keepdim=True)
        q_next = q_t(batch.next_obs).gather(-1, a_next).squeeze(-1)
        return batch.reward + gamma * (1.0 - batch.terminated) * q_next


def q_kl(q_logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
    """KL(softmax Q^i(s,.) || softmax Q^b(s,.)) per state, [B]: the distance D of Appendix E.

    sum_a p(a) (log p(a) - log p~(a)) with both logs from log_softmax, which never forms exp(Q) and
    so stays finite however large the Q values grow.
    """
    logp = F.log_softmax(q_logits, dim=-1)
    logp_ref = F.log_softmax(ref_logits, dim=-1)
    return (logp.exp() * (logp - logp_ref)).sum(dim=-1)


def ipe_dqn_loss(q: nn.Module, batch: Batch, y: torch.Tensor, ref_q_values: torch.Tensor | None,
                 beta: float, loss: str = "mse") -> tuple[torch.Tensor, torch.Tensor | None]:
    """Eq. (19): E[1/2 (Q(s,a) - y)^2 + 1{i != b} beta KL(softmax Q^i(s,.) || softmax Q^b(s,.))].

    `ref_q_values` = Q^b(s,.) ([B, n_actions], no grad) for a non-best learner, None for the best one
    (the term is absent). loss "huber" replaces 1/2 (Q - y)^2 by the smooth L1 loss (quadratic within
    |Q - y| < 1, where it equals 1/2 (Q - y)^2, linear outside). Returns the loss and the mean KL
    (None for the best learner).
    """
    q_all = q(batch.obs)
    q_sa = q_all.gather(-1, batch.action.long()).squeeze(-1)
    if loss == "mse":
        out = 0.5 * (q_sa - y).pow(2).mean()
    elif loss == "huber":
        out = F.smooth_l1_loss(q_sa, y)
    else:
        raise ValueError(f"unknown DQN loss {loss!r} (mse or huber)")
    kl = None
    if ref_q_values is not None:
        kl = q_kl(q_all, ref_q_values).mean()
        out = out + beta * kl
    return out, kl


class DQN(Checkpointed):
    """One learner's Q-network, target network and optimiser, with the IPE reference Q^b."""

    STATE = ("policy", "target", "ref", "opt", "updates", "policy_steps")

    def __init__(self, obs_dim: int, n_actions: int, params: DQNParams, init_seed: int,
                 device: str | torch.device = "cpu"):
        if params.target_update < 1:
            raise ValueError(f"target_update must be >= 1 time step, got {params.target_update}")
        if params.loss not in ("mse", "huber"):
            raise ValueError(f"unknown DQN loss {params.loss!r} (mse or huber)")
        self.p = params
        self.device = torch.device(device)
        self.n_actions = n_actions
        # Algorithm 3, line 1: theta^1 = ... = theta^N, drawn from the run seed.
        with torch.random.fork_rng(devices=[]):  # leave the process's global generator alone
            torch.manual_seed(init_seed)
            self.policy = QNet(obs_dim, n_actions, params.hidden).to(self.device)
        self.target = copy.deepcopy(self.policy).requires_grad_(False)
        # The reference Q^b: theta^b of the latest guide (guide 0: the common initialisation).
        self.ref = copy.deepcopy(self.policy).requires_grad_(False)
        self.opt = adam(self.policy.parameters(), params.lr)
        self.updates = 0
        self.policy_steps = 0  # changes whenever theta does
        self._online = list(self.policy.parameters())
        self._target = list(self.target.parameters())

    def update(self, batch: Batch, beta: float, guided: bool) -> dict[str, torch.Tensor]:
        """One gradient step of eq. (19) (Algorithm 3, line 20). `guided`: i != b, add the KL term.

        Returns the losses as 0-d tensors, not floats (reading a value would make every update wait
        for the device): "loss/q", the whole loss of eq. (19), and for a guided update "ipe/distance",
        its mean KL (the D of Appendix E).
        """
        self.updates += 1
        y = double_dqn_target(batch, self.policy, self.target, self.p.gamma)
        ref_q = None
        if guided:
            with torch.no_grad():
                ref_q = self.ref(batch.obs)
        loss, kl = ipe_dqn_loss(self.policy, batch, y, ref_q, beta, self.p.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.policy_steps += 1
        out = {"loss/q": loss.detach()}
        if kl is not None:
            out["ipe/distance"] = kl.detach()
        return out

    def updates_at(self, t: int, n: int) -> int:
        """Every f-th of the run's update opportunities (module function updates_at)."""
        return updates_at(t, n, self.p.train_freq)

    @torch.no_grad()
    def end_of_step(self, t: int) -> None:
        """Algorithm 3, lines 24-26: (theta^i)' <- theta^i when t = 0 mod d, after time step t's updates."""
        if t % self.p.target_update == 0:
            for tp, p in zip(self._target, self._online, strict=True):
                tp.copy_(p)

    @torch.no_grad()
    def distance_to_ref(self, obs: torch.Tensor) -> float:
        """E_{s~D}[KL(softmax Q^i(s,.) || softmax Q^b(s,.))] over the given states: the report of eq. (3)."""
        obs = obs.to(self.device)
        return q_kl(self.policy(obs), self.ref(obs)).mean().item()

    def policy_params(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()}

    def set_reference(self, params: dict[str, torch.Tensor]) -> None:
        self.ref.load_state_dict(params)

    def load_policy(self, params: dict[str, torch.Tensor], reset_optimizer: bool = True) -> None:
        """theta <- params and (theta)' <- params: the reloading method, or a learner joining late.

        The target is loaded too, so that y of eq. (19) is the loaded learner's own. A fresh
        optimiser drops Adam moments that belong to the replaced parameters.
        """
        self.policy.load_state_dict(params)
        self.target.load_state_dict(params)
        if reset_optimizer:
            self.opt = adam(self.policy.parameters(), self.p.lr)
        self.policy_steps += 1


def updates_at(t: int, n: int, train_freq: int) -> int:
    """How many gradient updates time step t does (t = 1, 2, ...).

    Algorithm 3 gives each time step N update opportunities k (lines 17-22) and updates on every
    f-th (k = 0 mod f). They are counted over the whole run (opportunities (t-1)N+1 .. tN), not
    restarting at each step: with N < f a per-step count would never update, while the text says the
    learner 'updates theta^i every f timesteps'. So on average N / f updates per time step; N = 1,
    f = 4: one update every 4th time step.
    """
    return (t * n) // train_freq - ((t - 1) * n) // train_freq


def epsilon_at(t: int, start: float, end: float, decay_steps: int) -> float:
    """Epsilon of Algorithm 3, line 9 after t time steps of the schedule: linear from `start` (t = 0)
    to `end` (t = decay_steps), then constant `end`.

    The paper gives no schedule; this is SB3's and CleanRL's. They count t from the start of the run;
    counting it from T_initial instead (the first epsilon-greedy step) changed little on CartPole-v1.
    """
    if decay_steps <= 0 or t >= decay_steps:
        return end
    return start + (end - start) * max(t, 0) / decay_steps


def _q_row(qnet: QNet, obs: np.ndarray) -> torch.Tensor:
    device = next(qnet.parameters()).device
    x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device).reshape(1, -1)
    return qnet(x)[0]


def explore_action(qnet: QNet, obs: np.ndarray, rng: np.random.Generator, epsilon: float,
                   n_actions: int) -> np.ndarray:
    """Algorithm 3, line 9: argmax_a Q(s, a) w.p. 1 - epsilon, else a uniform action drawn with `rng`.

    Returns the index as a float32 array of shape [1] (the replay buffer's action format). One
    rng.random() per call, and rng.integers only when exploring, whatever epsilon is: a second
    process with the same seed and the same Q-network takes the same actions.
    """
    if rng.random() < epsilon:
        return np.array([rng.integers(n_actions)], dtype=np.float32)
    with torch.inference_mode():
        a = int(_q_row(qnet, obs).argmax().item())
    return np.array([a], dtype=np.float32)


def greedy_action(qnet: QNet, obs: np.ndarray) -> np.ndarray:
    """Evaluation: argmax_a Q(s, a), as a float32 array of shape [1]."""
    with torch.inference_mode():
        a = int(_q_row(qnet, obs).argmax().item())
    return np.array([a], dtype=np.float32)


def from_config(cfg: RunConfig, dims: EnvDims, device: torch.device, noise_seed: int) -> DQN:
    """Learner i's DQN as the run's flags define it (it draws no noise in its update: no noise seed)."""
    params = DQNParams(hidden=tuple(cfg.hidden), lr=cfg.lr, gamma=cfg.gamma, target_update=cfg.target_update,
                       train_freq=cfg.train_freq)
    return DQN(dims.obs_dim, dims.n_actions, params, init_seed=cfg.seed, device=device)
