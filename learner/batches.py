"""Mini-batches from the shared buffer D for one learner: queries kept in flight, replies turned into
tensors once, and handed out one mini-batch per update."""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch
import zenoh

from learner.nets import Batch
from learner.stops import NoBatchYet, PeerLost, Stopped
from proto import Keys, RejectCounter, SampleReply, SampleRequest
from proto.rows import Fields, RowLayout
from proto.waiting import until

log = logging.getLogger("learner")

# A reply carries the mini-batches of at least this many updates: at 1 update per time step a query
# per step cost ~5% of the step (bench/NOTES.md). Each is still drawn uniformly from D when the server
# answers, before it is used: with --prefetch 2, 2 time steps before at N = 4 (a reply covers a step),
# 8-11 at N = 1 (a reply covers 4 steps). Algorithm 1 draws at the update itself (experiments/serial.py).
MIN_REPLY_BATCHES = 4


class _Query:
    """One sample query in flight: its first reply's bytes, copied out of Zenoh on arrival, and whether
    it is over. A reply held in a query's channel until its turn (seconds, while the learner waits at a
    barrier) was at times read back as zeros on a loaded host (Zenoh's shared memory, since turned off:
    bench/NOTES.md section 19); the copy is taken at once, so Zenoh's buffers are freed at once too."""

    __slots__ = ("payload", "ready")

    def __init__(self) -> None:
        self.payload: bytes | None = None
        self.ready = threading.Event()

    def on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None and self.payload is None:
            self.payload = reply.ok.payload.to_bytes()
        self.ready.set()

    def on_end(self) -> None:
        self.ready.set()


class Sampler:
    """Keeps `depth` sample queries in flight so that an update never waits on the network."""

    # Replies copied on Zenoh's own thread: the default hop to a Python thread cost ~0.7 ms a reply
    # (bench/NOTES.md section 18, `python -m bench.sampler`).
    INDIRECT = False

    def __init__(self, session: zenoh.Session, keys: Keys, learner: int, batches: int, batch_size: int,
                 depth: int, timeout: float, stop: threading.Event, on_wait: Callable[[], None] | None = None):
        """`on_wait`: called each time a request brings no batch (D empty, the server away)."""
        self.on_wait = on_wait
        self.session = session
        self.key = keys.replay_sample
        self.request = SampleRequest(learner=learner, batches=batches, batch_size=batch_size).encode()
        self.depth = depth
        self.timeout = timeout
        self.pending: collections.deque[_Query] = collections.deque()
        self.rejects = RejectCounter(log)
        self.stop = stop
        self._waiting_since: float | None = None
        self._told = False

    def _issue(self) -> None:
        q = _Query()
        self.session.get(self.key, zenoh.handlers.Callback(q.on_reply, q.on_end, indirect=self.INDIRECT),
                         payload=self.request, timeout=self.timeout)
        self.pending.append(q)

    def next(self, give_up_at: float, patience: float | None = None) -> SampleReply:
        """The next reply; re-asks while the buffer is empty or a reply is lost. `patience`: NoBatchYet
        when none came within that many seconds (the wait goes on to `give_up_at` otherwise)."""
        def attempt() -> SampleReply | None:
            while len(self.pending) < self.depth:
                self._issue()
            q = self.pending.popleft()
            self._issue()
            # Zenoh ends every query by its timeout; the margin only guards against a callback never run.
            q.ready.wait(self.timeout + 1.0)
            if q.payload is not None:
                return self.rejects.decode(SampleReply, q.payload, self.key)
            if self.on_wait is not None:
                self.on_wait()
            now = time.monotonic()
            if self._waiting_since is None:
                self._waiting_since = now
            elif now - self._waiting_since > 5.0 and not self._told:
                log.warning("no sample reply from the replay server for 5 s; asking again until %.0f s have passed",
                            give_up_at - self._waiting_since)
                self._told = True
            return None

        # Paced at 10 ms while the buffer fills or the server restarts.
        wait = give_up_at - time.monotonic()
        got = until(attempt, wait if patience is None else min(wait, patience), self.stop, every=0.01)
        if got is None and patience is not None and patience < wait and not self.stop.is_set():
            raise NoBatchYet
        if got is None:
            raise Stopped if self.stop.is_set() else PeerLost("no sample reply from the replay server")
        if self._waiting_since is not None:
            log.info("sample replies again after %.0f s", time.monotonic() - self._waiting_since)
            self._waiting_since, self._told = None, False
        return got


class ToBatches:
    """k mini-batches of arrays as D stores them ([k, B, ...], env actions) -> k Batches on the device,
    actions in the policy's [-1, 1]."""

    def __init__(self, device: torch.device, scale):
        self.device = device
        self.affine = None if scale.identity else (torch.as_tensor(scale.center, device=device),
                                                   torch.as_tensor(scale.half, device=device))

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        # The decoded arrays are read-only views of the reply's bytes; torch wants a writable
        # buffer, so one copy per field of the reply (all k mini-batches at once), then the device.
        return torch.from_numpy(a.copy()).to(self.device, non_blocking=True)

    def __call__(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
                 terminated: np.ndarray) -> Iterator[Batch]:
        o, a = self._tensor(obs), self._tensor(action)
        if self.affine is not None:
            a = (a - self.affine[0]) / self.affine[1]
        r, n, d = self._tensor(reward), self._tensor(next_obs), self._tensor(terminated)
        for k in range(reward.shape[0]):
            yield Batch(o[k], a[k], r[k], n[k], d[k])


class BatchStream:
    """One mini-batch per update, from replies of `per_reply` mini-batches of B transitions."""

    def __init__(self, sampler: Sampler, per_reply: int, device: torch.device, scale, peer_timeout: float):
        self.sampler = sampler
        self.per_reply = per_reply
        self.peer_timeout = peer_timeout
        self.queued: collections.deque[Batch] = collections.deque()
        self.to_batches = ToBatches(device, scale)

    def _reply(self, patience: float | None = None) -> SampleReply:
        return self.sampler.next(time.monotonic() + self.peer_timeout, patience)

    def next(self, patience: float | None = None) -> Batch:
        if not self.queued:
            r = self._reply(patience)
            self.queued.extend(self.to_batches(*fields_of(r)))
        return self.queued.popleft()

    def states(self, batches: int) -> np.ndarray:
        """The states of `batches` fresh mini-batches, [batches, B, obs_dim] (the distance report)."""
        k = -(-batches // self.per_reply)  # replies for that many mini-batches
        return np.concatenate([fields_of(self._reply()).obs for _ in range(k)])[:batches]


def fields_of(reply: SampleReply) -> Fields:
    """A reply's rows as their fields (proto/rows.py), views of its bytes."""
    return RowLayout.of_width(reply.rows.shape[-1], reply.obs_dim).fields(reply.rows)
