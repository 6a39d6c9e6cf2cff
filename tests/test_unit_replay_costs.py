"""The replay server's insert and sample paths do no work per row in Python and make no copy they should
not: handling a message of many rows runs exactly the Python lines and the calls one of a single row
does, and allocates at most the bytes the message itself must hold (counted, not timed)."""

from __future__ import annotations

import sys
import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import free_port

from proto import Keys, RunConfig, SampleReply, SampleRequest, Transitions
from proto.transport import close_session, open_session
from replay.server import ReplayServer

RUN = "costs"


@pytest.fixture
def server(tmp_path):
    cfg = RunConfig(run=RUN, learners=2, env="Hopper-v5", capacity=100_000, run_dir=str(tmp_path),
                    endpoint=f"tcp/127.0.0.1:{free_port()}", peer_timeout=86400)
    session = open_session(cfg, hub=True)
    srv = ReplayServer(cfg, session)
    yield srv
    srv.close()
    close_session(session)


def _sample(payload: bytes, learner: int = 0) -> SimpleNamespace:
    return SimpleNamespace(key_expr=Keys(RUN).transitions(learner), payload=SimpleNamespace(to_bytes=lambda: payload))


class Query:
    """What the server's worker uses of a zenoh.Query."""

    key_expr = Keys(RUN).replay_sample

    def __init__(self, request: bytes):
        self.payload = SimpleNamespace(to_bytes=lambda: request)
        self.out: bytes | bytearray = b""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def reply(self, key, payload):
        self.out = payload

    def reply_err(self, payload):
        raise AssertionError(payload)


def _group(srv: ReplayServer, n: int, t: int, incarnation: str) -> bytes:
    rows = np.random.default_rng(t).standard_normal((n, srv.buffer.width), dtype=np.float32)
    rows[:, -1] = 0.0
    return Transitions(learner=0, t=t, rows=rows, truncated=np.zeros(n, bool), incarnation=incarnation).encode()


def _counted(fn) -> tuple[int, int, int]:
    """(Python lines run, calls made, peak bytes allocated) while fn() runs."""
    lines = calls = 0

    def trace(frame, event, arg):
        nonlocal lines
        if event == "line":
            lines += 1
        return trace

    def profile(frame, event, arg):
        nonlocal calls
        if event in ("call", "c_call"):
            calls += 1

    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    sys.settrace(trace)
    sys.setprofile(profile)
    try:
        fn()
    finally:
        sys.setprofile(None)
        sys.settrace(None)
        peak = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
    return lines, calls, peak


def test_an_insert_of_many_rows_costs_what_one_row_does_but_its_bytes(server):
    srv = server
    srv._handle(("t", _sample(_group(srv, 3, 1, "warm"))))  # first use: the decoder's checks made once
    one, many = _group(srv, 1, 10, "a"), _group(srv, 256, 20, "b")
    c1 = _counted(lambda: srv._handle(("t", _sample(one))))
    c256 = _counted(lambda: srv._handle(("t", _sample(many))))
    assert srv.buffer.inserts == 3 + 1 + 256 and srv.rejects.counts == {}
    assert c256[:2] == c1[:2], (f"per-row work in the insert path: (lines, calls) {c1[:2]}"
                                f" for 1 row, {c256[:2]} for 256")
    rows_bytes = 256 * srv.buffer.width * 4
    # msgpack's copy of the rows is the one allowed: the ring and the log take them from it.
    assert c256[2] < rows_bytes + 16_384, f"{c256[2]} bytes allocated for {rows_bytes} bytes of rows"
    assert srv.buffer.rows[4:260].tobytes() == Transitions.decode(many).rows.tobytes()


def test_a_reply_of_many_rows_costs_what_one_row_does_but_its_bytes(server):
    srv = server
    srv.buffer.add_rows(np.random.default_rng(0).standard_normal((5000, srv.buffer.width), dtype=np.float32))
    requests = {b: SampleRequest(learner=0, batches=1, batch_size=b).encode() for b in (1, 512)}
    for b in requests:  # first use: the request decoded and the reply's head made once per shape
        srv._handle(("q", Query(requests[b])))
    got = {}
    for b, req in requests.items():
        srv.buffer._pool_at = 0  # the bulk draw of uniforms refills at the same moment for both
        q = Query(req)
        got[b] = _counted(lambda q=q: srv._handle(("q", q)))
        reply = SampleReply.decode(bytes(q.out))
        assert reply.rows.shape == (1, b, srv.buffer.width) and reply.size == 5000
    assert got[512][:2] == got[1][:2], (f"per-row work in the sample path: {got[1][:2]}"
                                        f" for 1 row, {got[512][:2]} for 512")
    reply_bytes = 512 * srv.buffer.width * 4
    # The reply's buffer, and 16 bytes a row of drawn indices: no copy of the rows besides the gather.
    assert got[512][2] < reply_bytes + 16 * 512 + 16_384, f"{got[512][2]} bytes allocated, {reply_bytes} replied"
