"""What a run leaves in its folder, written as it happens: curve.csv, periods.jsonl and TensorBoard.

Each row is appended, flushed and synced as soon as it is known, so a chief that is killed after
hours leaves the curve and the periods up to its last evaluation and period. The same values, and
every learner's training statistics, go to a TensorBoard event file in the run folder
(`tensorboard --logdir runs` shows every run, live); its x-axis is environment steps.
"""

from __future__ import annotations

import collections
import csv
import json
import os
import time
from pathlib import Path
from typing import IO, Any

HISTORY = 60  # curve rows and betas the chief's status carries for the watcher's charts


def _sync(f: IO[str]) -> None:
    f.flush()
    os.fsync(f.fileno())


class Scalars:
    """TensorBoard scalars with tensorboard's own event-file writer (the one SummaryWriter wraps, the same
    files): the chief trains nothing and does not load torch (bench/NOTES.md, section 15)."""

    def __init__(self, folder: Path, flush_secs: float = 5.0, purge_step: int | None = None):
        """`purge_step`: a resumed run's first step. TensorBoard's readers drop the events an earlier
        writer of this folder wrote from that step on (the steps a restarted chief goes through again),
        as SummaryWriter(purge_step=...) has them do."""
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = Event, Summary
        self._writer = EventFileWriter(str(folder), max_queue_size=10, flush_secs=flush_secs)
        if purge_step is not None:
            self._writer.add_event(Event(step=purge_step, file_version="brain.Event:2"))
            self._writer.add_event(Event(step=purge_step, session_log=SessionLog(status=SessionLog.START)))

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        summary = self._summary(value=[self._summary.Value(tag=tag, simple_value=float(value))])
        self._writer.add_event(self._event(wall_time=time.time(), step=int(step), summary=summary))

    def close(self) -> None:
        self._writer.close()


class RunRecords:
    """curve.csv (index, env_steps, max_return, learner0..N-1), periods.jsonl (one JSON row a period)
    and the TensorBoard scalars."""

    def __init__(self, folder: Path, learners: int, resume_at: int | None = None, tracker: Any = None):
        """`resume_at`: a chief restored from its checkpoint at that many environment steps appends to the
        files as they are (TensorBoard drops what an earlier chief wrote from that step on). `tracker`:
        where the scalars go too (chief/tracking.py: W&B), with the policies at the end."""
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.learners = learners
        self.tb = Scalars(folder, purge_step=resume_at)
        self.tracker = tracker
        fresh = resume_at is None or not (folder / "curve.csv").is_file()
        self._curve = open(folder / "curve.csv", "w" if fresh else "a", newline="")
        self._csv = csv.writer(self._curve)
        if fresh:
            self._csv.writerow(["index", "env_steps", "max_return"] + [f"learner{i}" for i in range(learners)])
            _sync(self._curve)
        self._periods = open(folder / "periods.jsonl", "w" if resume_at is None else "a")
        # The last HISTORY curve points [env_steps, max, mean] and betas (the chief's status carries them).
        self.recent_curve: collections.deque[list[float]] = collections.deque(maxlen=HISTORY)
        self.recent_betas: collections.deque[float] = collections.deque(maxlen=HISTORY)
        if not fresh:
            self._recall(folder)

    def _recall(self, folder: Path) -> None:
        """A resumed chief's history: the tails of the files it appends to (a torn last line is skipped)."""
        with open(folder / "curve.csv", newline="") as f:
            for row in list(csv.reader(f))[1:][-HISTORY:]:
                try:
                    returns = [float(x) for x in row[3:] if x != ""]
                    self.recent_curve.append([float(row[1]), float(row[2]), sum(returns) / max(len(returns), 1)])
                except (IndexError, ValueError):
                    continue
        path = folder / "periods.jsonl"
        for line in (path.read_text().splitlines() if path.is_file() else [])[-HISTORY:]:
            try:
                self.recent_betas.append(float(json.loads(line)["beta"]))
            except (ValueError, KeyError, TypeError):
                continue

    def _scalar(self, tag: str, value: float, step: int) -> None:
        self.tb.add_scalar(tag, value, step)
        if self.tracker is not None:
            self.tracker.add_scalar(tag, value, step)

    def policies(self, folder: Path) -> None:
        """The run's saved policies, once they are final: to the tracker, if any (TensorBoard has no place
        for them; they stay in the run folder)."""
        if self.tracker is not None:
            self.tracker.policies(folder)

    def curve_row(self, index: int, env_steps: int, returns: dict[int, float]) -> None:
        """One evaluation instant (section 4.2): the max over learners of their 10-episode means."""
        self._csv.writerow([index, env_steps, max(returns.values())]
                           + [returns[i] if i in returns else "" for i in range(self.learners)])
        _sync(self._curve)
        mean = sum(returns.values()) / len(returns)
        self.recent_curve.append([float(env_steps), float(max(returns.values())), float(mean)])
        self._scalar("eval/max_return", max(returns.values()), env_steps)
        self._scalar("eval/mean_return", mean, env_steps)
        for i, r in returns.items():
            self._scalar(f"eval/learner{i}", r, env_steps)

    def end(self, record: dict) -> None:
        """end.json: how the run ended (its exit code, steps against the budget, transitions D lost)."""
        path = self.folder / "end.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        os.replace(tmp, path)

    def period_row(self, row: dict) -> None:
        """One period step: beta, b, D_best, D_change of eq. (2)-(3) and each learner's mean reward."""
        self._periods.write(json.dumps(row) + "\n")
        _sync(self._periods)
        if row.get("beta") is not None:
            self.recent_betas.append(float(row["beta"]))
        step = row["env_steps"]
        for key in ("beta", "best", "d_best", "d_change"):
            if row.get(key) is not None:
                self._scalar(f"guide/{key}", row[key], step)
        for i, r in row.get("mean_rewards", {}).items():
            if r is not None:
                self._scalar(f"reward/learner{i}", r, step)

    def train_stats(self, learner: int, means: dict[str, float], updates_per_s: float, env_steps: int) -> None:
        """A learner's means over its last period's updates (losses, Q, the IPE term, SAC's alpha)."""
        for key, value in means.items():
            self._scalar(f"learner{learner}/{key}", value, env_steps)
        self._scalar(f"learner{learner}/updates_per_s", updates_per_s, env_steps)

    def close(self) -> None:
        self.tb.close()
        if self.tracker is not None:
            self.tracker.close()
        self._curve.close()
        self._periods.close()
