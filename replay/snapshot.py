"""Snapshots of the buffer D in the run folder, taken without stopping the server.

Every --snapshot-every seconds the server forks: the child holds a copy-on-write image of the buffer
as it was at that instant and writes it (proto/checkpoint.py: temporary files, fsync, rename, the
marker last), while the parent goes on inserting and sampling; the parent pays only for the fork
(the copy of its page tables). When a signal stops it, or the chief has been gone for --peer-timeout,
the server writes a last one itself (a run that ended normally is never resumed: none then). The
snapshot also holds the last transition taken from each learner; the server's status
tells learners that, and each keeps what it sent since, to send again to a server restarted from the
snapshot (learner/experience.py): a crash of the server loses nothing a learner still holds
(docs/design.md, "Checkpoints").
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from pathlib import Path

import numpy as np
import setproctitle  # imported here, not in the forked child: an import there could wait on a lock forever

from proto import RunConfig, checkpoint
from replay.buffer import RingBuffer
from replay.journal import Journal

log = logging.getLogger("replay")


def folder_of(cfg: RunConfig) -> Path:
    return cfg.run_path() / "checkpoints" / "replay"


def write(cfg: RunConfig, buffer: RingBuffer, last: dict[int, tuple[str, int]], journal_segment: int = 0) -> Path:
    """The buffer's snapshot, written by this process (the child of a fork, or at exit), with the last
    transition taken from each learner (so that a restarted server knows what its learners must resend)
    and the first segment of the insert log it does not cover (replay/journal.py)."""
    rows = buffer.rows[:buffer.size] if buffer.obs_dim is not None else np.zeros((0, 0), np.float32)
    state = {"size": buffer.size, "pos": buffer.pos, "inserts": buffer.inserts, "capacity": buffer.capacity,
             "obs_dim": buffer.obs_dim, "act_dim": buffer.act_dim, "width": int(rows.shape[1]) if rows.ndim == 2 else 0,
             "rng": buffer.rng.bit_generator.state, "last": {str(i): list(v) for i, v in last.items()},
             "journal_segment": journal_segment}
    return checkpoint.save(folder_of(cfg), {
        "rows.f32": lambda f: f.write(np.ascontiguousarray(rows).data),
        "state.json": lambda f: f.write(json.dumps(state).encode()),
    }, {"role": "replay", "inserts": buffer.inserts, "size": buffer.size}, cfg.digest())


def read(folder: Path) -> tuple[dict, np.ndarray]:
    """The state and the rows (flat, as written) of the complete snapshot in `folder`."""
    return json.loads((folder / "state.json").read_text()), np.fromfile(folder / "rows.f32", dtype=np.float32)


def restore(cfg: RunConfig, buffer: RingBuffer, last: dict[int, tuple[str, int]]) -> int | None:
    """Load the latest complete snapshot into an empty `buffer` of the run's dimensions and the learners'
    last transitions into `last`; the first log segment it does not cover, or None if there is none."""
    folder = checkpoint.find(folder_of(cfg))
    if folder is None:
        return None
    checkpoint.load_marker(folder, cfg.digest())
    state, rows = read(folder)
    if (state["capacity"], state["obs_dim"], state["act_dim"]) != (buffer.capacity, buffer.obs_dim, buffer.act_dim):
        raise checkpoint.CheckpointError(f"the snapshot in {folder} holds another buffer: capacity "
                                         f"{state['capacity']}, dims {state['obs_dim']}/{state['act_dim']}")
    n = state["size"]
    buffer.rows[:n] = rows.reshape(n, buffer.width) if n else rows.reshape(0, buffer.width)
    buffer.size, buffer.pos, buffer.inserts = n, state["pos"], state["inserts"]
    buffer.rng.bit_generator.state = state["rng"]
    last.update({int(i): (inc, int(t)) for i, (inc, t) in state.get("last", {}).items()})
    return int(state.get("journal_segment", 0))


class Snapshots:
    """Takes the periodic snapshot in a forked child and reaps it; `last` is the latest complete one's
    (inserts, wall time of the fork, seconds the fork took)."""

    def __init__(self, cfg: RunConfig, buffer: RingBuffer, every: float, taken: dict[int, tuple[str, int]],
                 journal: Journal | None = None):
        """`journal`: the insert log, which each snapshot compacts (replay/journal.py)."""
        self.cfg = cfg
        self.journal = journal
        self._segment = 0  # the log segment the snapshot in flight does not cover
        self.buffer = buffer
        self.every = every
        self.taken = taken  # the server's per-learner (incarnation, last t), live
        self.next = time.monotonic() + every
        self.child: tuple[int, int, float] | None = None  # (pid, inserts at the fork, fork's monotonic time)
        self._forked_taken: dict[int, tuple[str, int]] = {}
        self._durable: dict[int, tuple[str, int]] = dict(taken)  # what the snapshot on disk holds
        self.last: dict | None = None
        self.last_fork_s = 0.0

    def durable(self) -> dict[int, tuple[str, int]]:
        """Per learner, the last transition a crash of the server cannot lose: in the last complete
        snapshot, or everything taken when snapshots are off (--snapshot-every 0)."""
        return self._durable if self.every > 0 else self.taken

    def maybe(self) -> None:
        """Reap a finished child; fork the next one when due. Called from the server's loop."""
        now = time.monotonic()
        if self.child is not None:
            pid, inserts, t0 = self.child
            done, status = os.waitpid(pid, os.WNOHANG)
            if done == 0:
                return
            self.child = None
            if os.waitstatus_to_exitcode(status) == 0:
                self._durable = self._forked_taken
                if self.journal is not None:
                    self.journal.compact(self._segment)
                self.last = {"inserts": inserts, "write_s": now - t0, "fork_s": self.last_fork_s}
                log.info("snapshot of D: %d transitions (%d inserted in all), written in %.1f s; the fork took "
                         "%.1f ms", min(inserts, self.buffer.capacity), inserts, now - t0, 1e3 * self.last_fork_s)
            else:
                log.warning("the snapshot of D failed (exit status %d); the previous one stays", status)
        if self.every > 0 and now >= self.next:
            self.next = now + self.every
            self._fork()

    def _fork(self) -> None:
        t0 = time.perf_counter()
        self._segment = self.journal.rotate() if self.journal is not None else 0
        pid = os.fork()
        if pid == 0:  # the child: write the image it inherited, then leave without any of the parent's cleanup
            code = 1
            try:
                signal.set_wakeup_fd(-1)  # a signal to this child is not one to the server (ExitWatchdog)
                # Its own name in ps, not the server's command line, which `pkill -f "replay --run X"`
                # (or a supervisor looking up the server) would otherwise find twice while it writes.
                setproctitle.setproctitle(f"ipe-snapshot of pid {os.getppid()}")
                write(self.cfg, self.buffer, self.taken, self._segment)
                code = 0
            finally:
                os._exit(code)
        self.last_fork_s = time.perf_counter() - t0
        self._forked_taken = dict(self.taken)
        self.child = (pid, self.buffer.inserts, time.monotonic())

    def final(self) -> None:
        """At a clean exit: wait for a child in flight, then write the buffer as it is now."""
        if self.child is not None:
            os.waitpid(self.child[0], 0)
            self.child = None
        if self.journal is not None and self.journal.failed is not None:
            log.error("no final snapshot of D: its insert log failed (%s)", self.journal.failed)
            return
        t0 = time.monotonic()
        segment = self.journal.rotate() if self.journal is not None else 0
        write(self.cfg, self.buffer, self.taken, segment)
        self._durable = dict(self.taken)
        if self.journal is not None:
            self.journal.compact(segment)
        log.info("final snapshot of D: %d transitions in %.1f s", self.buffer.size, time.monotonic() - t0)
