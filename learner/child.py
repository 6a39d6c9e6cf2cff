"""What a learner's child processes (evaluation, env) share: dying with the learner, stopping."""

from __future__ import annotations


def child_setup(name: str) -> None:
    """In a learner's child process: SIGINT is ignored, the kernel kills it when the learner dies (even
    by SIGKILL; Linux), and `name` is its name in ps/top (/proc/PID/comm).

    A Ctrl-C in a terminal (or the grid runner's SIGINT to a run's process group) reaches every process
    of the group at once. Were the child to die of it, the learner's next time step would fail on the
    dead pipe and the learner would exit without the checkpoint a signal promises; the learner ends its
    children itself (stop_child) once it has stopped."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        libc.prctl(15, ctypes.c_char_p(name.encode()[:15]))  # PR_SET_NAME
    except (OSError, AttributeError):
        pass  # elsewhere the pipe's EOF ends the process after its current job


def stop_child(proc, conn, timeout: float = 0.2) -> None:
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
