"""Unit tests of replay.buffer.RingBuffer: its dimensions, the FIFO ring, uniform sampling of the filled rows."""

from __future__ import annotations

import numpy as np
import pytest

from replay.buffer import RingBuffer

OBS, ACT = 3, 2
FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


def transition(k: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, bool]:
    """Transition k: obs, action, reward and next_obs unlike any other transition's, all exact in float32."""
    obs = k + np.array([0.0, 0.25, 0.5])
    return obs, -(k + np.array([0.125, 0.375])), 1000.0 + k, obs + 100.0, k % 3 == 0


def filled(capacity: int, n: int, seed: int = 0, **kw) -> RingBuffer:
    buf = RingBuffer(capacity, seed=seed, **kw)
    for k in range(n):
        buf.add(*transition(k))
    return buf


def which(reward: np.ndarray) -> np.ndarray:
    """The transition numbers k of sampled rows, from their rewards 1000 + k."""
    return (np.asarray(reward) - 1000.0).astype(int)


def assert_rows_are(fields: dict[str, np.ndarray], ks: np.ndarray) -> None:
    """Row [...] of every field is that of transition ks[...]: each row a whole transition, field by field."""
    ks = np.asarray(ks)
    for i, name in enumerate(FIELDS):
        want = np.array([transition(int(k))[i] for k in ks.ravel()], np.float32)
        np.testing.assert_array_equal(fields[name], want.reshape(ks.shape + np.shape(transition(0)[i])), err_msg=name)


def test_dimensions_fixed_at_the_first_insert():
    buf = RingBuffer(5)
    assert buf.obs_dim is None and buf.act_dim is None
    assert buf.accepts(OBS, ACT) and buf.accepts(7, 1)  # anything, before the first insert
    buf.add(*transition(0))
    assert (buf.obs_dim, buf.act_dim) == (OBS, ACT)
    assert buf.rows.shape == (5, 2 * OBS + ACT + 2) and buf.rows.dtype == np.float32
    assert buf.accepts(OBS, ACT)
    assert not buf.accepts(OBS + 1, ACT) and not buf.accepts(OBS, ACT + 1) and not buf.accepts(ACT, OBS)


def test_dimensions_given_up_front():
    buf = RingBuffer(5, obs_dim=OBS, act_dim=ACT)
    assert (buf.obs_dim, buf.act_dim) == (OBS, ACT) and buf.rows.shape == (5, 2 * OBS + ACT + 2)
    assert buf.size == 0 and buf.pos == 0 and buf.inserts == 0
    assert buf.accepts(OBS, ACT) and not buf.accepts(OBS + 1, ACT) and not buf.accepts(OBS, ACT - 1)
    buf.add(*transition(4))
    assert buf.size == 1 and buf.obs.shape == (5, OBS) and buf.action.shape == (5, ACT)
    assert_rows_are({f: getattr(buf, f)[:1] for f in FIELDS}, np.array([4]))


def test_fields_land_in_their_row():
    buf = filled(4, 2)
    assert buf.size == 2 and buf.pos == 2
    assert_rows_are({f: getattr(buf, f)[:2] for f in FIELDS}, np.array([0, 1]))
    np.testing.assert_array_equal(buf.terminated[:2], [1.0, 0.0])  # bool True / False as 1 / 0
    assert not buf.rows[2:].any()  # the rest still unwritten


def test_fifo_ring_overwrites_the_oldest():
    capacity, extra = 4, 3
    buf = RingBuffer(capacity)
    for k in range(capacity + extra):
        buf.add(*transition(k))
        assert buf.size == min(k + 1, capacity) and buf.pos == (k + 1) % capacity and buf.inserts == k + 1
    assert buf.size == capacity and buf.pos == extra
    # rows 0..2 hold the newest, 4, 5, 6; row 3 still holds 3; 0, 1, 2 were overwritten
    assert_rows_are({f: getattr(buf, f) for f in FIELDS}, np.array([4, 5, 6, 3]))
    assert set(which(buf.reward)) == {3, 4, 5, 6}
    # a sample draws from the newest `capacity` only, and each row whole
    s = buf.sample(20, 16)
    assert set(which(s["reward"]).ravel()) <= {3, 4, 5, 6}
    assert_rows_are(s, which(s["reward"]))


def test_inserts_counts_every_add():
    buf = filled(3, 10)
    assert buf.inserts == 10 and buf.size == 3 and buf.pos == 10 % 3


def test_sample_shapes_and_dtypes():
    s = filled(8, 5).sample(4, 6)
    assert set(s) == set(FIELDS)
    shapes = {"obs": (4, 6, OBS), "action": (4, 6, ACT), "reward": (4, 6), "next_obs": (4, 6, OBS),
              "terminated": (4, 6)}
    for name, shape in shapes.items():
        assert s[name].shape == shape and s[name].dtype == np.float32, name


