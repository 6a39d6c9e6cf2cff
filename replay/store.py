"""D as the replay server holds it, without the wire: the buffer, what it took of each learner's steps
(so that a step sent again is dropped, not stored twice), its insert log and snapshots, and the sample
replies. replay/server.py puts it on Zenoh; experiments/serial.py uses it in one process.

The insert path takes groups of steps as decoded Transitions messages bring them: their values checked
once for the whole batch, each group's fresh rows into D and the log in one write each.
"""

from __future__ import annotations

import collections
import logging
import shutil
import time

import numpy as np

from proto import RejectCounter, RunConfig, SampleReply, SampleRequest, Transitions
from proto.codec import DecodeError
from proto.envspec import dims_of
from proto.events import said
from replay.buffer import RingBuffer
from replay.journal import Journal
from replay.journal import folder_of as journal_folder
from replay.journal import read as read_log
from replay.snapshot import Snapshots, restore

log = logging.getLogger("replay")
# What a transitions message brings: learner, incarnation, first t, rows [n, width] in D's layout, its key.
Pending = tuple[int, str, int, np.ndarray, str]


class Store:
    """D and its books. `disk`: with its insert log and snapshots, as the run's flags say (the server);
    without, D in memory only (the lock-step run)."""

    def __init__(self, cfg: RunConfig, rejects: RejectCounter, disk: bool = True):
        self.cfg, self.rejects = cfg, rejects
        # The layout of D comes from the run's env, not from the first transition that arrives.
        dims = dims_of(cfg.env)
        self.buffer = RingBuffer.of_run(cfg.capacity, cfg.seed, dims.obs_dim, dims.act_dim)
        # Per learner: (incarnation, last t) taken; what the status acknowledges and duplicates are told by.
        self.last: dict[int, tuple[str, int]] = {}
        self.duplicates = 0
        # Rows taken per (learner, incarnation) by this process, with those read back from the log (a
        # snapshot's are not split so): what the final event tells, to set beside the chief's promises.
        self.taken: collections.Counter[tuple[int, str]] = collections.Counter()
        self.sample_requests = 0
        self.batches_served = 0
        self.journal: Journal | None = None
        self.snapshots: Snapshots | None = None
        if disk:
            self._open_disk()
        self.synced: dict[int, tuple[str, int]] = dict(self.last)  # what is on disk (the log's last sync)

    def _open_disk(self) -> None:
        cfg = self.cfg
        segment = restore(cfg, self.buffer, self.last) if cfg.resume else None
        if segment is not None:
            said(log, "resumed_snapshot", "resumed D from its snapshot: {size} transitions ({inserts} inserted in all)",
                 size=self.buffer.size, inserts=self.buffer.inserts)
        self._log_meta = {"digest": cfg.digest(), "width": self.buffer.width, "records": "groups"}
        if cfg.journal:
            if cfg.resume:
                self._replay_log(segment or 0)
            else:  # a fresh run in a folder that held one: that run's log is not this run's D
                shutil.rmtree(journal_folder(cfg), ignore_errors=True)
            self.journal = Journal(journal_folder(cfg), meta=self._log_meta)
        self.snapshots = Snapshots(cfg, self.buffer, cfg.snapshot_every, self.last, self.journal)

    def _replay_log(self, first_segment: int) -> None:
        """The inserts the log holds beyond the snapshot, back into D in their order (replay/journal.py)."""
        t0 = time.monotonic()
        rec = read_log(journal_folder(self.cfg), self.buffer.width, first_segment, self._log_meta)
        self.buffer.add_rows(rec.rows)
        self.last.update(rec.last())
        self.taken.update(zip(rec.learners.tolist(), rec.incarnations, strict=True))
        if len(rec.ts) or rec.dropped:
            said(log, "resumed_log", "resumed {transitions} transitions from the insert log (segments {segments}) in "
                 "{seconds:.2f} s; dropped {dropped} cut short or corrupt", transitions=len(rec.ts),
                 segments=rec.segments, seconds=time.monotonic() - t0, dropped=rec.dropped)

    def _fresh(self, learner: int, incarnation: str, t: int, rows: np.ndarray) -> tuple[int, np.ndarray] | None:
        """Of learner's steps t, t + 1, ... those D does not hold yet (a step of the same incarnation at or
        below the last taken was sent again after a lapse), with the first one's t; taken as D's now."""
        last = self.last.get(learner)
        skip = max(0, last[1] - t + 1) if last is not None and last[0] == incarnation else 0
        if skip:
            self.duplicates += min(skip, len(rows))
            if skip >= len(rows):
                return None
            rows, t = rows[skip:], t + skip
        self.last[learner] = (incarnation, t + len(rows) - 1)
        self.taken[learner, incarnation] += len(rows)
        return t, rows

    def insert(self, groups: list[Pending]) -> None:
        """A drain's steps into D and the log in their order: the value checks run once on all their rows
        (each message's again only when that fails, to reject the bad ones alone), D takes the rows in one
        copy and the log in one write, one record a message."""
        if not groups:
            return
        whole = groups[0][3] if len(groups) == 1 else np.concatenate([g[3] for g in groups])
        rows: np.ndarray | None = whole
        try:
            Transitions.check_rows(whole)
        except DecodeError:
            good = []
            for g in groups:
                try:
                    Transitions.check_rows(g[3])
                    good.append(g)
                except DecodeError as exc:
                    self.rejects.reject(exc.kind, exc.reason, g[4])
            groups, rows = good, None
        records = []
        for learner, incarnation, t, group_rows, _ in groups:
            fresh = self._fresh(learner, incarnation, t, group_rows)
            if fresh is None or len(fresh[1]) != len(group_rows):
                rows = None  # some were sent again: D takes each message's fresh rows instead
            if fresh is not None:
                records.append((learner, fresh[0], incarnation, fresh[1]))
        if rows is not None:
            self.buffer.add_rows(rows)
        else:
            for rec in records:
                self.buffer.add_rows(rec[3])
        if self.journal is not None and records:
            self.journal.append_many(records)

    def sample(self, req: SampleRequest) -> bytearray | None:
        """The reply to `req`: its mini-batches drawn uniformly from D as it is now (None while D is empty)."""
        if self.buffer.size == 0:
            return None
        rows = np.empty((req.batches, req.batch_size, self.buffer.width), np.float32)
        self.buffer.sample_into(rows.reshape(-1, self.buffer.width))
        self.sample_requests += 1
        self.batches_served += req.batches
        reply = SampleReply(size=self.buffer.size, obs_dim=self.buffer.obs_dim or 0, rows=rows)
        return reply.encode_sized(rows.nbytes)

    def taken_by(self) -> dict[str, int]:
        """`taken` as the final event tells it: by "<learner>/<incarnation>"."""
        return {f"{i}/{inc}": n for (i, inc), n in self.taken.items()}

    def durable_of_current(self) -> dict[str, int]:
        """`durable` as the status says it: per learner, of the incarnation `incarnations` names (the last
        received). A new incarnation's first steps are not durable just because its predecessor's t
        was: until the next sync there is nothing of it on disk, and its learner must keep them."""
        return {str(i): t for i, (inc, t) in self.durable().items() if self.last.get(i, ("", -1))[0] == inc}

    def durable(self) -> dict[int, tuple[str, int]]:
        """Per learner, the last transition a crash of the server cannot lose: on disk in the log, or in
        the last complete snapshot without it."""
        if self.journal is not None:
            return self.synced
        return self.snapshots.durable() if self.snapshots is not None else {}

    def sync(self, now: float) -> None:
        if self.journal is not None and self.journal.maybe_sync(now):
            self.synced = dict(self.last)
