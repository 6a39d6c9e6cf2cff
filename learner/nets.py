"""What every algorithm builds from: the mini-batch, MLPs, the twin Q critic, Adam, the policy
distance of eq. (4) that the IPE term of TD3 and SAC measures, and the state a checkpoint keeps."""

from __future__ import annotations

import copy
import inspect
from typing import Any, NamedTuple

import numpy as np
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
    """Q_theta1 and Q_theta2 (clipped double-Q), each ReLU hidden layers with a linear output: the plain
    form, two MLPs (TwinCritic computes the same in half the operations; the tests hold them equal)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, action], dim=-1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)

    def first(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q_theta1 alone (TD3's policy step, eq. 6)."""
        return self.q1(torch.cat([obs, action], dim=-1)).squeeze(-1)


class TwinCritic(nn.Module):
    """Q_theta1 and Q_theta2 as one batched network: each layer's two weight matrices stacked,
    [2, in, out], and applied with one batched product (torch.baddbmm) instead of two, so the
    critic path runs half the operations (forward and backward) of two separate MLPs.

    Initialised exactly as Critic from the same generator state (two MLPs drawn in the same order,
    then stacked), so a run's networks do not depend on the form."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        plain = Critic(obs_dim, act_dim, hidden)
        pairs = [(a, b) for a, b in zip(plain.q1, plain.q2, strict=True)
                 if isinstance(a, nn.Linear) and isinstance(b, nn.Linear)]
        # weights as [2, in, out] (x @ W), biases as [2, 1, out] (broadcast over the batch)
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([a.weight.detach().T, b.weight.detach().T]).contiguous()) for a, b in pairs)
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([a.bias.detach(), b.bias.detach()]).unsqueeze(1).contiguous()) for a, b in pairs)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, action], dim=-1)
        ws, bs = list(self.weights), list(self.biases)
        h = torch.baddbmm(bs[0], sa.expand(2, *sa.shape), ws[0])
        for w, b in zip(ws[1:-1], bs[1:-1], strict=True):
            h = torch.baddbmm(b, torch.relu(h), w)
        # The 1-wide output layer as a multiply and a sum over the hidden units: a batched product
        # with one output column is several times slower here than the same arithmetic elementwise.
        q = (torch.relu(h) * ws[-1].transpose(1, 2)).sum(-1) + bs[-1].squeeze(-1)
        return q[0], q[1]

    def first(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q_theta1 alone (TD3's policy step, eq. 6): the first slice of every layer, no Q_theta2 work."""
        h = torch.cat([obs, action], dim=-1)
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.addmm(b[0], h, w[0])
            if k < last:
                h = torch.relu(h)
        return h.squeeze(-1)

    def plain_state(self) -> dict[str, torch.Tensor]:
        """The parameters in Critic's layout (q1.0.weight, ...): to compare the two forms."""
        out = {}
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            for j, name in enumerate(("q1", "q2")):
                out[f"{name}.{2 * k}.weight"] = w[j].T.detach()
                out[f"{name}.{2 * k}.bias"] = b[j, 0].detach()
        return out


TwinQ = Critic | TwinCritic


def twin_q(obs_dim: int, act_dim: int, hidden: tuple[int, ...], batched: bool = True) -> TwinQ:
    """The twin Q critic: batched (TwinCritic, the default) or plain (Critic; the reference the
    batched form is tested against)."""
    return (TwinCritic if batched else Critic)(obs_dim, act_dim, hidden)


def policy_distance(a: torch.Tensor, b: torch.Tensor, mode: str = "sum") -> torch.Tensor:
    """Eq. (4): D(pi(s), pi~(s)) = 1/2 ||pi(s) - pi~(s)||^2, one value per state ([B]).

    mode "mean" divides by act_dim (the per-dimension mean of the official P3S code).
    """
    d = 0.5 * (a - b).pow(2).sum(dim=-1)
    return d / a.shape[-1] if mode == "mean" else d


# torch.optim keeps its methods out of torch.compile with wrappers that import torch._dynamo (and with
# it sympy) at their first call: 3 s of CPU and 70 MB at every learner's start, for a compiler this
# project never calls. Adam below calls the methods those wrappers wrap (inspect.unwrap), the same code.
_ADAM_STEP = inspect.unwrap(torch.optim.Adam.step)
_OPTIMIZER = {name: inspect.unwrap(getattr(torch.optim.Optimizer, name))
              for name in ("add_param_group", "zero_grad", "state_dict", "load_state_dict")}


class Adam(torch.optim.Adam):
    """torch.optim.Adam, the same arithmetic and the same state (tests/test_unit_adam.py: equal
    parameters and state_dict), without the import of torch._dynamo. Its step runs under no_grad, as
    torch's own wrapper runs it for a non-differentiable optimizer; hooks still apply."""

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        _OPTIMIZER["add_param_group"](self, param_group)

    def zero_grad(self, set_to_none: bool = True) -> None:
        _OPTIMIZER["zero_grad"](self, set_to_none)

    def state_dict(self) -> dict[str, Any]:
        return _OPTIMIZER["state_dict"](self)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        _OPTIMIZER["load_state_dict"](self, state_dict)

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        return _ADAM_STEP(self, closure)


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one kernel for every tensor: ~10% of an update here, bench/NOTES.md)."""
    return Adam(params, lr=lr, fused=True)


class Checkpointed:
    """An algorithm's state for its checkpoint: the parts it names in STATE (its modules, optimisers,
    generators, learnable leaf tensors and int counters), copied, since a state dict holds the live
    tensors (and an optimiser loading one would share them). Each algorithm names all of its own
    (tests/test_unit_checkpoint.py finds any it leaves out)."""

    STATE: tuple[str, ...] = ()

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in self.STATE:
            v = getattr(self, name)
            if isinstance(v, (nn.Module, torch.optim.Optimizer)):
                out[name] = copy.deepcopy(v.state_dict())
            elif isinstance(v, torch.Generator):
                out[name] = v.get_state()
            elif isinstance(v, torch.Tensor):
                out[name] = v.detach().clone()
            else:
                out[name] = int(v)
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """In place: the parameter lists the algorithm keeps (its optimisers', its targets') stay valid."""
        missing = set(self.STATE) - set(state)
        if missing:
            from proto.checkpoint import CheckpointError

            raise CheckpointError(f"the algorithm state lacks {sorted(missing)}")
        for name in self.STATE:
            v, s = getattr(self, name), state[name]
            if isinstance(v, (nn.Module, torch.optim.Optimizer)):
                v.load_state_dict(s)
            elif isinstance(v, torch.Generator):
                v.set_state(s)
            elif isinstance(v, torch.Tensor):
                with torch.no_grad():
                    v.copy_(s)
            else:
                setattr(self, name, int(s))


def torch_params(params: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """phi from a message, as tensors."""
    return {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in params.items()}


def numpy_params(algo) -> dict[str, np.ndarray]:
    """phi of an algorithm, as arrays (what travels in a message)."""
    return {k: v.numpy() for k, v in algo.policy_params().items()}
