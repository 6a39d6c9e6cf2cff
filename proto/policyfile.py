"""A trained policy as two files that need none of a run's processes, nor Zenoh.

`<stem>.safetensors` holds phi: the policy's float32 tensors under their state-dict names (what
`torch.nn.Module.load_state_dict` takes). `<stem>.json` says what it is and how to act with it:

    format        1
    env, algo, method           the run's --env, --algo, --method
    hidden                      the hidden layer sizes (--hidden)
    obs_dim, act_dim, n_actions the env's dimensions (n_actions: discrete actions, 0 for a Box)
    action_low, action_high     the Box's bounds: the policy acts in [-1, 1], the env in these (null: discrete)
    eval_return, eval_returns   the evaluation's mean return and each episode's (section 4.2: deterministic)
    eval_seed, eval_episodes    episode e of that evaluation was reset with seed eval_seed + e
    env_steps, t, learner       when and whose: the run's environment steps, the learner's time step and id
    config_digest, config       the run's identity and its configuration (RunConfig.run_fields)

`python -m learner.play` loads them; any other program can too (safetensors + json).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = 1


def write(stem: Path, params: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write `<stem>.safetensors` and `<stem>.json` (each to a temporary name, then renamed: a reader never
    sees half a file); the .safetensors path."""
    from safetensors.numpy import save_file

    stem.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in params.items()}
    st, js = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    save_file(tensors, str(st) + ".tmp", metadata={"format": str(FORMAT), "env": str(meta.get("env", ""))})
    os.replace(str(st) + ".tmp", st)
    tmp = js.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"format": FORMAT, **meta}, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, js)
    return st


def resolve(target: str | Path, run_dir: str | Path = "runs") -> Path:
    """The .safetensors file `target` names: the file itself, its .json, a run folder (its
    policies/best), or a run's name under `run_dir`. FileNotFoundError says what was looked for."""
    p = Path(target)
    candidates = [p, p.with_suffix(".safetensors"), p / "policies" / "best.safetensors",
                  Path(run_dir) / p / "policies" / "best.safetensors"]
    candidates = list(dict.fromkeys(candidates))
    for c in candidates:
        if c.suffix == ".safetensors" and c.is_file():
            return c
    raise FileNotFoundError(f"no saved policy at {target}: looked for " + ", ".join(str(c) for c in candidates))


def read(target: str | Path, run_dir: str | Path = "runs") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """phi and its description, from what `target` names (resolve)."""
    from safetensors.numpy import load_file

    st = resolve(target, run_dir)
    meta = json.loads(st.with_suffix(".json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{st.with_suffix('.json')}: policy file format {meta.get('format')!r}, expected {FORMAT}")
    return load_file(str(st)), meta
