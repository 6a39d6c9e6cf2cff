"""D's insert log: each transition the replay server inserts, appended to a file in the run folder and
fsynced at least every second (as Redis's `appendfsync everysec`), so that a crash of the server loses
at most the last second of inserts, which the learners still hold (they keep what the server's status
does not call durable, and send it again).

The log is a series of numbered segments, `checkpoints/replay-log/<n>.log`. A snapshot of D
(replay/snapshot.py) is its compaction: at each snapshot's fork the server starts the next segment,
the snapshot records that segment's number, and once it is complete every older segment is deleted.
A restarted server loads the last snapshot and then every segment from the one it names, in order.

A record is one insert of the server, a group of n consecutive steps of one learner (a learner sends
its transitions in groups: learner/experience.py): `crc32 | learner | t | n | incarnation | n rows`,
little-endian, 36 bytes of head and the rows' float32s as D stores them, t the group's first step. The
crc covers what follows it. A record cut short by a crash, or one whose crc does not match, is dropped
and counted, with everything after it in its segment, never loaded.

A write or an fsync that fails (a full disk, an I/O error) raises JournalError, and the server stops on
it (replay/server.py): after a failed fsync what the kernel holds of the file is unknown, so it is not
retried (PostgreSQL panics on it for the same reason). A restart rebuilds D from what is on disk, and
since nothing after the last good fsync was ever called durable, the learners still hold the rest.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from proto.messages import MAX_GROUP

log = logging.getLogger("replay")
WRITE_BUFFER = 1 << 20
BODY = struct.Struct("<iqi16s")  # learner, first t, n, incarnation; the crc32 before it, the rows after it
HEAD = 4 + BODY.size
SYNC_S = 1.0


class JournalError(OSError):
    """The log could not be written or synced: what it holds past its last good fsync is unknown."""


def folder_of(cfg) -> Path:
    return cfg.run_path() / "checkpoints" / "replay-log"


def record_size(width: int, n: int = 1) -> int:
    """Bytes of a record of n rows of `width` float32s."""
    return HEAD + 4 * width * n


def check_meta(folder: Path, meta: dict) -> None:
    """The log in `folder` is this run's (its config digest and its record's width), or there is none yet."""
    path = folder / "meta.json"
    if not path.is_file():
        return
    theirs = json.loads(path.read_text())
    if theirs != meta:
        from proto.checkpoint import CheckpointError

        raise CheckpointError(f"the insert log in {folder} is another run's or another layout's: {theirs}, "
                              f"this run has {meta}")


def _segments(folder: Path) -> list[tuple[int, Path]]:
    if not folder.is_dir():
        return []
    out = []
    for p in folder.glob("*.log"):
        try:
            out.append((int(p.stem), p))
        except ValueError:
            continue
    return sorted(out)


@dataclass
class Recovered:
    """What a restart read back from the log: the rows in order, and per row its learner, t and incarnation."""

    rows: np.ndarray
    learners: np.ndarray
    ts: np.ndarray
    incarnations: list[str]
    dropped: int = 0  # records cut short or corrupt (and those after them in their segment)
    segments: list[int] = field(default_factory=list)

    def last(self) -> dict[int, tuple[str, int]]:
        """Per learner, the incarnation and t of its last transition here."""
        out: dict[int, tuple[str, int]] = {}
        for k in range(len(self.ts) - 1, -1, -1):
            i = int(self.learners[k])
            if i not in out:
                out[i] = (self.incarnations[k], int(self.ts[k]))
        return out


def _records(raw: bytes, width: int) -> tuple[list[tuple[int, int, int, str, int]], bool]:
    """The intact records of one segment, in order, as (learner, t, n, incarnation, offset of the rows),
    and whether anything after them was cut short or corrupt (the first bad record ends the segment:
    what follows it is not trusted)."""
    out: list[tuple[int, int, int, str, int]] = []
    pos, view = 0, memoryview(raw)
    while pos < len(raw):
        if pos + HEAD > len(raw):
            return out, True
        learner, t, n, inc = BODY.unpack_from(raw, pos + 4)
        end = pos + HEAD + 4 * width * n
        if not 1 <= n <= MAX_GROUP or end > len(raw) or zlib.crc32(view[pos + 4:end]) != int.from_bytes(
                raw[pos:pos + 4], "little"):
            return out, True
        out.append((learner, t, n, inc.rstrip(b"\0").decode(errors="replace"), pos + HEAD))
        pos = end
    return out, False


def read(folder: Path, width: int, first_segment: int = 0, meta: dict | None = None) -> Recovered:
    """Every intact record of the segments numbered `first_segment` or above, in order; `meta`: what
    the log's meta.json must say (Journal)."""
    if meta is not None:
        check_meta(folder, meta)
    parts: list[np.ndarray] = []
    learners: list[np.ndarray] = []
    ts: list[np.ndarray] = []
    incs: list[str] = []
    dropped, used = 0, []
    for number, path in _segments(folder):
        if number < first_segment:
            continue
        raw = path.read_bytes()
        recs, torn = _records(raw, width)
        if torn:  # the rest of the segment, counted as records of one row (its heads are not trusted)
            rest = len(raw) - (recs[-1][4] + 4 * width * recs[-1][2] if recs else 0)
            dropped += max(1, -(-rest // record_size(width)))
        for learner, t, n, inc, offset in recs:
            parts.append(np.frombuffer(raw, np.float32, count=n * width, offset=offset).reshape(n, width))
            learners.append(np.full(n, learner, np.int32))
            ts.append(np.arange(t, t + n, dtype=np.int64))
            incs.extend([inc] * n)
        used.append(number)
    cat = lambda xs, dtype, shape: np.concatenate(xs) if xs else np.zeros(shape, dtype)  # noqa: E731
    return Recovered(rows=cat(parts, np.float32, (0, width)), learners=cat(learners, np.int32, 0),
                     ts=cat(ts, np.int64, 0), incarnations=incs, dropped=dropped, segments=used)


class Journal:
    """The log being written: `append` at each insert, `maybe_sync` from the server's loop."""

    def __init__(self, folder: Path, sync_s: float = SYNC_S, meta: dict | None = None):
        """`meta`: the run's config digest and the record's width, kept beside the log and checked."""
        self.folder = folder
        self.sync_s = sync_s
        folder.mkdir(parents=True, exist_ok=True)
        if meta is not None:
            check_meta(folder, meta)
            (folder / "meta.json").write_text(json.dumps(meta))
        existing = _segments(folder)
        self.segment = existing[-1][0] + 1 if existing else 0
        self._f = self._open(self.segment)
        self.failed: OSError | None = None  # the error that broke the log; nothing is written after it
        self._dirty = False
        self._synced_at = time.monotonic()
        self.bytes = 0
        self.syncs = 0
        self.sync_s_total = 0.0

    def _path(self, n: int) -> Path:
        return self.folder / f"{n:08d}.log"

    def _open(self, n: int):
        # A buffer of many records: a drain's records go to the kernel in a few writes, not one a record
        # (what is buffered is as far from the disk as what is written and not yet fsynced).
        return open(self._path(n), "ab", buffering=WRITE_BUFFER)

    def append(self, learner: int, t: int, incarnation: str, rows: np.ndarray) -> None:
        """One insert: rows [n, width] (or one row [width]) of learner's steps t, t + 1, ..., t + n - 1."""
        self.append_many([(learner, t, incarnation, rows.reshape(1, -1) if rows.ndim == 1 else rows)])

    def append_many(self, records: list[tuple[int, int, str, np.ndarray]]) -> None:
        """Inserts (learner, first t, incarnation, rows [n, width]) in their order, one record each, in
        one call: the replay server appends what one drain of its inbox took."""
        parts: list[bytes | memoryview] = []
        for learner, t, incarnation, rows in records:
            head = BODY.pack(learner, t, len(rows), incarnation.encode()[:16])
            # The crc runs over the head and then the rows where they lie: no copy of the rows for it.
            data = memoryview(np.ascontiguousarray(rows)).cast("B")  # type: ignore[arg-type]  # a view
            parts += (zlib.crc32(data, zlib.crc32(head)).to_bytes(4, "little"), head, data)
            self.bytes += HEAD + rows.nbytes
        with self._failing("write"):
            self._f.writelines(parts)  # each part into the file's buffer: no joined copy of the rows
        self._dirty = True

    def maybe_sync(self, now: float) -> bool:
        """At least every `sync_s` s: what was appended is on disk; True when it synced now."""
        if not self._dirty or now - self._synced_at < self.sync_s:
            return False
        self.sync()
        return True

    def sync(self) -> None:
        t0 = time.perf_counter()
        with self._failing("sync"):
            self._f.flush()
            os.fsync(self._f.fileno())
        self.sync_s_total += time.perf_counter() - t0
        self.syncs += 1
        self._dirty = False
        self._synced_at = time.monotonic()

    @contextlib.contextmanager
    def _failing(self, what: str):
        """An OSError inside is the log's end: raised again as JournalError, and every later call too."""
        if self.failed is not None:
            raise JournalError(f"the insert log failed earlier: {self.failed}")
        try:
            yield
        except OSError as exc:
            self.failed = exc
            raise JournalError(f"cannot {what} the insert log {self._path(self.segment)}: {exc}") from exc

    def rotate(self) -> int:
        """Everything so far on disk, and the next segment begun: its number (what a snapshot taken now
        records, as the first segment it does not cover)."""
        self.sync()
        self._f.close()
        self.segment += 1
        self._f = self._open(self.segment)
        return self.segment

    def compact(self, first_kept: int) -> int:
        """A snapshot covering every segment before `first_kept` is complete: those go. How many went."""
        gone = 0
        for n, path in _segments(self.folder):
            if n < first_kept:
                path.unlink(missing_ok=True)
                gone += 1
        return gone

    def close(self) -> None:
        if self._f.closed:
            return
        if self.failed is None:
            self.sync()
        with contextlib.suppress(OSError):  # a failed log: no sync, and its file is closed even if the flush fails
            self._f.close()
