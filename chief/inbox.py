"""What the learners tell the chief, off Zenoh's threads: the callbacks only enqueue (a bounded queue,
so a flood waits instead of growing the chief's memory), and the chief's thread decodes, checks and
hands each message to the part it is for (proto/README.md, "Validation")."""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import zenoh

from proto import DistanceReport, EpisodeReward, EvalResult, Keys, LearnerStatus, RejectCounter, TrainStats

if TYPE_CHECKING:
    from chief.server import Chief

log = logging.getLogger("chief")
INBOX_MAX = 1 << 16  # messages waiting for the chief's thread


class Inbox:
    def __init__(self, chief: Chief):
        self.chief = chief
        self.rejects = RejectCounter(log)
        self.queue: queue.Queue = queue.Queue(maxsize=INBOX_MAX)

    def subscribe(self, session: zenoh.Session, keys: Keys) -> list[Any]:
        return [session.declare_subscriber(key("*"), self._enqueue(kind)) for kind, key in (
            (EpisodeReward, keys.episode), (DistanceReport, keys.report), (EvalResult, keys.evaluation),
            (LearnerStatus, keys.learner_status), (TrainStats, keys.train_stats))]

    def _enqueue(self, kind: type) -> Callable[[zenoh.Sample], None]:
        put = self.queue.put
        return lambda sample: put((kind, sample))

    def alive(self, i: int, up: bool) -> None:
        """A learner's liveliness token came or went (Learners' AliveSet)."""
        self.queue.put(("alive", (i, up)))

    def _ingest(self, item) -> None:
        c = self.chief
        kind, obj = item
        if kind == "alive":
            i, up = obj
            if 0 <= i < c.cfg.learners:
                if up:
                    c.learners.view[i].ever_alive = True
                log.info("learner %d %s", i, "joined" if up else "is gone (liveliness token dropped)")
            return
        key = str(obj.key_expr)
        msg = self.rejects.decode(kind, obj.payload.to_bytes(), key)
        if msg is None:
            return
        i = msg.learner
        if not 0 <= i < c.cfg.learners or Keys.last_chunk_int(key, 2) != i:
            self.rejects.reject(kind.KIND, f"learner id {i} outside the run or not its key", key)
        elif kind is EpisodeReward:
            c.learners.episode(i, msg)
        elif kind is DistanceReport:
            if c.periods.add(i, msg):
                c.learners.view[i].count(msg.incarnation, msg.env_steps, msg.t)
        elif kind is LearnerStatus:
            c.learners.status(i, msg)
        elif kind is EvalResult:
            c.curve.add(i, msg)
        elif kind is TrainStats:
            c.records.train_stats(i, msg.means, msg.updates_per_s, c.learners.steps_at(msg.t))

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
