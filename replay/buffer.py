"""The shared common experience replay buffer D (section 3): a FIFO ring of float32 transitions."""

from __future__ import annotations

import numpy as np

from proto.rows import RowLayout

POOL = 1 << 16  # uniform draws made at a time for sample_into


class RingBuffer:
    """FIFO ring of capacity C; dimensions fixed at the first insert (or given up front)."""

    @classmethod
    def of_run(cls, capacity: int, run_seed: int, obs_dim: int, act_dim: int) -> RingBuffer:
        """A run's D: its sampling stream seeded from the run's seed, apart from every learner's streams."""
        return cls(capacity, seed=run_seed + 7919, obs_dim=obs_dim, act_dim=act_dim)

    def __init__(self, capacity: int, seed: int = 0, obs_dim: int | None = None, act_dim: int | None = None):
        self.capacity = capacity
        self.rng = np.random.default_rng(seed)
        self.size = 0
        self.pos = 0
        self.inserts = 0
        self._pool = np.zeros(0)
        self._pool_at = 0
        self.obs_dim: int | None = None
        self.act_dim: int | None = None
        if obs_dim is not None and act_dim is not None:
            self._allocate(obs_dim, act_dim)

    def _allocate(self, obs_dim: int, act_dim: int) -> None:
        c = self.capacity
        self.obs_dim, self.act_dim = obs_dim, act_dim
        # Rows of proto/rows.py's layout. np.zeros maps pages lazily: resident memory grows with the
        # data, not the capacity.
        self.layout = RowLayout(obs_dim, act_dim)
        self.width = self.layout.width
        self.rows = np.zeros((c, self.width), np.float32)
        self.obs, self.action, self.reward, self.next_obs, self.terminated = self.layout.fields(self.rows)

    def accepts(self, obs_dim: int, act_dim: int) -> bool:
        return self.obs_dim is None or (obs_dim == self.obs_dim and act_dim == self.act_dim)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray,
            terminated: bool) -> None:
        if self.obs_dim is None:
            self._allocate(obs.shape[0], action.shape[0])
        p = self.pos
        self.obs[p] = obs
        self.action[p] = action
        self.reward[p] = reward
        self.next_obs[p] = next_obs
        self.terminated[p] = terminated
        self.pos = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.inserts += 1

    def add_rows(self, rows: np.ndarray) -> None:
        """Whole rows [n, width] in order, as n calls of `add` would put them (a restart's log)."""
        n, i = len(rows), 0
        while i < n:
            m = min(n - i, self.capacity - self.pos)
            self.rows[self.pos:self.pos + m] = rows[i:i + m]
            self.pos = (self.pos + m) % self.capacity
            self.size = min(self.size + m, self.capacity)
            i += m
        self.inserts += n

    def sample_into(self, out: np.ndarray) -> None:
        """len(out) transitions drawn uniformly with replacement from D as it is now, gathered into
        out [n, width] (the replay server's replies: replay/server.py)."""
        if self.size == 0:
            raise LookupError("the buffer is empty")
        n = len(out)
        if self._pool_at + n > len(self._pool):  # uniforms drawn ahead in bulk: one call per 64k draws
            self._pool = self.rng.random(max(POOL, n))
            self._pool_at = 0
        idx = (self._pool[self._pool_at:self._pool_at + n] * self.size).astype(np.intp)
        self._pool_at += n
        np.minimum(idx, self.size - 1, out=idx)  # u * size may round up to size itself
        # mode="clip": take() with the default mode="raise" gathers into a buffer of its own and copies
        # that into `out`; the indices are in range already.
        np.take(self.rows, idx, axis=0, out=out, mode="clip")

    def sample(self, batches: int, batch_size: int) -> dict[str, np.ndarray]:
        """`batches` mini-batches of `batch_size`, drawn uniformly with replacement from D."""
        if self.size == 0:
            raise LookupError("the buffer is empty")
        idx = self.rng.integers(0, self.size, size=batches * batch_size)
        rows = self.rows.take(idx, axis=0).reshape(batches, batch_size, self.width)
        # Views of a fresh copy (not of the ring): later inserts do not change a sampled batch.
        return self.layout.fields(rows)._asdict()
