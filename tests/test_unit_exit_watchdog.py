"""proto.runtime.ExitWatchdog: a role whose main thread is stuck in native code (as in a wedged Zenoh call)
still ends on SIGTERM, with every thread's stack in its log, and the disk work of its stop is never cut."""

from __future__ import annotations

import signal
import subprocess
import sys

from conftest import ROOT

from proto.runtime import EXIT_INTERRUPTED
from proto.waiting import until

# A main thread that blocks in C on a mutex it already holds: a signal never brings it back to Python,
# so the interpreter's own handler (stop_event's) never runs there.
PRELUDE = """
import ctypes, sys, threading, time
from proto.runtime import ExitWatchdog, setup_logging, stop_event
log = setup_logging("stuck")
stop = stop_event()
watchdog = ExitWatchdog(stop, log, grace=0.5)
libc = ctypes.CDLL(None)
mutex = ctypes.create_string_buffer(64)  # zeroed: PTHREAD_MUTEX_INITIALIZER, a normal (non-recursive) mutex

def stuck_here():
    libc.pthread_mutex_lock(mutex)
    libc.pthread_mutex_lock(mutex)  # never returns
"""

STUCK_BEFORE_THE_SIGNAL = PRELUDE + """
print("stuck", flush=True)
stuck_here()
"""

STUCK_AFTER_ITS_DISK_WORK = PRELUDE + """
print("stuck", flush=True)
stop.wait()
with watchdog.paused():  # a final snapshot that takes four graces
    time.sleep(2.0)
    print("snapshot written", flush=True)
stuck_here()
"""


def _stop(script: str, tmp_path) -> tuple[int, str]:
    log = tmp_path / "role.log"
    with open(log, "w") as out:
        p = subprocess.Popen([sys.executable, "-c", script], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        assert until(lambda: "stuck" in log.read_text(), 60.0), log.read_text()
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, log.read_text()


def test_a_main_thread_stuck_in_native_code_ends_on_sigterm_with_its_stacks(tmp_path):
    code, text = _stop(STUCK_BEFORE_THE_SIGNAL, tmp_path)
    assert code == EXIT_INTERRUPTED, text
    assert "still running 0.5 s after the signal" in text and "leaving with code 130" in text, text
    assert "most recent call first" in text and "in stuck_here" in text, text


def test_the_disk_work_of_a_stop_is_never_cut(tmp_path):
    code, text = _stop(STUCK_AFTER_ITS_DISK_WORK, tmp_path)
    assert code == EXIT_INTERRUPTED, text
    assert "snapshot written" in text, text  # the pause outlasted the grace four times over
    assert text.index("snapshot written") < text.index("still running"), text
    assert "in stuck_here" in text, text
