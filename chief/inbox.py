"""What the learners tell the chief, off Zenoh's threads: the callbacks only enqueue (a bounded queue,
so a flood waits instead of growing the chief's memory), and the chief's thread decodes, checks and
hands each message to the part it is for (proto/README.md, "Validation")."""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from typing import Any

import zenoh

from proto import DistanceReport, EpisodeReward, EvalResult, Keys, LearnerStatus, RejectCounter, Steps, TrainStats

log = logging.getLogger("chief")
INBOX_MAX = 1 << 16  # messages waiting for the chief's thread


class Inbox:
    def __init__(self, learners: int, handlers: dict[type, Callable[[int, Any], None]],
                 on_alive: Callable[[int, bool], None]):
        """`handlers`: for each kind of message, what takes a checked one from learner i;
        `on_alive(i, up)`: a learner's liveliness token came or went."""
        self.learners = learners
        self.handlers = handlers
        self.on_alive = on_alive
        self.rejects = RejectCounter(log)
        self.queue: queue.Queue = queue.Queue(maxsize=INBOX_MAX)

    def subscribe(self, session: zenoh.Session, keys: Keys) -> list[Any]:
        return [session.declare_subscriber(key("*"), self._enqueue(kind)) for kind, key in (
            (EpisodeReward, keys.episode), (DistanceReport, keys.report), (EvalResult, keys.evaluation),
            (LearnerStatus, keys.learner_status), (Steps, keys.steps), (TrainStats, keys.train_stats))]

    def _enqueue(self, kind: type) -> Callable[[zenoh.Sample], None]:
        put = self.queue.put
        return lambda sample: put((kind, sample))

    def alive(self, i: int, up: bool) -> None:
        """A learner's liveliness token came or went (Learners' AliveSet): handled on the chief's thread."""
        self.queue.put(("alive", (i, up)))

    def _ingest(self, item) -> None:
        kind, obj = item
        if kind == "alive":
            i, up = obj
            if 0 <= i < self.learners:
                self.on_alive(i, up)
                log.info("learner %d %s", i, "joined" if up else "is gone (liveliness token dropped)")
            return
        key = str(obj.key_expr)
        msg = self.rejects.decode(kind, obj.payload.to_bytes(), key)
        if msg is None:
            return
        i = msg.learner
        if not 0 <= i < self.learners or Keys.last_chunk_int(key, 2) != i:
            self.rejects.reject(kind.KIND, f"learner id {i} outside the run or not its key", key)
        else:
            self.handlers[kind](i, msg)

    def drain(self, timeout: float) -> None:
        """Handle what has arrived, waiting up to `timeout` s for the first message."""
        try:
            item = self.queue.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            try:
                self._ingest(item)
            except Exception:  # a message never kills the chief
                log.exception("error while handling a message")
            try:
                item = self.queue.get_nowait()
            except queue.Empty:
                return
