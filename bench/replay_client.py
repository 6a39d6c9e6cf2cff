"""A light client of the replay server for the benchmark (bench/replay.py): one process, one Zenoh session.

It imports no torch and no gymnasium, so that 32 of them fit on a small machine next to the server.
The benchmark drives it through stdin/stdout, one JSON object per line:

- on start it connects, gets ready (``--role sample``: one successful sample request; ``--role
  insert``: its publishers match the server's subscriber) and prints ``{"ready": true}``;
- ``{"cmd": "sample", "batch_size": B, "mode": "paced"|"saturating", "rate": r, "start": T,
  "warmup": w, "duration": d}``: from wall-clock time T for w + d seconds, send SampleRequests (one
  mini-batch each, or ``"batches": k``; one in flight) and print ``{"latencies_ms": [...], "requests": n, "errors": e,
  "first_error": why}`` for the requests sent in the last d seconds (the first w warm caches up);
- ``{"cmd": "insert", "count": n}``: publish n Transitions as fast as possible and print
  ``{"sent": n, "t_first": wall-clock time of the first put, "t_last": ...}`` (``--group G``: in
  groups of G, a learner's Transitions messages; n transitions in all);
- ``{"cmd": "quit"}`` or the end of stdin (the benchmark is gone): close the session and exit.

``--role floor`` is no client but the baseline the sampling figures are compared with: a Zenoh router
on the endpoint, configured like the replay server, whose worker thread answers every SampleRequest
with the same pre-encoded SampleReply of the requested shape (no buffer, no sampling, no encoding).
What the clients measure against it is what Zenoh and the machine cost, whatever the server does.
``--role bare-sub`` is the same for inserts: a subscriber on the transitions' keys whose callback only
counts what arrives (``{"cmd": "count"}`` prints ``{"count": n}``).

A request's latency runs from the query to the reply's bytes in hand; decoding (with the full
validation a learner does) follows and is not part of it.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import zenoh

from proto import Keys, SampleReply, SampleRequest, Transitions
from proto.messages import DecodeError
from proto.transport import BLOCK, close_session, open_session

QUERY_TIMEOUT_S = 10.0  # as a learner's sampler
READY_TIMEOUT_S = 60.0  # 32 clients starting at once on 2 cores take a while


def emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def request(session: zenoh.Session, key: str, payload: bytes) -> tuple[float, bytes | str]:
    """One sample query the way a learner's sampler sends it (default target and consolidation):
    (seconds until the reply's bytes were in hand, the bytes or why there are none)."""
    t0 = time.perf_counter()
    data: bytes | str = "no reply"
    for reply in session.get(key, payload=payload, timeout=QUERY_TIMEOUT_S):
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
        elif reply.err is not None:
            data = f"error reply {reply.err.payload.to_bytes()[:100]!r}"
        break
    return time.perf_counter() - t0, data


def check_reply(data: bytes | str, batch_size: int, batches: int = 1) -> str:
    """'' for a valid SampleReply of `batches` mini-batches of `batch_size`, else what is wrong with it."""
    if isinstance(data, str):
        return data
    try:
        msg = SampleReply.decode(data)
    except DecodeError as exc:
        return str(exc)
    return "" if msg.rows.shape[:2] == (batches, batch_size) else f"reply of shape {msg.rows.shape[:2]}"


def sample_window(session: zenoh.Session, key: str, learner: int, cmd: dict) -> dict:
    b = int(cmd["batch_size"])
    k = int(cmd.get("batches", 1))
    payload = SampleRequest(learner=learner, batches=k, batch_size=b).encode()
    paced = cmd["mode"] == "paced"
    period = 1.0 / float(cmd["rate"]) if paced else 0.0
    # The window is given in wall-clock time (shared by all clients); run it on the fine clock.
    first = time.perf_counter() + (float(cmd["start"]) - time.time())
    start = first + float(cmd.get("warmup", 0.0))  # the measured window
    end = start + float(cmd["duration"])
    # Paced clients start at a random phase of their period, as independent learners would.
    nxt = first + (np.random.default_rng().uniform(0.0, period) if paced else 0.0)
    lat: list[float] = []
    errors = 0
    first_error = ""
    while True:
        now = time.perf_counter()
        if now < nxt:
            time.sleep(nxt - now)  # pacing to the schedule, not synchronisation
            now = time.perf_counter()
        if now >= end:
            break
        dt, data = request(session, key, payload)
        if now < start:
            pass  # warm-up
        elif why := check_reply(data, b, k):
            errors += 1
            first_error = first_error or why
        else:
            lat.append(dt * 1e3)
        # Paced: the next request is due one period after this one was; a late reply delays the
        # schedule instead of causing a burst of catch-up requests.
        nxt = max(nxt + period, time.perf_counter()) if paced else 0.0
    return {"latencies_ms": [round(x, 4) for x in lat], "requests": len(lat) + errors, "errors": errors,
            "first_error": first_error}


def sampler(session: zenoh.Session, keys: Keys, learner: int) -> None:
    payload = SampleRequest(learner=learner, batches=1, batch_size=1).encode()
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        _, data = request(session, keys.replay_sample, payload)
        if not check_reply(data, 1):
            break
        if time.monotonic() > deadline:
            raise SystemExit("no sample reply from the replay server")
        time.sleep(0.05)  # retry pacing while the server comes up or the buffer is empty
    emit({"ready": True})
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            return
        emit(sample_window(session, keys.replay_sample, learner, cmd))


def payload_pool(learners: int, obs_dim: int, act_dim: int, per_learner: int = 64, group: int = 0) -> list[list[bytes]]:
    """Distinct, pre-encoded Transitions per learner (`group` > 0: Transitions messages of that many): the
    client then measures the server, not its own encoder (a learner encodes one transition per
    environment step, far below these rates). Each has an incarnation of its own, so the server never
    takes a pooled one sent again for a duplicate."""
    rng = np.random.default_rng(0)
    width = 2 * obs_dim + act_dim + 2
    pool = []
    group = max(group, 1)  # a message of one transition is a group of one
    for i in range(learners):
        msgs = []
        for t in range(per_learner):
            rows = rng.standard_normal((group, width), dtype=np.float32)
            rows[:, -1] = (np.arange(group) % 50 == 49)
            msgs.append(Transitions(learner=i, t=t * group + 1, rows=rows, truncated=np.zeros(group, bool),
                                    incarnation=f"bench-{t}").encode())
        pool.append(msgs)
    return pool


def _matching(status: Any) -> bool:
    # A MatchingStatus at run time (the type stubs say bool).
    return bool(getattr(status, "matching", status))


def _set_when_matching(ev: threading.Event) -> Callable[[Any], None]:
    def on_status(status: Any) -> None:
        if _matching(status):
            ev.set()
    return on_status


def inserter(session: zenoh.Session, keys: Keys, learners: int, obs_dim: int, act_dim: int, group: int = 0) -> None:
    pubs = [session.declare_publisher(keys.transitions(i), congestion_control=BLOCK) for i in range(learners)]
    # Puts sent before the route to the server's subscriber exists are lost (Zenoh drops them): wait
    # until every publisher matches it.
    matched = [threading.Event() for _ in pubs]
    listeners = []
    for pub, ev in zip(pubs, matched, strict=True):
        listeners.append(pub.declare_matching_listener(_set_when_matching(ev)))
        if _matching(pub.matching_status):
            ev.set()
    deadline = time.monotonic() + READY_TIMEOUT_S
    for ev in matched:
        if not ev.wait(max(0.0, deadline - time.monotonic())):
            raise SystemExit("the replay server's transition subscriber never matched")
    for li in listeners:
        li.undeclare()
    pool = payload_pool(learners, obs_dim, act_dim, group=group)
    emit({"ready": True})
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            return
        n = int(cmd["count"]) // max(group, 1)  # messages
        per = len(pool[0])
        t_first = time.time()
        for k in range(n):
            i = k % learners
            pubs[i].put(pool[i][(k // learners) % per])
        emit({"sent": n * max(group, 1), "t_first": t_first, "t_last": time.time()})


def floor_server(session: zenoh.Session, keys: Keys, obs_dim: int, act_dim: int) -> None:
    # The replay server's structure: the callback only enqueues, one worker thread replies.
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    replies: dict[bytes, bytes] = {}
    rng = np.random.default_rng(0)

    def reply_for(raw: bytes) -> bytes:
        if raw not in replies:
            req = SampleRequest.decode(raw)
            k, b = req.batches, req.batch_size
            rows = rng.standard_normal((k, b, 2 * obs_dim + act_dim + 2), dtype=np.float32)
            rows[..., -1] = 0.0
            replies[raw] = SampleReply(size=b, obs_dim=obs_dim, rows=rows).encode()
        return replies[raw]

    def work() -> None:
        while True:
            query = inbox.get()
            if query is None:
                return
            with query:
                payload = query.payload
                try:
                    query.reply(keys.replay_sample, reply_for(payload.to_bytes() if payload is not None else b""))
                except DecodeError:
                    query.reply_err(b"malformed sample request")

    queryable = session.declare_queryable(keys.replay_sample, inbox.put)
    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    emit({"ready": True})
    for line in sys.stdin:
        if json.loads(line)["cmd"] == "quit":
            break
    queryable.undeclare()
    inbox.put(None)
    worker.join(5.0)


def bare_subscriber(session: zenoh.Session, keys: Keys) -> None:
    """The floor for inserts: the transitions' subscriber with a callback that only counts."""
    count = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        count[0] += 1

    sub = session.declare_subscriber(keys.transitions("*"), on_sample)
    emit({"ready": True})
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "quit":
            break
        emit({"count": count[0]})
    sub.undeclare()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("sample", "insert", "floor", "bare-sub"), required=True)
    ap.add_argument("--endpoint", required=True, help="the replay server's Zenoh endpoint (floor: to listen on)")
    ap.add_argument("--run", required=True)
    ap.add_argument("--id", type=int, default=0, help="learner id put in the sample requests")
    ap.add_argument("--learners", type=int, default=1, help="insert: publish on transitions/0..L-1")
    ap.add_argument("--obs-dim", type=int, default=11, help="insert, floor: the transitions' shapes")
    ap.add_argument("--act-dim", type=int, default=3)
    ap.add_argument("--group", type=int, default=0, help="insert: Transitions messages of this many (0: of one)")
    a = ap.parse_args()
    cfg = SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=a.endpoint)
    hub = a.role in ("floor", "bare-sub")
    session = open_session(cfg, hub=hub, wait_s=0.0 if hub else READY_TIMEOUT_S)
    try:
        keys = Keys(a.run)
        if a.role == "sample":
            sampler(session, keys, a.id)
        elif a.role == "insert":
            inserter(session, keys, a.learners, a.obs_dim, a.act_dim, a.group)
        elif a.role == "bare-sub":
            bare_subscriber(session, keys)
        else:
            floor_server(session, keys, a.obs_dim, a.act_dim)
    finally:
        close_session(session)


if __name__ == "__main__":
    main()
