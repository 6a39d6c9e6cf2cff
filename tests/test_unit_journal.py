"""The replay server's insert log (replay/journal.py): a snapshot and the log rebuild D bit for bit; a
record cut short by a crash, or corrupt, is dropped and counted, never loaded; a snapshot compacts; a
full disk ends the log with one error, and what it holds is an intact prefix of what was appended."""

from __future__ import annotations

import numpy as np
import pytest

from proto import RunConfig
from replay import snapshot
from replay.buffer import RingBuffer
from replay.journal import Journal, JournalError, folder_of, read, record_size

OBS, ACT = 3, 2
WIDTH = 2 * OBS + ACT + 2


def _insert(buf: RingBuffer, journal: Journal, rng: np.random.Generator, learner: int, t: int) -> None:
    buf.add(rng.normal(size=OBS).astype(np.float32), rng.normal(size=ACT).astype(np.float32), float(rng.normal()),
            rng.normal(size=OBS).astype(np.float32), bool(rng.random() < 0.1))
    journal.append(learner, t, f"inc{learner}", buf.rows[buf.pos - 1])


def test_a_snapshot_and_the_log_rebuild_d_bit_for_bit(tmp_path):
    cfg = RunConfig(run="j", run_dir=str(tmp_path), capacity=50)
    live = RingBuffer.of_run(50, 0, OBS, ACT)
    journal = Journal(folder_of(cfg))
    rng = np.random.default_rng(1)
    last: dict[int, tuple[str, int]] = {}
    for t in range(1, 131):  # past the capacity: the ring wraps, in the snapshot and in the log
        for i in range(2):
            _insert(live, journal, rng, i, t)
            last[i] = (f"inc{i}", t)
        if t == 40:  # a snapshot, as the server takes one: the log's next segment begun at its instant
            snapshot.write(cfg, live, last, journal.rotate())
    journal.sync()
    back, back_last = RingBuffer.of_run(50, 0, OBS, ACT), {}
    segment = snapshot.restore(cfg, back, back_last)
    assert segment == 1 and back.inserts == 80
    rec = read(folder_of(cfg), WIDTH, segment)
    assert len(rec.ts) == 260 - 80 and rec.dropped == 0 and rec.segments == [1]
    back.add_rows(rec.rows)
    assert (back.size, back.pos, back.inserts) == (live.size, live.pos, live.inserts) == (50, 260 % 50, 260)
    assert back.rows.tobytes() == live.rows.tobytes()
    assert (int(rec.learners[-1]), int(rec.ts[-1]), rec.incarnations[-1]) == (1, 130, "inc1")
    journal.close()


def test_a_record_cut_short_or_corrupt_is_dropped_and_counted(tmp_path):
    folder = tmp_path / "log"
    journal = Journal(folder)
    buf, rng = RingBuffer(100, obs_dim=OBS, act_dim=ACT), np.random.default_rng(2)
    for t in range(1, 11):
        _insert(buf, journal, rng, 0, t)
    journal.close()
    (path,) = folder.glob("*.log")
    size = record_size(WIDTH)
    assert path.stat().st_size == 10 * size
    raw = path.read_bytes()
    path.write_bytes(raw[:-7])  # a crash in the middle of the last write
    rec = read(folder, WIDTH)
    assert (len(rec.ts), rec.dropped) == (9, 1) and rec.ts.tolist() == list(range(1, 10))
    assert rec.rows.tobytes() == buf.rows[:9].tobytes()
    bad = bytearray(raw)
    bad[4 * size + 20] ^= 0xFF  # one flipped bit in record 5: it and what follows are not trusted
    path.write_bytes(bytes(bad))
    rec = read(folder, WIDTH)
    assert (len(rec.ts), rec.dropped) == (4, 6) and rec.ts.tolist() == [1, 2, 3, 4]


def test_a_complete_snapshot_compacts_the_log(tmp_path):
    folder = tmp_path / "log"
    journal = Journal(folder)
    buf, rng = RingBuffer(100, obs_dim=OBS, act_dim=ACT), np.random.default_rng(3)
    for t in range(1, 4):
        _insert(buf, journal, rng, 0, t)
        journal.rotate()
    assert sorted(p.name for p in folder.glob("*.log")) == [f"{n:08d}.log" for n in range(4)]
    assert journal.compact(2) == 2
    assert read(folder, WIDTH).ts.tolist() == [3]  # segments 2 (t = 3) and 3 (empty) stay
    journal.close()
    assert Journal(folder).segment == 4  # a restarted server appends to a segment of its own


def test_another_runs_log_is_refused(tmp_path):
    from proto.checkpoint import CheckpointError

    folder = tmp_path / "log"
    Journal(folder, meta={"digest": "abc", "width": WIDTH}).close()
    assert read(folder, WIDTH, meta={"digest": "abc", "width": WIDTH}).ts.tolist() == []
    for other in ({"digest": "xyz", "width": WIDTH}, {"digest": "abc", "width": WIDTH + 1}):
        with pytest.raises(CheckpointError, match="another run's or another layout's"):
            read(folder, WIDTH, meta=other)
        with pytest.raises(CheckpointError):
            Journal(folder, meta=other)


def test_a_full_disk_ends_the_log_and_leaves_an_intact_prefix(small_disk):
    """Records of 64 rows into a 256 KiB filesystem, synced after each: the first sync that cannot write
    raises JournalError naming ENOSPC, and so does every call after it (the log is not retried). What is
    on disk reads back as the first records appended, bit for bit, at least up to the last good sync."""
    folder = small_disk / "log"
    journal = Journal(folder)
    rng = np.random.default_rng(4)
    sent, synced = [], 0
    with pytest.raises(JournalError, match="No space left on device") as err:
        for k in range(1000):
            rows = rng.normal(size=(64, WIDTH)).astype(np.float32)
            journal.append_many([(0, 64 * k, "inc0", rows)])
            sent.append(rows)
            journal.sync()
            synced = len(sent)
    assert 0 < synced < len(sent) and journal.failed is err.value.__cause__
    with pytest.raises(JournalError, match="failed earlier"):
        journal.append(0, 64 * len(sent), "inc0", sent[0])
    with pytest.raises(JournalError, match="failed earlier"):
        journal.rotate()
    journal.close()  # no raise: the broken file is closed all the same
    rec = read(folder, WIDTH)
    n = len(rec.ts)
    assert 64 * synced <= n <= 64 * len(sent) and rec.ts.tolist() == list(range(n))
    assert rec.rows.tobytes() == np.concatenate(sent)[:n].tobytes()
