"""The chief's checkpoint: the period step's state (period, beta, b, D_best, D_change, the current guide
with phi^b), what it knows of each learner (reward windows, episode counts, the environment steps of
each incarnation, its evaluations) and the run's clock (docs/design.md, "Checkpoints").

The curve is not in it: curve.csv is written row by row and synced, and a restored chief takes its
rows as written. periods.jsonl is cut back to the checkpoint's period, whose successors the restored
chief takes again.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

from chief.learners import LearnerView
from proto import Guide, LearnerStatus, RunConfig, checkpoint

if TYPE_CHECKING:
    from chief.server import Chief


def folder_of(chief: Chief) -> Path:
    return chief.cfg.run_path() / "checkpoints" / "chief"


def _view_state(v: LearnerView) -> dict:
    return {"recent": list(v.recent), "episodes": v.episodes, "last_reward": v.last_reward, "steps": v.steps,
            "sent": v.sent, "starts": v.starts, "credited": sorted(v.credited), "t": v.t, "ever_alive": v.ever_alive,
            "evals": {str(k): r for k, r in v.evals.items()},
            "status": v.status.encode().hex() if v.status is not None else None}


def save(chief: Chief) -> Path:
    p = chief.periods
    state = {
        "period": p.period, "beta": p.beta, "best": p.best, "d_best": p.d_best, "d_change": p.d_change,
        "phase": chief.phase, "run_s": chief.run_seconds(), "running": sorted(chief.running_at_save),
        "learners": {str(i): _view_state(v) for i, v in chief.learners.view.items()},
    }
    guide = p.guide.encode() if p.guide is not None else b""
    return checkpoint.save(folder_of(chief), {"state.json": lambda f: f.write(json.dumps(state).encode()),
                                              "guide.msgpack": lambda f: f.write(guide)},
                           {"role": "chief", "period": p.period, "env_steps": chief.learners.env_steps()},
                           chief.cfg.digest())


def peek(cfg: RunConfig) -> dict | None:
    """The marker of the run's complete chief checkpoint (checked), or None if there is none."""
    folder = checkpoint.find(cfg.run_path() / "checkpoints" / "chief")
    return checkpoint.load_marker(folder, cfg.digest()) if folder is not None else None


def restore(chief: Chief) -> bool:
    """Load the chief's latest complete checkpoint into `chief`; False if there is none."""
    folder = checkpoint.find(folder_of(chief))
    if folder is None:
        return False
    checkpoint.load_marker(folder, chief.cfg.digest())
    state = json.loads((folder / "state.json").read_text())
    raw = (folder / "guide.msgpack").read_bytes()
    p = chief.periods
    p.period, p.beta, p.best, p.d_best, p.d_change = (state[k] for k in ("period", "beta", "best", "d_best",
                                                                         "d_change"))
    if raw:
        p.guide = Guide.decode(raw)
        chief.restore_guide(p.guide)
    chief.phase = state["phase"]
    chief.restored_run_s = state["run_s"]
    if chief.phase == "run":  # guide 0 is out: the run goes on (learners ask for the restored guide)
        chief.t0_run = time.monotonic()
    for key, s in state["learners"].items():
        v = chief.learners.view[int(key)]
        v.recent.extend(s["recent"])
        v.episodes, v.last_reward, v.t, v.ever_alive = s["episodes"], s["last_reward"], s["t"], s["ever_alive"]
        v.steps, v.sent, v.starts = dict(s["steps"]), dict(s["sent"]), dict(s["starts"])
        v.credited = set(s.get("credited", []))
        v.evals = {int(k): r for k, r in s["evals"].items()}
        v.status = LearnerStatus.decode(bytes.fromhex(s["status"])) if s["status"] else None
    # The learners that were running: a resumed run waits for them (Periods.expected_back). A checkpoint
    # written before this was kept: every learner that ran and had not finished.
    running = state.get("running")
    if running is None:
        running = [i for i, v in chief.learners.view.items() if v.ever_alive and not v.done]
    chief.running_at_save = set(running)
    if chief.phase == "run":
        p.expect_back(chief.running_at_save)
    chief.curve.resume(curve_rows(chief.cfg.run_path() / "curve.csv"))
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
