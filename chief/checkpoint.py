"""The chief's checkpoint: what its core's parts say they need (chief/core.py state_dict: the period
step's state with the current guide and phi^b, what it knows of each learner, the run's clock;
docs/design.md, "Checkpoints").

The curve's rows are not in it: curve.csv is written row by row and synced, and a restored chief
takes its rows as written; the evaluation results held for rows not written yet are (Curve.state_dict).
periods.jsonl is cut back to the checkpoint's period, whose successors the restored chief takes again.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import TYPE_CHECKING

from proto import RunConfig, checkpoint

if TYPE_CHECKING:
    from chief.core import ChiefCore


def folder_of(cfg: RunConfig) -> Path:
    return cfg.run_path() / "checkpoints" / "chief"


def save(cfg: RunConfig, core: ChiefCore) -> Path:
    state = core.state_dict()
    return checkpoint.save(folder_of(cfg), {"state.json": lambda f: f.write(json.dumps(state).encode())},
                           {"role": "chief", "period": core.periods.period, "env_steps": core.learners.env_steps()},
                           cfg.digest())


def peek(cfg: RunConfig) -> dict | None:
    """The marker of the run's complete chief checkpoint (checked), or None if there is none."""
    folder = checkpoint.find(folder_of(cfg))
    return checkpoint.load_marker(folder, cfg.digest()) if folder is not None else None


def restore(cfg: RunConfig, core: ChiefCore) -> bool:
    """The chief's latest complete checkpoint into its core; False if there is none."""
    folder = checkpoint.find(folder_of(cfg))
    if folder is None:
        return False
    checkpoint.load_marker(folder, cfg.digest())
    core.load_state_dict(json.loads((folder / "state.json").read_text()))
    return True


def cut_periods(path: Path, period: int) -> None:
    """periods.jsonl without the rows after `period` (the restored chief takes those periods again)."""
    if not path.is_file():
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["period"] <= period]
    checkpoint.write_file(path, lambda f: f.write("".join(line + "\n" for line in keep).encode()))


def curve_rows(path: Path) -> list[list[str]]:
    """The data rows of curve.csv as written (the header left out)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.reader(f))[1:]
