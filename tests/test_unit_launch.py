"""deploy/launch.py's stop: a process that does not end on SIGTERM is killed, and before that it writes
every thread's stack into its log, so a hang at a stop says where it was."""

from __future__ import annotations

import subprocess
import sys

from deploy import launch
from proto import RunConfig
from proto.waiting import until

HUNG = """
import signal, threading
from proto.runtime import setup_logging
setup_logging("hung")
signal.signal(signal.SIGTERM, lambda *a: None)  # as a main thread stuck in native code: TERM does nothing

def stuck_here(lock):
    print("stuck", flush=True)
    lock.acquire()  # never released

lock = threading.Lock()
lock.acquire()
stuck_here(lock)
"""


def test_a_process_that_ignores_sigterm_leaves_its_stacks_in_its_log_and_is_killed(tmp_path):
    cfg = RunConfig(run="hung", run_dir=str(tmp_path))
    cfg.run_path().mkdir(parents=True)
    log = cfg.run_path() / "learner0.log"  # the role's log, where launch.py waits for the stacks
    with open(log, "w") as out:
        p = subprocess.Popen([sys.executable, "-c", HUNG], stdout=out, stderr=subprocess.STDOUT,
                             cwd=launch.ROOT)
    assert until(lambda: "stuck" in log.read_text(), 60.0), log.read_text()
    run = launch.Run(cfg, [])
    run.roles.append(launch.Role("learner0", "learner", proc=p))
    run.stop(grace=0.5)
    assert p.returncode == -9  # killed: it did not end on TERM, nor on the stacks' signal
    text = log.read_text()
    assert "most recent call first" in text and 'in stuck_here' in text, text