def test_sample_draws_only_from_the_filled_part():
    # 3 of 100 rows filled: no sampled row is one of the 97 zero rows of unfilled capacity
    buf = filled(100, 3)
    s = buf.sample(50, 20)
    ks = which(s["reward"])
    assert set(ks.ravel()) == {0, 1, 2}
    assert_rows_are(s, ks)  # every field of each row comes from the same transition
    assert (s["reward"] >= 1000.0).all()
    # likewise with the dimensions given up front (the rows exist, all zeros, before any insert)
    buf = filled(100, 3, obs_dim=OBS, act_dim=ACT)
    assert set(which(buf.sample(50, 20)["reward"]).ravel()) == {0, 1, 2}


def test_a_sample_is_a_copy():
    buf = filled(4, 4)
    s = buf.sample(2, 8)
    kept = {name: a.copy() for name, a in s.items()}
    assert not any(np.shares_memory(a, buf.rows) for a in s.values())
    for k in range(100, 104):  # overwrite every row
        buf.add(*transition(k))
    for name in FIELDS:
        np.testing.assert_array_equal(s[name], kept[name], err_msg=name)
    s["obs"][...] = -1.0  # and writing to a sample leaves the ring alone
    assert_rows_are({f: getattr(buf, f) for f in FIELDS}, np.array([100, 101, 102, 103]))


def test_sampling_an_empty_buffer_raises_lookup_error():
    with pytest.raises(LookupError):
        RingBuffer(4).sample(1, 1)
    with pytest.raises(LookupError):  # allocated, but nothing added yet
        RingBuffer(4, obs_dim=OBS, act_dim=ACT).sample(2, 3)


def test_same_seed_same_samples_other_seed_others():
    a, b, c = filled(50, 30, seed=7), filled(50, 30, seed=7), filled(50, 30, seed=8)
    for _ in range(3):
        sa, sb, sc = a.sample(2, 16), b.sample(2, 16), c.sample(2, 16)
        for name in FIELDS:
            np.testing.assert_array_equal(sa[name], sb[name], err_msg=name)
        assert not np.array_equal(sa["reward"], sc["reward"])


def test_sampling_is_roughly_uniform_over_the_filled_rows():
    # 10 of 40 rows filled, 1000 draws: each expected 100 times; every one at least once, none over 3x
    buf = filled(40, 10, seed=3)
    counts = np.bincount(which(buf.sample(10, 100)["reward"]).ravel(), minlength=10)
    assert len(counts) == 10 and counts.sum() == 1000
    assert counts.min() >= 1 and counts.max() <= 300


def test_a_snapshot_restores_the_rows_the_counters_and_each_learners_last_transition(tmp_path):
    from proto import RunConfig
    from replay.snapshot import Snapshots, restore, write

    cfg = RunConfig(run="snap", run_dir=str(tmp_path), capacity=8)
    buf = filled(8, 11, obs_dim=OBS, act_dim=ACT)
    taken = {0: ("inc-a", 40), 1: ("inc-b", 7)}
    write(cfg, buf, taken)
    again, last = RingBuffer(8, seed=5, obs_dim=OBS, act_dim=ACT), {}
    assert restore(cfg, again, last) == 0  # the first insert-log segment it does not cover
    assert last == taken
    assert (again.size, again.pos, again.inserts) == (8, 3, 11)
    np.testing.assert_array_equal(again.rows, buf.rows)
    a, b = buf.sample(2, 4), again.sample(2, 4)  # the sampler's RNG state travels too
    np.testing.assert_array_equal(a["reward"], b["reward"])
    # What the status calls durable: the snapshot's when snapshots are on, everything taken when off.
    on, off = Snapshots(cfg, buf, 300.0, dict(taken)), Snapshots(cfg, buf, 0.0, taken)
    on.taken[0] = ("inc-a", 50)
    assert on.durable()[0] == ("inc-a", 40) and off.durable() is taken


def test_the_snapshot_child_names_itself(tmp_path, monkeypatch):
    # While it writes, the forked child must not carry the server's command line: a lookup of the
    # server by it ("-m replay --run X") would find two processes.
    import os
    import time

    import replay.snapshot as snap
    from proto import RunConfig

    r, w = os.pipe()
    monkeypatch.setattr(snap, "write", lambda cfg, buffer, taken, segment: os.read(r, 1))  # holds the child
    s = snap.Snapshots(RunConfig(run="snap", run_dir=str(tmp_path), capacity=8), filled(8, 3), 300.0, {})
    s._fork()
    assert s.child is not None
    pid = s.child[0]
    try:
        want, deadline = f"ipe-snapshot of pid {os.getpid()}", time.monotonic() + 30
        while open(f"/proc/{pid}/cmdline").read().replace("\0", " ").strip() != want:
            assert time.monotonic() < deadline, open(f"/proc/{pid}/cmdline").read()
            time.sleep(0.01)  # /proc is all there is to watch
    finally:
        os.write(w, b"x")
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
