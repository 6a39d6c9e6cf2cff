"""A learner's checkpoint: what each of its parts says it needs to go on where it was
(docs/design.md, "Checkpoints"), composed into one file.

The core gives its algorithm (every network, target, optimiser, generator and counter it names:
learner/nets.py Checkpointed), t and its acting streams; the guide in use comes as it was received;
the experience gives its episode books and the transitions no snapshot of D is known to hold; the
evaluations their counters, what was in flight and what was published last. The env copy itself is
not saved (MuJoCo's state is not part of gymnasium's interface): a restored learner starts a new
episode.
"""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from proto import Guide, checkpoint, events

if TYPE_CHECKING:
    from learner.core import LearnerCore
    from learner.evaluator import Evaluations
    from learner.experience import Experience
    from proto import LearnerConfig


def folder_of(cfg: LearnerConfig) -> Path:
    return cfg.run_path() / "checkpoints" / f"learner{cfg.id}"


def save(cfg: LearnerConfig, core: LearnerCore, experience: Experience, evals: Evaluations | None,
         incarnation: str) -> Path:
    """Learner i's checkpoint at its current time step (taken at a period end, after its guide), with the
    process that wrote it and the t it began at: the successor tells the chief whose steps it vouches for."""
    state = {
        **core.state_dict(),
        "writer": [incarnation, core.t - core.d.env_steps],
        "guide": core.guide.encode() if core.guide is not None else None,
        "experience": experience.state_dict(),
        "evaluations": evals.state_dict() if evals is not None else None,
    }
    t0 = time.monotonic()
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    out = checkpoint.save(folder_of(cfg), {"state.pt": lambda f: f.write(data)},
                          {"role": "learner", "learner": cfg.id, "t": core.t, "period": core.t // cfg.period},
                          cfg.digest())
    events.emit("checkpoint", t=core.t, seconds=round(time.monotonic() - t0, 3))
    return out


def load(cfg: LearnerConfig) -> dict | None:
    """Learner `cfg.id`'s latest complete checkpoint, checked against its config; None if there is none."""
    folder = checkpoint.find(folder_of(cfg))
    if folder is None:
        return None
    checkpoint.load_marker(folder, cfg.digest())
    state = torch.load(folder / "state.pt", weights_only=False)
    events.emit("resumed", t=int(state["t"]))
    return state


def restore(state: dict, core: LearnerCore, experience: Experience, evals: Evaluations | None) -> Guide | None:
    """Every part's state back into it; the guide it held (applied once its chief is heard), or None."""
    core.load_state_dict(state)
    experience.load_state_dict(state["experience"])
    if evals is not None and state["evaluations"] is not None:
        evals.load_state_dict(state["evaluations"])
    return Guide.decode(state["guide"]) if state["guide"] is not None else None
