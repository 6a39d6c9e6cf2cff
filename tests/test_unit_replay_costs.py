"""The replay server's insert and sample paths do no work per row in Python and make no copy they should
not: handling a message of many rows runs exactly the Python lines and the calls one of a single row
does, and allocates at most the bytes the message itself must hold (counted, not timed). A drain of many
messages checks, inserts and logs them together, and still rejects a bad one alone. A log that cannot be
written stops the server without a traceback, and nothing it called durable is lost."""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import free_port

from proto import Keys, RunConfig, SampleReply, SampleRequest, Transitions
from proto.runtime import EXIT_FAILED
from proto.transport import close_session, open_session
from replay.journal import folder_of as journal_folder
from replay.journal import read as read_log
from replay.server import Inbox, ReplayServer

RUN = "costs"


@contextlib.contextmanager
def _serving(run_dir, resume: bool = False):
    cfg = RunConfig(run=RUN, learners=2, env="Hopper-v5", capacity=100_000, run_dir=str(run_dir),
                    endpoint=f"tcp/127.0.0.1:{free_port()}", peer_timeout=86400, resume=resume)
    session = open_session(cfg, hub=True)
    srv = ReplayServer(cfg, session)
    try:
        yield srv
    finally:
        srv.close()
        close_session(session)


@pytest.fixture
def server(tmp_path):
    with _serving(tmp_path) as srv:
        yield srv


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


def _rows(srv: ReplayServer, n: int, t: int) -> np.ndarray:
    rows = np.random.default_rng(t).standard_normal((n, srv.buffer.width), dtype=np.float32)
    rows[:, -1] = 0.0
    return rows


def _group(srv: ReplayServer, n: int, t: int, incarnation: str, learner: int = 0,
           rows: np.ndarray | None = None) -> bytes:
    rows = _rows(srv, n, t) if rows is None else rows
    return Transitions(learner=learner, t=t, rows=rows, truncated=np.zeros(len(rows), bool),
                       incarnation=incarnation).encode()


def _handled(srv: ReplayServer, kind: str, obj) -> None:
    """One message through the worker's path: into the inbox as a Zenoh callback puts it, then a drain."""
    srv.inbox.put((kind, obj))
    srv._drain()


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
    _handled(srv, "t", _sample(_group(srv, 3, 1, "warm")))  # first use: the decoder's checks made once
    one, many = _group(srv, 1, 10, "a"), _group(srv, 256, 20, "b")
    c1 = _counted(lambda: _handled(srv, "t", _sample(one)))
    c256 = _counted(lambda: _handled(srv, "t", _sample(many)))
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
        _handled(srv, "q", Query(requests[b]))
    got = {}
    for b, req in requests.items():
        srv.buffer._pool_at = 0  # the bulk draw of uniforms refills at the same moment for both
        q = Query(req)
        got[b] = _counted(lambda q=q: _handled(srv, "q", q))
        reply = SampleReply.decode(bytes(q.out))
        assert reply.rows.shape == (1, b, srv.buffer.width) and reply.size == 5000
    assert got[512][:2] == got[1][:2], (f"per-row work in the sample path: {got[1][:2]}"
                                        f" for 1 row, {got[512][:2]} for 512")
    reply_bytes = 512 * srv.buffer.width * 4
    # The gathered rows, the reply's buffer (made once at its size) and 16 bytes a row of drawn indices:
    # no copy of the rows besides the gather and the encoding.
    assert got[512][2] < 2 * reply_bytes + 16 * 512 + 16_384, f"{got[512][2]} bytes allocated, {reply_bytes} replied"


def test_a_drain_inserts_its_groups_in_order_and_rejects_a_bad_one_alone(server):
    """Six messages in one drain: two learners' groups, one group sent again in part, one with a NaN and
    one whose terminated column holds a 2. D and the log take the good steps once each, in arrival order;
    the two bad groups are rejected with the reason a message decoded alone gets."""
    srv = server
    a0, a1, b0 = _rows(srv, 4, 0), _rows(srv, 3, 4), _rows(srv, 5, 100)
    nan, two = _rows(srv, 2, 7), _rows(srv, 2, 9)
    nan[1, 3] = np.nan
    two[0, -1] = 2.0
    for payload, learner in ((_group(srv, 4, 0, "a", rows=a0), 0), (_group(srv, 5, 0, "b", 1, rows=b0), 1),
                             (_group(srv, 2, 7, "a", rows=nan), 0),
                             # steps 2..6 of learner 0: 2 and 3 it has, 4, 5, 6 are new
                             (_group(srv, 5, 2, "a", rows=np.concatenate([a0[2:], a1])), 0),
                             (_group(srv, 2, 9, "b", 1, rows=two), 1)):
        srv.inbox.put(("t", _sample(payload, learner)))
    assert len(srv.inbox) == 5
    srv._drain()
    assert len(srv.inbox) == 0
    assert srv.rejects.counts == {"transitions": 2}
    assert srv.buffer.inserts == 4 + 5 + 3 and srv.d.duplicates == 2
    assert srv.d.last == {0: ("a", 6), 1: ("b", 4)}
    want = np.concatenate([a0, b0, a1])
    assert srv.buffer.rows[:12].tobytes() == want.tobytes()
    srv.d.journal.sync()
    rec = read_log(journal_folder(srv.cfg), srv.buffer.width)
    assert rec.rows.tobytes() == want.tobytes()
    assert rec.learners.tolist() == [0] * 4 + [1] * 5 + [0] * 3
    assert rec.ts.tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 4, 4, 5, 6]


