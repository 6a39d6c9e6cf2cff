"""The learner's Sampler over real Zenoh sessions on loopback, against a queryable this test answers
itself: replies in the order asked, copied out as they arrive (still whole once the server is gone),
a malformed reply one counted rejection, an empty buffer waited on."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import free_port

from learner.batches import Sampler
from proto import Keys, SampleReply
from proto.transport import close_session, open_session
from proto.waiting import until

OBS, WIDTH, BATCHES, B = 3, 3 + 1 + 1 + 3 + 1, 2, 5
KEYS = Keys("sampler")


class Server:
    """A queryable on the sample key: the n-th query (from 1) is answered by `answer(n)`: bytes, or an
    error reply for b"empty"."""

    def __init__(self, endpoint: str, answer):
        self.session = open_session(SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint),
                                    hub=True)
        self.answer = answer
        self.n = 0
        self.lock = threading.Lock()
        self.queryable = self.session.declare_queryable(KEYS.replay_sample, self._on_query)

    def _on_query(self, query) -> None:
        with self.lock:
            self.n += 1
            n = self.n
        with query:
            out = self.answer(n)
            if out == b"empty":
                query.reply_err(out)
            else:
                query.reply(KEYS.replay_sample, out)

    def close(self) -> None:
        close_session(self.session)


def numbered(n: int) -> bytes:
    """A well-formed reply whose every row value is n."""
    rows = np.full((BATCHES, B, WIDTH), n, np.float32)
    rows[..., -1] = 0.0  # terminated is 0 or 1
    return SampleReply(size=100, obs_dim=OBS, rows=rows).encode()


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def _sampler(endpoint: str, depth: int, on_wait=None) -> tuple[Sampler, object]:
    session = open_session(SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint),
                           wait_s=10)
    return Sampler(session, KEYS, 0, BATCHES, B, depth, timeout=5.0, stop=threading.Event(),
                   on_wait=on_wait), session


def _value(reply) -> float:
    assert reply.rows.shape == (BATCHES, B, WIDTH) and reply.size == 100 and reply.obs_dim == OBS
    vals = np.unique(reply.rows[..., :-1])
    assert len(vals) == 1, vals
    return float(vals[0])


def test_prefetched_replies_come_in_order_and_outlive_the_server(endpoint):
    server = Server(endpoint, numbered)
    sampler, session = _sampler(endpoint, depth=3)
    try:
        assert _value(sampler.next(give_up_at=float("inf"))) == 1.0
        # The first call asked 3 queries and one more in place of the one it took.
        assert until(lambda: server.n == 4 and all(q.ready.is_set() for q in sampler.pending), 10)
        server.close()
        got = [_value(sampler.next(give_up_at=float("inf"))) for _ in range(3)]
        assert got == [2.0, 3.0, 4.0]
        assert not sampler.rejects.counts
    finally:
        close_session(session)
        server.close()


def test_a_malformed_reply_is_one_counted_rejection_and_the_next_is_taken(endpoint):
    # What a loaded run once read back: a reply of the right length, all zeros.
    server = Server(endpoint, lambda n: bytes(len(numbered(0))) if n == 1 else numbered(n))
    sampler, session = _sampler(endpoint, depth=1)
    try:
        assert _value(sampler.next(give_up_at=float("inf"))) == 2.0
        assert dict(sampler.rejects.counts) == {"sample_reply": 1}
    finally:
        close_session(session)
        server.close()


def test_an_empty_buffer_is_waited_on_and_asked_again(endpoint):
    server = Server(endpoint, lambda n: b"empty" if n <= 2 else numbered(n))
    waits = []
    sampler, session = _sampler(endpoint, depth=1, on_wait=lambda: waits.append(1))
    try:
        assert _value(sampler.next(give_up_at=float("inf"))) == 3.0
        assert len(waits) == 2
        assert not sampler.rejects.counts
    finally:
        close_session(session)
        server.close()
