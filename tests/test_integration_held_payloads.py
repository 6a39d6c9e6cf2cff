"""A payload a process has received but not yet copied stays what was sent, however long the process is
stopped meanwhile (a starved host, SIGSTOP): with the sessions proto.transport opens, Zenoh copies
payloads between processes instead of lending them from a shared-memory pool that the sender reclaims
from a receiver it has not heard from for a few seconds (bench/NOTES.md §19). With that pool on, this
test read another message's bytes in 337 and 266 of the 400 held replies, in 2 of 3 tries."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from types import SimpleNamespace

import pytest
from conftest import PY, ROOT

from proto.transport import close_session, open_session

pytestmark = pytest.mark.slow

SIZE = 17_680  # a sample reply of Hopper's 4 mini-batches of 100
HELD = 400  # 7 MB held: enough that a pool of 16 MB reuses what it reclaims
FROZEN_S = 10.0

COMMON = f"""
import sys
from types import SimpleNamespace
from proto.transport import open_session
PAT = bytes((i * 7 + 1) % 251 + 1 for i in range({SIZE}))  # no zero byte
cfg = SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=sys.argv[1])
"""

SERVER = COMMON + """
session = open_session(cfg, hub=True, role="replay")
q = session.declare_queryable("held/q", lambda query: query.reply("held/q", PAT))
print("up", flush=True)
sys.stdin.readline()
"""

HOLDER = COMMON + f"""
import threading
held, lock, full = [], threading.Lock(), threading.Event()

def keep(reply):
    if reply.ok is not None:
        with lock:
            held.append(reply.ok)  # the sample itself: its payload is not copied out of Zenoh
            if len(held) == {HELD}:
                full.set()

session = open_session(cfg, wait_s=30, role="learner")
for _ in range({HELD}):
    session.get("held/q", keep, timeout=60.0)
assert full.wait(60), len(held)
print("holding", flush=True)
sys.stdin.readline()  # stopped (SIGSTOP) before this returns, let go after
print("result", sum(s.payload.to_bytes() != PAT for s in held), len(held), flush=True)
"""


def _start(script: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", script, endpoint], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _line(p: subprocess.Popen, prefix: str) -> str:
    assert p.stdout is not None
    for line in p.stdout:
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no {prefix!r} line; exit {p.wait()}")


def test_replies_held_by_a_stopped_process_are_what_was_sent(endpoint, procs):
    server = _start(SERVER, endpoint)
    procs.append(server)
    _line(server, "up")
    holder = _start(HOLDER, endpoint)
    procs.append(holder)
    _line(holder, "holding")
    # While the holder is stopped, another process keeps the server's sending busy, as the other
    # learners of a run do.
    busy = open_session(SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint),
                        wait_s=30, role="watch")
    os.kill(holder.pid, signal.SIGSTOP)
    try:
        replies = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < FROZEN_S:
            for h in [busy.get("held/q", timeout=10.0) for _ in range(50)]:
                replies += sum(1 for r in h if r.ok is not None)
    finally:
        os.kill(holder.pid, signal.SIGCONT)
        close_session(busy)
    assert replies > 1000, replies  # the server's sending was busy meanwhile
    assert holder.stdin is not None
    holder.stdin.write("\n")
    holder.stdin.flush()
    _, bad, total = _line(holder, "result").split()
    assert (int(bad), int(total)) == (0, HELD)
