"""The replay-buffer server: D (replay/store.py) on the wire. It ingests every learner's transitions and
answers sample queries.

Zenoh callbacks only enqueue (a slow callback stalls the whole Zenoh session); one worker thread owns
D, so inserts and samples need no lock and keep their arrival order. The worker takes what waits in
bulk: the groups of transitions of one drain are checked, inserted and logged together, so that what a
message costs beyond its decoding is paid once per drain.
"""

from __future__ import annotations

import ctypes
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import zenoh

from proto import Control, Keys, RejectCounter, ReplayStatus, RunConfig, SampleRequest, Transitions
from proto.events import said
from proto.runtime import EXIT_FAILED, EXIT_LOST, EXIT_PEER_MISSING
from proto.transport import BLOCK, AliveSet
from replay.journal import JournalError
from replay.snapshot import Snapshots
from replay.store import Pending, Store

log = logging.getLogger("replay")
MAX_CACHED_REQUESTS = 1024  # distinct (learner, batches, batch_size) requests remembered decoded
INBOX_MAX = 1 << 16  # messages waiting for the worker thread
DRAIN_MAX = 256  # messages handled between two rounds of housekeeping (a drain takes milliseconds)
MAX_CACHED_KEYS = 4096  # transitions keys remembered with the learner id they name
# glibc malloc parameters (mallopt(3)): M_TRIM_THRESHOLD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory(trim: int = 64 << 20, mmap: int = 32 << 20) -> bool:
    """Let glibc's malloc keep freed memory for the next request instead of returning it to the kernel,
    which the next large reply would fault in again (bench/NOTES.md, section 15). Process-wide; the
    replay server owns its process. Returns whether the settings took (only glibc has them)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, trim))
    except (OSError, AttributeError):
        return False


class Inbox:
    """What Zenoh's callback threads hand the worker: a queue.SimpleQueue (C-level puts, takes and wake-up,
    no lock of ours on the way). Bounded: with `limit` waiting, a callback waits for room, which holds back
    Zenoh's delivery and so the publishers (congestion control BLOCK) instead of growing the server's
    memory without end."""

    def __init__(self, limit: int):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.limit = limit
        self._room = threading.Condition()
        self._waiting = 0  # callbacks waiting for room
        self.closed = False

    def put(self, item: tuple) -> None:
        if self._q.qsize() >= self.limit:
            with self._room:
                self._waiting += 1
                while self._q.qsize() >= self.limit and not self.closed:
                    self._room.wait(0.1)
                self._waiting -= 1
        self._q.put(item)

    def take(self, most: int, timeout: float) -> list[tuple]:
        """Up to `most` items in their order, waiting up to `timeout` s for a first one (one taker)."""
        q = self._q
        try:
            taken = [q.get(timeout=timeout)]
        except queue.Empty:
            return []
        taken += [q.get_nowait() for _ in range(min(q.qsize(), most - 1))]
        if self._waiting:
            with self._room:
                self._room.notify_all()
        return taken

    def __len__(self) -> int:
        return self._q.qsize()

    def close(self) -> None:
        with self._room:
            self.closed = True
            self._room.notify_all()


class ReplayServer:
    def __init__(self, cfg: RunConfig, session: zenoh.Session):
        if not keep_freed_memory():
            log.debug("malloc settings not applied (not glibc)")
        self.cfg = cfg
        self.session = session
        self.keys = Keys(cfg.run)
        self.rejects = RejectCounter(log)
        self.d = Store(cfg, self.rejects)
        self.buffer = self.d.buffer
        # Bounded: a flood makes the Zenoh callbacks wait (back-pressure to the publishers) instead of
        # growing the server's memory without end.
        self.inbox = Inbox(INBOX_MAX)
        self._learner_of_key: dict[str, int | None] = {}
        self.chief = AliveSet(session, self.keys.alive("chief", 0))
        self._chief_gone_since = time.monotonic() + cfg.start_timeout  # the chief's first appearance
        self.exit_msg: Control | None = None
        self._requests: dict[bytes, SampleRequest] = {}  # valid request bytes -> the decoded request
        self._rate_mark = (time.monotonic(), 0, 0)
        self.insert_rate = 0.0
        self.sample_rate = 0.0
        self.status_pub = session.declare_publisher(self.keys.replay_status, congestion_control=BLOCK)
        put = self.inbox.put
        self.decls: list[Any] = [
            session.declare_subscriber(self.keys.transitions("*"), lambda s: put(("t", s))),
            session.declare_subscriber(self.keys.control, lambda s: put(("c", s))),
            session.declare_queryable(self.keys.replay_sample, lambda q: put(("q", q))),
        ]
        self.token = session.liveliness().declare_token(self.keys.alive("replay", 0))

    @property
    def snapshots(self) -> Snapshots:
        assert self.d.snapshots is not None
        return self.d.snapshots

    # --- handlers, all on the worker thread ------------------------------------------------------
    def _learner_of(self, key: str) -> int | None:
        learner = self._learner_of_key.get(key, -1)
        if learner == -1:
            learner = Keys.last_chunk_int(key, 1)
            if len(self._learner_of_key) < MAX_CACHED_KEYS:
                self._learner_of_key[key] = learner
        return learner

    def _on_transition(self, sample: zenoh.Sample) -> Pending | None:
        """The steps a transitions message brings, in D's row layout, checked but for the values of a
        group (Store.insert checks a drain's groups together)."""
        key = str(sample.key_expr)
        msg = self.rejects.decode(Transitions, sample.payload.to_bytes(), key)
        if msg is None:
            return None
        if not 0 <= msg.learner < self.cfg.learners or self._learner_of(key) != msg.learner:
            self.rejects.reject(msg.KIND, f"learner id {msg.learner} outside the run or not its key", key)
            return None
        if msg.rows.shape[1] != self.buffer.width:
            self.rejects.reject(msg.KIND, f"rows of width {msg.rows.shape[1]}, the buffer's are {self.buffer.width}",
                                key)
            return None
        return msg.learner, msg.incarnation, msg.t, msg.rows, key

    def _on_query(self, query: zenoh.Query) -> None:
        with query:  # drop() on exit finalises the query, so the querier never hangs
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else b""
            # A learner sends the same request bytes every time: decode (and validate) them once.
            req = self._requests.get(raw)
            if req is None:
                req = self.rejects.decode(SampleRequest, raw, str(query.key_expr))
                if req is None:
                    query.reply_err(b"malformed sample request")
                    return
                if len(self._requests) < MAX_CACHED_REQUESTS:
                    self._requests[raw] = req
            reply = self.d.sample(req)
            if reply is None:
                query.reply_err(b"empty")
            else:
                query.reply(self.keys.replay_sample, reply)

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = self.rejects.decode(Control, sample.payload.to_bytes(), str(sample.key_expr))
        if msg is not None and msg.command == "exit":
            self.exit_msg = msg

    # --- status ----------------------------------------------------------------------------------
    def status(self, phase: str = "run") -> ReplayStatus:
        now, d, b = time.monotonic(), self.d, self.buffer
        t0, n0, s0 = self._rate_mark
        if now - t0 >= 1.0:
            self.insert_rate = (b.inserts - n0) / (now - t0)
            self.sample_rate = (d.batches_served - s0) / (now - t0)
            self._rate_mark = (now, b.inserts, d.batches_served)
        return ReplayStatus(size=b.size, capacity=b.capacity, inserts=b.inserts, sample_requests=d.sample_requests,
                            batches_served=d.batches_served, insert_rate=self.insert_rate,
                            sample_rate=self.sample_rate, rejected=dict(self.rejects.counts),
                            obs_dim=b.obs_dim or 0, act_dim=b.act_dim or 0, phase=phase,
                            received={str(i): t for i, (_, t) in d.last.items()}, durable=d.durable_of_current(),
                            incarnations={str(i): inc for i, (inc, _) in d.last.items()}, duplicates=d.duplicates)

    def _handle(self, kind: str, obj: Any) -> None:
        try:
            if kind == "q":
                self._on_query(obj)
            else:
                self._on_control(obj)
        except Exception:  # a message never kills the server
            log.exception("error while handling a %s message", kind)

    def _drain(self) -> None:
        """What is waiting (up to DRAIN_MAX messages), so that the loop's housekeeping (the log's fsync,
        snapshots, the chief's presence, the status) runs once per drain instead of once per message, and
        the drain's transitions go into D together. A query or a control message sees D with every
        transition that arrived before it."""
        groups: list[Pending] = []
        for kind, obj in self.inbox.take(DRAIN_MAX, 0.05):
            if kind == "t":
                try:
                    group = self._on_transition(obj)
                except Exception:  # a message never kills the server
                    log.exception("error while handling a transitions message")
                    continue
                if group is not None:
                    groups.append(group)
                continue
            self._insert(groups)
            groups = []
            self._handle(kind, obj)
        self._insert(groups)

    def _insert(self, groups: list[Pending]) -> None:
        try:
            self.d.insert(groups)
        except JournalError:
            raise  # the server stops on it (serve): the disk, not a message, failed
        except Exception:
            log.exception("error while inserting %d messages of transitions", len(groups))

    def _chief_gone_too_long(self, now: float) -> bool:
        """The chief has been gone for --peer-timeout (asked again: AliveSet.refresh)."""
        if self.chief.snapshot():
            self._chief_gone_since = now
            return False
        if now - self._chief_gone_since < self.cfg.peer_timeout:
            return False
        return not self.chief.refresh()

    def serve(self, stop) -> int:
        """Until the run's exit message (or a signal, or the chief gone): its exit code."""
        try:
            return self._serve(stop)
        except JournalError as exc:
            # Nothing past the log's last good fsync was called durable, so the learners hold all of it:
            # a restart rebuilds D from the disk and takes it again (replay/journal.py).
            log.error("%s: stopping; a restart rebuilds D from what is on disk, and the learners send "
                      "again what was not yet durable", exc)
            return EXIT_FAILED

    def _serve(self, stop) -> int:
        log.info("replay server for run %s: capacity %d, sampling on %s", self.cfg.run, self.cfg.capacity,
                 self.keys.replay_sample)
        next_status = 0.0
        drain_deadline = None
        while not stop.is_set():
            self._drain()
            now = time.monotonic()
            self.d.sync(now)
            self.snapshots.maybe()
            if self.exit_msg is None and self._chief_gone_too_long(now):
                log.error("the chief of run %s has been gone for %.0f s: stopping", self.cfg.run,
                          self.cfg.peer_timeout)
                self.snapshots.final()
                return EXIT_PEER_MISSING
            if self.exit_msg is not None and drain_deadline is None:
                drain_deadline = now + 10.0
                said(log, "exit_requested", "exit requested ({reason}); expecting {expected} transitions, have {have}",
                     reason=self.exit_msg.reason, expected=self.exit_msg.expected_transitions, have=self.buffer.inserts)
            if (self.exit_msg is not None and drain_deadline is not None and not self.inbox
                    and (self.buffer.inserts >= self.exit_msg.expected_transitions or now > drain_deadline)):
                break
            if now >= next_status:
                self.status_pub.put(self.status().encode())
                next_status = now + self.cfg.status_period
        final = self.status(phase="done")
        self.status_pub.put(final.encode())
        said(log, "final", "final: size {size}, inserts {inserts}, batches served {batches_served}, rejected "
             "{rejected}",
             size=final.size, inserts=final.inserts, batches_served=final.batches_served, rejected=final.rejected,
             taken=self.d.taken_by())
        if self.exit_msg is not None and self.buffer.inserts < self.exit_msg.expected_transitions:
            said(log, "short", "only {have} of {expected} promised transitions arrived", level=40,
                 have=self.buffer.inserts, expected=self.exit_msg.expected_transitions)
            return EXIT_LOST
        return 0

    def close(self, disk_work: Callable[[], AbstractContextManager] = nullcontext) -> None:
        """`disk_work`: what the insert log closes inside (a stopped server's ExitWatchdog.paused)."""
        self.inbox.close()
        if self.d.journal is not None:
            with disk_work():
                self.d.journal.close()
        self.chief.undeclare()
        self.token.undeclare()
        for d in self.decls:
            d.undeclare()
