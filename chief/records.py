"""What a run leaves in its folder, written as it happens: curve.csv and periods.jsonl.

Each row is appended, flushed and synced as soon as it is known, so a chief that is killed after
hours leaves the curve and the periods up to its last evaluation and period.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import IO


def _sync(f: IO[str]) -> None:
    f.flush()
    os.fsync(f.fileno())


class RunRecords:
    """curve.csv (index, env_steps, max_return, learner0..N-1) and periods.jsonl (one JSON row a period)."""

    def __init__(self, folder: Path, learners: int):
        folder.mkdir(parents=True, exist_ok=True)
        self.learners = learners
        self._curve = open(folder / "curve.csv", "w", newline="")
        self._csv = csv.writer(self._curve)
        self._csv.writerow(["index", "env_steps", "max_return"] + [f"learner{i}" for i in range(learners)])
        _sync(self._curve)
        self._periods = open(folder / "periods.jsonl", "w")

    def curve_row(self, index: int, env_steps: int, returns: dict[int, float]) -> None:
        """One evaluation instant (section 4.2): the max over learners of their 10-episode means."""
        self._csv.writerow([index, env_steps, max(returns.values())]
                           + [returns[i] if i in returns else "" for i in range(self.learners)])
        _sync(self._curve)

    def period_row(self, row: dict) -> None:
        self._periods.write(json.dumps(row) + "\n")
        _sync(self._periods)

    def close(self) -> None:
        self._curve.close()
        self._periods.close()
