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
    """In a learner's child process: SIGINT is ignored, SIGTERM is the default again (a forked child
    inherits the learner's handler, which would only set the learner's stop flag in the child), the
    kernel kills it when the learner dies (even by SIGKILL; Linux), its copies of the learner's ends of
    the pipes are closed, and `name` is its name in ps and top: /proc/PID/comm, and its command line
    ("ipe-env of pid 1234"), which a forked child would otherwise share with its learner (a
    `pkill -f "learner --id 1"` must find the learner alone).

    A Ctrl-C in a terminal (or the grid runner's SIGINT to a run's process group) reaches every process
    of the group at once. Were the child to die of it, the learner's next time step would fail on the
    dead pipe and the learner would exit without the checkpoint a signal promises; the learner ends its
    children itself (stop_child) once it has stopped."""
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
