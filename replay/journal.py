"""D's insert log: each transition the replay server inserts, appended to a file in the run folder and
fsynced at least every second (as Redis's `appendfsync everysec`), so that a crash of the server loses
at most the last second of inserts, which the learners still hold (they keep what the server's status
does not call durable, and send it again).

The log is a series of numbered segments, `checkpoints/replay-log/<n>.log`. A snapshot of D
(replay/snapshot.py) is its compaction: at each snapshot's fork the server starts the next segment,
the snapshot records that segment's number, and once it is complete every older segment is deleted.
A restarted server loads the last snapshot and then every segment from the one it names, in order.

A record is `crc32 | learner | t | incarnation | the buffer's row` (little-endian, 32 bytes and the
row's float32s); the crc covers what follows it. A record cut short by a crash, or one whose crc does
not match, is dropped and counted, with everything after it in its segment, never loaded.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger("replay")
BODY = struct.Struct("<iq16s")  # learner, t, incarnation; the crc32 before it, the row after it
SYNC_S = 1.0


def folder_of(cfg) -> Path:
    return cfg.run_path() / "checkpoints" / "replay-log"


def record_size(width: int) -> int:
    return 4 + BODY.size + 4 * width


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
    """What a restart read back from the log."""

    rows: np.ndarray
    learners: np.ndarray
    ts: np.ndarray
    incarnations: list[str]
    dropped: int = 0  # records cut short or corrupt (and those after them in their segment)
    segments: list[int] = field(default_factory=list)


def read(folder: Path, width: int, first_segment: int = 0, meta: dict | None = None) -> Recovered:
    """Every intact record of the segments numbered `first_segment` or above, in order; `meta`: what
    the log's meta.json must say (Journal)."""
    if meta is not None:
        check_meta(folder, meta)
    size = record_size(width)
    dtype = np.dtype([("crc", "<u4"), ("learner", "<i4"), ("t", "<i8"), ("inc", "S16"), ("row", "<f4", (width,))])
    assert dtype.itemsize == size
    parts, dropped, used = [], 0, []
    for n, path in _segments(folder):
        if n < first_segment:
            continue
        raw = path.read_bytes()
        whole = len(raw) // size
        good = whole
        for k in range(whole):  # the first bad record ends the segment: what follows it is not trusted
            start = k * size
            if zlib.crc32(raw[start + 4:start + size]) != int.from_bytes(raw[start:start + 4], "little"):
                good = k
                break
        dropped += whole - good + (1 if len(raw) % size else 0)
        parts.append(np.frombuffer(raw, dtype=dtype, count=good))
        used.append(n)
    recs = np.concatenate(parts) if parts else np.zeros(0, dtype)
    return Recovered(rows=recs["row"], learners=recs["learner"], ts=recs["t"],
                     incarnations=[b.decode() for b in recs["inc"]], dropped=dropped, segments=used)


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
        self._f = open(self._path(self.segment), "ab")
        self._dirty = False
        self._synced_at = time.monotonic()
        self.bytes = 0
        self.syncs = 0
        self.sync_s_total = 0.0

    def _path(self, n: int) -> Path:
        return self.folder / f"{n:08d}.log"

    def append(self, learner: int, t: int, incarnation: str, row: np.ndarray) -> None:
        body = BODY.pack(learner, t, incarnation.encode()[:16]) + row.tobytes()
        self._f.write(zlib.crc32(body).to_bytes(4, "little") + body)
        self.bytes += 4 + len(body)
        self._dirty = True

    def maybe_sync(self, now: float) -> bool:
        """At least every `sync_s` s: what was appended is on disk; True when it synced now."""
        if not self._dirty or now - self._synced_at < self.sync_s:
            return False
        self.sync()
        return True

    def sync(self) -> None:
        t0 = time.perf_counter()
        self._f.flush()
        os.fsync(self._f.fileno())
        self.sync_s_total += time.perf_counter() - t0
        self.syncs += 1
        self._dirty = False
        self._synced_at = time.monotonic()

    def rotate(self) -> int:
        """Everything so far on disk, and the next segment begun: its number (what a snapshot taken now
        records, as the first segment it does not cover)."""
        self.sync()
        self._f.close()
        self.segment += 1
        self._f = open(self._path(self.segment), "ab")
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
        if not self._f.closed:
            self.sync()
            self._f.close()
