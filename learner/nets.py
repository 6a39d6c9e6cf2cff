"""What every algorithm builds from: the mini-batch, MLPs, the twin Q critic, Adam, and the policy
distance of eq. (4) that the IPE term of TD3 and SAC measures."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn


class Batch(NamedTuple):
    """One mini-batch from D; actions already normalised to [-1, 1]."""

    obs: torch.Tensor  # [B, obs_dim]
    action: torch.Tensor  # [B, act_dim]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, obs_dim]
    terminated: torch.Tensor  # [B], 1.0 where the episode ended by termination (not truncation)


def mlp(inp: int, hidden: tuple[int, ...], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(inp, h), nn.ReLU()]
        inp = h
    layers.append(nn.Linear(inp, out))
    return nn.Sequential(*layers)


class Critic(nn.Module):
    """Q_theta1 and Q_theta2 (clipped double-Q), each ReLU hidden layers with a linear output."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, action], dim=-1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)


def policy_distance(a: torch.Tensor, b: torch.Tensor, mode: str = "sum") -> torch.Tensor:
    """Eq. (4): D(pi(s), pi~(s)) = 1/2 ||pi(s) - pi~(s)||^2, one value per state ([B]).

    mode "mean" divides by act_dim (the per-dimension mean of the official P3S code).
    """
    d = 0.5 * (a - b).pow(2).sum(dim=-1)
    return d / a.shape[-1] if mode == "mean" else d


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one kernel for every tensor: ~10% of an update here, bench/NOTES.md)."""
    return torch.optim.Adam(params, lr=lr, fused=True)
