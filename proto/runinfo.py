"""What a run folder says of how its run ran, for the runners (experiments/runner.py, deploy/slurm.py) and
the report: the checkout's commit, the chief's end.json, and what the logs (which are not committed)
hold that a reader checks the loss and pairing claims by."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

RUN_MARKER = "complete.json"
"""A run folder's: written when its run ended with exit 0 (experiments/runner.py, deploy/slurm.py); a
grid counts the run by it (experiments/grid.py)."""


def commit_of(root: Path | None = None) -> str:
    """The checkout's commit (with "+changes" when tracked files differ from it), or "unknown"."""
    root = root or Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() + ("+changes" if dirty else "") if out.returncode == 0 else "unknown"


def run_end(folder: Path) -> dict:
    """What a run's chief wrote of its end (end.json: exit, reason, degraded, ...), or {} if nothing."""
    try:
        return json.loads((Path(folder) / "end.json").read_text())
    except (OSError, ValueError):
        return {}


def degraded_fields(folder: Path) -> dict:
    """The fields of end.json that say whether a run ended with fewer learners than it asked."""
    end = run_end(folder)
    return {"degraded": bool(end.get("degraded", False)), "learners": end.get("learners"),
            "learners_finished": end.get("learners_finished")}


def log_audit(folder: Path) -> dict:
    """What a reader needs to check a run's loss and pairing claims, kept from its events (which, like
    its logs, are not committed): the replay server's count of D at the exit ("expecting N transitions,
    have M") and each learner's phi^init digest (runs of one seed start from the same one)."""
    from proto.events import read

    replay = [f"exit requested ({e['reason']}); expecting {e['expected']} transitions, have {e['have']}"
              for e in read(folder, "replay") if e["event"] == "exit_requested"]
    phi: dict[str, list[str]] = {}
    for p in sorted((Path(folder) / "events").glob("learner*.jsonl")):
        got = [e["phi"] for e in read(folder, p.stem) if e["event"] == "phi_init"]
        if got:
            phi[p.stem.removeprefix("learner")] = got
    return {"replay_summary": replay, "phi_init": phi}
