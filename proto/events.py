"""Typed events: what a process did that a tool or a test waits on, one JSON object a line.

Each process of a run appends to `<run folder>/events/<role>.jsonl` (`learner3.jsonl`, `chief.jsonl`,
`slurm.jsonl`, ...): `{"at": unix time, "role": ..., "event": ..., **fields}`. Logs stay for people and
may be reworded; an event's name and fields are kept as they are, and docs/design.md lists them.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path


class Events:
    """The events of one process. Writing never raises: an event that cannot be written is lost, the
    process goes on (a full disk must not end a run that its checkpoints can still save)."""

    def __init__(self, folder: Path | str | None, role: str):
        self.role = role
        self.path = Path(folder) / "events" / f"{role}.jsonl" if folder is not None else None
        self._lock = threading.Lock()

    def emit(self, event: str, **fields) -> None:
        if self.path is None:
            return
        line = json.dumps({"at": round(time.time(), 3), "role": self.role, "event": event, **fields}) + "\n"
        with self._lock:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # One write of one line in append mode: lines of two processes never interleave.
                fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                try:
                    os.write(fd, line.encode())
                finally:
                    os.close(fd)
            except OSError:
                pass


def read(folder: Path | str, role: str | None = None) -> list[dict]:
    """Every event of a run folder (of `role` only, if given), in the order each process wrote them, the
    roles in name order. A line cut short by a crash is skipped."""
    d = Path(folder) / "events"
    files = [d / f"{role}.jsonl"] if role is not None else sorted(d.glob("*.jsonl"))
    out = []
    for f in files:
        try:
            text = f.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
    return out


_PROCESS = Events(None, "")


def configure(folder: Path | str | None, role: str) -> Events:
    """This process's events go to `<folder>/events/<role>.jsonl` from now on (each process's main, once)."""
    global _PROCESS
    _PROCESS = Events(folder, role)
    return _PROCESS


def emit(event: str, **fields) -> None:
    """An event of this process (`configure`d by its main; nowhere before that)."""
    _PROCESS.emit(event, **fields)


def said(log, event: str, line: str, level: int = 20, **fields) -> None:
    """One happening, told twice: to people, `line` with its {field}s filled in (`log` at `level`, INFO by
    default), and to tools, the event with its fields."""
    log.log(level, line.format(**fields))
    _PROCESS.emit(event, **fields)