def test_durable_names_only_the_incarnation_the_status_names(server):
    """A learner's new incarnation (started from t = 0, its predecessor had reached t = 299) sends its
    first steps; until the log's next sync none of them is on disk. The status must not call them
    durable on the strength of the predecessor's t: the learner would drop them, and a crash of the
    server before the sync would lose them (the chaos test's "D lost 32")."""
    srv = server
    srv.inbox.put(("t", _sample(_group(srv, 64, 236, "old"), 0)))
    srv._drain()
    srv.d.sync(float("inf"))
    assert srv.status().durable == {"0": 299} and srv.status().incarnations == {"0": "old"}
    srv.inbox.put(("t", _sample(_group(srv, 32, 1, "new"), 0)))
    srv._drain()
    st = srv.status()
    assert st.incarnations == {"0": "new"} and st.received == {"0": 32}
    assert st.durable == {}  # nothing of "new" is on disk yet
    srv.d.sync(float("inf"))
    assert srv.status().durable == {"0": 32}


def test_a_full_disk_stops_the_server_and_loses_nothing_it_called_durable(small_disk, caplog):
    """A run folder on a 256 KiB filesystem. Ten groups go in and are synced: durable. Then groups until
    the disk is full: the server's next sync fails, and serve() returns EXIT_FAILED with one error and no
    traceback, durable unmoved. A server restarted on the folder holds at least what was durable, the
    first steps sent, bit for bit."""
    sent = []
    with _serving(small_disk) as srv:
        for k in range(10):
            sent.append(_rows(srv, 64, 64 * k))
            _handled(srv, "t", _sample(_group(srv, 64, 64 * k, "a", rows=sent[-1])))
        srv.d.sync(float("inf"))
        assert srv.status().durable == {"0": 639}
        for k in range(10, 100):  # 90 more groups of 6948 bytes a record: past the 256 KiB
            sent.append(_rows(srv, 64, 64 * k))
            srv.inbox.put(("t", _sample(_group(srv, 64, 64 * k, "a", rows=sent[-1]))))
        with caplog.at_level(logging.INFO, logger="replay"):
            code = srv.serve(threading.Event())  # drains, then its sync a second on fails
        assert code == EXIT_FAILED and srv.buffer.inserts == 6400
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and "No space left on device" in errors[0].getMessage()
        assert "stopping" in errors[0].getMessage() and errors[0].exc_info is None
        assert srv.status().durable == {"0": 639} and srv.status().received == {"0": 6399}
    with _serving(small_disk, resume=True) as back:
        n = back.buffer.inserts
        assert 640 <= n < 6400 and n % 64 == 0 and back.status().received == {"0": n - 1}
        assert back.buffer.rows[:n].tobytes() == np.concatenate(sent)[:n].tobytes()


def test_a_query_sees_every_transition_that_arrived_before_it(server):
    """Groups, a query, then more groups in one drain: the reply is drawn from D with the first groups in,
    and none of the later ones."""
    srv = server
    srv.inbox.put(("t", _sample(_group(srv, 7, 0, "a"))))
    q = Query(SampleRequest(learner=0, batches=1, batch_size=16).encode())
    srv.inbox.put(("q", q))
    srv.inbox.put(("t", _sample(_group(srv, 9, 7, "a"))))
    srv._drain()
    assert SampleReply.decode(bytes(q.out)).size == 7 and srv.buffer.size == 16


def test_a_full_inbox_holds_its_callbacks_until_the_worker_takes():
    """Back-pressure: at its limit a put waits (so Zenoh holds back delivery) until a take makes room."""
    box = Inbox(limit=2)
    box.put(("t", 0))
    box.put(("t", 1))
    done = threading.Event()

    def third():
        box.put(("t", 2))
        done.set()

    th = threading.Thread(target=third, daemon=True)
    th.start()
    assert not done.wait(0.2), "a put into a full inbox went through"
    assert box.take(1, 0.0) == [("t", 0)]
    assert done.wait(10.0), "a put stayed blocked after a take made room"
    assert box.take(10, 0.0) == [("t", 1), ("t", 2)]


def test_an_empty_inbox_wakes_its_worker_at_the_first_put():
    box = Inbox(limit=8)
    got: list = []
    th = threading.Thread(target=lambda: got.extend(box.take(8, 60.0)), daemon=True)
    th.start()
    box.put(("q", 1))
    th.join(10.0)  # the take returns at the put, long before its 60 s
    assert not th.is_alive() and got == [("q", 1)]


def test_the_cost_table_says_which_target_each_row_meets_and_by_how_much_it_misses():
    from bench.cost import verdicts

    rows = [{"kind": "insert", "code": "after", "group": 16, "cpu_us_per_message": 35.0, "transitions_per_s": 4.11e5},
            {"kind": "insert", "code": "after", "group": 0, "cpu_us_per_message": 144.5, "transitions_per_s": 6.7e3},
            {"kind": "sample", "code": "after", "group": 1, "cpu_us_per_message": 360.0},
            {"kind": "sample", "code": "before", "group": 1, "cpu_us_per_message": 510.0}]
    bare = {("insert", 16): 5.0, ("insert", 0): 3.5, ("sample", 1): 240.0}
    assert verdicts(rows, bare).splitlines() == [
        "", "Against the targets:",
        "- an insert message of 16 transitions: 7.00x the bare endpoint's, target at most 2x: **missed**, by 3.5x",
        "- a request of 1 mini-batch of 100: 1.50x the bare endpoint's, target at most 1.5x: met",
        "- inserts from one client: 411,000 transitions/s at most, target at least 50,000: met"]
