"""What a learner's child processes (evaluation, env) share: how they start, dying with the learner,
stopping.

A learner forks its children before it starts any thread or opens its Zenoh session
(learner/__main__.py; `start_method="fork"`). They then share the torch, gymnasium and MuJoCo the
learner has loaded instead of importing them again: on Hopper-v5 a spawned child took 2.8 s to
start and held 160 MB of memory of its own, a forked one 0.2 s and 8 MB. A fork copies only the
calling thread, so it is safe only while no other thread could hold a lock it copies. Anywhere
else (a unit test, a process with a session open) a child starts with "spawn": a fresh interpreter
with nothing of its parent's state.
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.connection import Connection
from typing import Any

# This process's ends of its children's pipes. A forked child inherits them all, its own included;
# it closes them (child_setup), so that each pipe's end-of-file still means that the learner is gone.
_parent_ends: list[Connection] = []


def start_child(target, args: tuple, name: str, start_method: str = "spawn"):
    """Start `target(conn, *args)` in a daemon child process; (the process, this end of its pipe)."""
    ctx: Any = mp.get_context(start_method)  # "fork" or "spawn"
    conn, child = ctx.Pipe()
    _parent_ends.append(conn)  # before the fork: the child closes its copy of this end too
    proc = ctx.Process(target=target, args=(child, *args), daemon=True, name=name)
    proc.start()
    child.close()
    return proc, conn


def child_setup(name: str) -> None:
    """In a learner's child process: SIGINT ignored (a Ctrl-C reaches the whole group, and the learner
    must checkpoint before its children go: it ends them itself), SIGTERM the default again, killed by
    the kernel when the learner dies, the learner's pipe ends closed, and `name` in ps and top, so that
    `pkill -f "learner --id 1"` finds the learner alone."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    for end in _parent_ends:
        end.close()
    _parent_ends.clear()
    import os

    import setproctitle

    setproctitle.setproctitle(f"{name} of pid {os.getppid()}")
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        libc.prctl(15, ctypes.c_char_p(name.encode()[:15]))  # PR_SET_NAME
    except (OSError, AttributeError):
        pass  # elsewhere the pipe's EOF ends the process after its current job


def stop_child(proc, conn: Connection, timeout: float = 0.2) -> None:
    """Ask the child to end (None down the pipe), wait `timeout` s, kill it if it has not, close the pipe
    (a child still starting up reads its pipe only once it is up: a signal must not wait for that)."""
    try:
        conn.send(None)
    except (OSError, ValueError):
        pass
    proc.join(timeout=timeout)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=10.0)  # SIGKILL is certain; on a loaded machine the reaping can take a while
    conn.close()
    if conn in _parent_ends:
        _parent_ends.remove(conn)
