"""What a learner's sample reply costs it, by how the reply is taken from Zenoh: microseconds per
`Sampler.next()` (2 queries kept in flight) against a loopback queryable that answers every query with
one pre-encoded Hopper-sized reply (4 mini-batches of 100, obs 11, action 3), beside the same loop with
each query's replies left in a Zenoh channel until their turn (`channel`) and with the callback run on a
Python thread of its own (`indirect`). Rounds alternate, so all rows share the host's state.

    python -m bench.sampler [--calls 1000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import threading
import time
from types import SimpleNamespace

import numpy as np
import zenoh

from bench.learner import free_port
from learner.batches import Sampler
from proto import Keys, SampleReply
from proto.transport import close_session, open_session

KEYS = Keys("bench-sampler")


class _Channel(Sampler):
    """Each query's replies held in a Zenoh channel and read at their turn."""

    def _issue(self) -> None:
        self.pending.append(self.session.get(self.key, payload=self.request, timeout=self.timeout))  # type: ignore[arg-type]

    def next(self, give_up_at: float, patience: float | None = None):
        while len(self.pending) < self.depth:
            self._issue()
        handler = self.pending.popleft()
        self._issue()
        for reply in handler:  # type: ignore[attr-defined]
            return self.rejects.decode(SampleReply, reply.ok.payload.to_bytes(), self.key)


class _Indirect(Sampler):
    """The callback on a Python thread of Zenoh's (its default)."""

    INDIRECT = True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint)
    rows = np.ones((4, 100, 11 + 3 + 1 + 11 + 1), np.float32)
    rows[..., -1] = 0.0
    reply = SampleReply(size=1000, obs_dim=11, rows=rows).encode()
    server = open_session(cfg, hub=True)

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(KEYS.replay_sample, reply)

    queryable = server.declare_queryable(KEYS.replay_sample, answer)
    client = open_session(cfg, wait_s=10)
    kinds = {"callback on Zenoh's thread (the learner's)": Sampler, "indirect": _Indirect, "channel": _Channel}
    got: dict[str, list[float]] = collections.defaultdict(list)
    try:
        for _ in range(args.rounds):
            for name, cls in kinds.items():
                s = cls(client, KEYS, 0, 4, 100, 2, timeout=5.0, stop=threading.Event())
                for _ in range(50):
                    s.next(float("inf"))
                t0 = time.perf_counter()
                for _ in range(args.calls):
                    s.next(float("inf"))
                got[name].append((time.perf_counter() - t0) / args.calls * 1e6)
    finally:
        queryable.undeclare()
        close_session(client)
        close_session(server)
    for name, us in got.items():
        print(f"{name:45s} median {statistics.median(us):7.0f} us per reply   rounds {[round(u) for u in us]}")


if __name__ == "__main__":
    main()
