"""How hard the IPE term pulls against the Q term, at a TD3 run's learner checkpoints.

    python -m experiments pull RUN_FOLDER [--states 2000]

Eq. (6) gives every learner but the best one the policy loss E_s[-Q_theta1(s, pi(s))] +
beta * E_s[D(pi(s), pi^b(s))]. Whether the guidance shapes the learners depends on how the two terms'
gradients compare, which neither beta nor D alone tells: Q's gradient in the action grows with the
scale of the returns. For each learner this takes the latest complete checkpoint (its phi, its
Q_theta1, its pi^b and the beta of the guide it had applied) and states drawn from the replay
server's latest snapshot, and prints:

- the norm over phi's parameters of the gradient of each term, and their ratio (pull / Q): near 0 the
  learner follows its own critic alone, near 1 and above the pull moves phi as much as Q does;
- in action space, the median over states of |dQ_theta1/da| at a = pi(s) and of the pull's own
  |beta * dD/da| (beta * |pi(s) - pi^b(s)| for eq. (4) as printed).

The best learner's term is absent (Algorithm 1, line 20): its row says "best". Only the checkpoints
are read; a run that is still going on is left alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from chief.methods import METHODS
from experiments.grid import GridError


@dataclass(frozen=True)
class Pull:
    """The two terms of eq. (6) for one learner on a batch of states."""

    q: float  # mean Q_theta1(s, pi(s))
    distance: float  # mean D(pi(s), pi^b(s)), eq. (4)
    grad_q: float  # |grad_phi -mean Q_theta1(s, pi(s))|
    grad_pull: float  # |grad_phi beta * mean D|
    dq_da: float  # median over states of |dQ_theta1/da| at a = pi(s)
    dpull_da: float  # median over states of |beta * dD/da| at a = pi(s)

    @property
    def ratio(self) -> float:
        return self.grad_pull / self.grad_q if self.grad_q > 0 else float("nan")


def _norm(grads: tuple[torch.Tensor, ...]) -> float:
    return float(torch.linalg.vector_norm(torch.cat([g.double().flatten() for g in grads])))


def measure(actor: torch.nn.Module, q1, ref: torch.nn.Module, obs: torch.Tensor, beta: float,
            distance: str = "sum") -> Pull:
    """The terms of eq. (6) for policy `actor` with critic `q1(obs, action)` and reference pi^b `ref`."""
    from learner.nets import policy_distance

    params = list(actor.parameters())
    a = actor(obs)
    q = q1(obs, a)
    with torch.no_grad():
        a_ref = ref(obs)
    d = policy_distance(a, a_ref, distance)
    grad_q = torch.autograd.grad(-q.mean(), params, retain_graph=True)
    grad_d = torch.autograd.grad(beta * d.mean(), params)
    a_free = a.detach().requires_grad_(True)
    dq_da = torch.autograd.grad(q1(obs, a_free).sum(), a_free)[0].norm(dim=-1)
    dd_da = torch.autograd.grad(beta * policy_distance(a_free, a_ref, distance).sum(), a_free)[0].norm(dim=-1)
    return Pull(q=float(q.detach().mean()), distance=float(d.detach().mean()), grad_q=_norm(grad_q),
                grad_pull=_norm(grad_d), dq_da=float(dq_da.median()), dpull_da=float(dd_da.median()))


def replay_states(run: Path, n: int, seed: int = 0) -> tuple[torch.Tensor, int]:
    """`n` observations drawn uniformly (with a fixed seed) from the replay server's latest snapshot, and
    the run's action dimension."""
    from proto import checkpoint
    from replay import snapshot

    folder = checkpoint.find(run / "checkpoints" / "replay")
    if folder is None:
        raise GridError(f"{run} has no complete replay snapshot (checkpoints/replay)")
    state, flat = snapshot.read(folder)
    if not state["size"]:
        raise GridError(f"the replay snapshot in {folder} is empty")
    rows = flat.reshape(state["size"], state["width"])
    idx = np.random.default_rng(seed).integers(0, state["size"], n)
    return torch.from_numpy(np.ascontiguousarray(rows[idx, :state["obs_dim"]])), int(state["act_dim"])


def learner_rows(run: Path, n_states: int) -> list[tuple[int, int, float, bool, Pull]]:
    """(learner, t, beta, is best, Pull) for every learner with a complete checkpoint in `run`."""
    from learner.td3 import TD3, params_of
    from proto import Guide, RunConfig, checkpoint

    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise GridError(f"{run} is not a run folder (no config.json)")
    values = json.loads(cfg_path.read_text())
    if values.get("algo") != "td3" or not (values.get("method") in METHODS and METHODS[values["method"]].adapts_beta):
        raise GridError(f"{run} is a {values.get('algo')}/{values.get('method')} run; this reads IPE-TD3 runs")
    cfg = RunConfig.from_dict(values)
    obs, act_dim = replay_states(run, n_states)
    out = []
    for i in range(cfg.learners):
        folder = checkpoint.find(run / "checkpoints" / f"learner{i}")
        if folder is None:
            continue
        state = torch.load(folder / "state.pt", weights_only=False, map_location="cpu")
        algo_state = state["algorithm"]
        batched = not any(k.startswith("q1.") for k in algo_state["critic"])  # runs before the batched critic
        p = dataclasses.replace(params_of(cfg), batched_critic=batched)
        algo = TD3(obs.shape[1], act_dim, p, init_seed=0, noise_seed=0)
        for name in ("actor", "critic", "ref"):
            getattr(algo, name).load_state_dict(algo_state[name])
        guide = Guide.decode(state["guide"]) if state["guide"] is not None else None
        beta = guide.beta if guide is not None else cfg.beta_init
        best = guide is not None and guide.best == i
        out.append((i, int(state["t"]), beta, best,
                    measure(algo.actor, algo.critic.first, algo.ref, obs, beta, p.distance)))
    if not out:
        raise GridError(f"{run} has no complete learner checkpoint (checkpoints/learner<i>)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments pull", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="an IPE-TD3 run folder with checkpoints")
    ap.add_argument("--states", type=int, default=2000, help="states drawn from the replay snapshot (default 2000)")
    args = ap.parse_args(argv)
    try:
        if args.states < 1:
            raise GridError("--states must be at least 1")
        rows = learner_rows(args.run, args.states)
    except GridError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("| learner | t | beta | mean Q1 | mean D | pull / Q (grad phi) | median dQ1/da | median beta dD/da |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i, t, beta, best, p in rows:
        ratio = "best" if best else f"{p.ratio:.3g}"
        print(f"| {i} | {t} | {beta:.4g} | {p.q:.1f} | {p.distance:.3g} | {ratio} | {p.dq_da:.3g} | {p.dpull_da:.3g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
