"""A learner's checkpoint: everything it needs to go on where it was (docs/design.md, "Checkpoints").

The algorithm's state is every network, target, optimiser, random generator and learnable tensor it
holds, and its counters (`algorithm_state`): what it would take to do the same next update. Around
it: the time step, the guide in use (beta, b, t_stop, phi^b), the acting noise stream, and the
counts of episodes, transitions and evaluations. The env copy itself is not saved (MuJoCo's state
is not part of gymnasium's interface): a restored learner starts a new episode.
"""

from __future__ import annotations

import copy
import io
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from proto import checkpoint

if TYPE_CHECKING:
    from learner.agent import Learner
    from proto import LearnerConfig

COUNTERS = ("updates", "policy_steps")


def algorithm_state(algo: Any) -> dict[str, Any]:
    """Every module, optimiser, generator and leaf tensor attribute of `algo`, and its counters: a copy,
    since a state dict holds the live tensors (and an optimiser loading one would share them)."""
    out: dict[str, Any] = {}
    for name, v in vars(algo).items():
        if isinstance(v, (torch.nn.Module, torch.optim.Optimizer)):
            out[name] = copy.deepcopy(v.state_dict())
        elif isinstance(v, torch.Generator):
            out[name] = v.get_state()
        elif isinstance(v, torch.Tensor) and v.is_leaf:
            out[name] = v.detach().clone()
        elif name in COUNTERS:
            out[name] = int(v)
    return out


def restore_algorithm(algo: Any, state: dict[str, Any]) -> None:
    """Load `state` (algorithm_state of an algorithm built with the same flags) into `algo`, in place:
    the parameter lists the algorithm keeps (its optimisers', its targets') stay valid."""
    missing = {k for k, v in vars(algo).items()
               if isinstance(v, (torch.nn.Module, torch.optim.Optimizer, torch.Generator))} - set(state)
    if missing:
        raise checkpoint.CheckpointError(f"the algorithm state lacks {sorted(missing)}")
    for name, s in state.items():
        v = getattr(algo, name)
        if isinstance(v, (torch.nn.Module, torch.optim.Optimizer)):
            v.load_state_dict(s)
        elif isinstance(v, torch.Generator):
            v.set_state(s)
        elif isinstance(v, torch.Tensor):
            with torch.no_grad():
                v.copy_(s)
        else:
            setattr(algo, name, s)


def folder_of(cfg: LearnerConfig) -> Path:
    return cfg.run_path() / "checkpoints" / f"learner{cfg.id}"


def save(learner: Learner) -> Path:
    """Learner i's checkpoint at its current time step (taken at a period end, after its guide)."""
    me = learner
    g = me.guides.applied
    state = {
        "algorithm": algorithm_state(me.algo),
        "t": me.t,
        "guide": g.encode() if g is not None else None,
        "acting_rng": me.rng.bit_generator.state,
        "action_space_rng": me.env.action_space.np_random.bit_generator.state,
        "experience": {"episodes": me.experience.episodes, "last_reward": me.experience.last_reward,
                       "unsnapshotted": me.experience.unsnapshotted()},
        "evaluations": me.evals.state_dict() if me.evals is not None else None,
        "update_s": me.update_s,
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    return checkpoint.save(folder_of(me.cfg), {"state.pt": lambda f: f.write(data)},
                           {"role": "learner", "learner": me.i, "t": me.t, "period": me.t // me.cfg.period},
                           me.cfg.digest())


def load(cfg: LearnerConfig) -> dict | None:
    """Learner `cfg.id`'s latest complete checkpoint, checked against its config; None if there is none."""
    folder = checkpoint.find(folder_of(cfg))
    if folder is None:
        return None
    checkpoint.load_marker(folder, cfg.digest())
    return torch.load(folder / "state.pt", weights_only=False)


def resume(learner: Learner):
    """--resume: load learner i's latest checkpoint into it, if there is one; the guide it held (to apply
    once its chief is heard), or None. A restored learner is a new incarnation: its env steps count from
    0, and `resumed_at` tells the chief from which t its predecessors' steps run."""
    from proto import Guide

    state = load(learner.cfg)
    if state is None:
        return None
    restore(learner, state)
    learner.resumed_at = learner.t
    logging.getLogger("learner").info("resumed from its checkpoint at t = %d", learner.t)
    return Guide.decode(state["guide"]) if state["guide"] is not None else None


def restore(learner: Learner, state: dict) -> None:
    """Everything but the guide (applied once the learner hears its chief: Learner.restore)."""
    me = learner
    restore_algorithm(me.algo, state["algorithm"])
    me.t = state["t"]
    me.rng.bit_generator.state = state["acting_rng"]
    me.env.action_space.np_random.bit_generator.state = state["action_space_rng"]
    me.experience.episodes = state["experience"]["episodes"]
    me.experience.last_reward = state["experience"]["last_reward"]
    me.experience.inherit(state["experience"].get("unsnapshotted", []))  # an older checkpoint has none
    if me.evals is not None and state["evaluations"] is not None:
        me.evals.load_state_dict(state["evaluations"])
    me.update_s = state["update_s"]
