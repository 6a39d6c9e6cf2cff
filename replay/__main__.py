"""python -m replay: the replay-buffer server of a run (the run's Zenoh router by default)."""

from __future__ import annotations

from proto import RunConfig, events
from proto.runtime import (
    EXIT_INTERRUPTED,
    EXIT_TRANSPORT,
    ExitWatchdog,
    exit_now,
    fail,
    parse,
    setup_logging,
    stop_event,
)
from proto.transport import TransportError, close_session, open_session


def main(args: list[str] | None = None) -> int:
    cfg = parse(RunConfig, "IPE replay-buffer server: the shared buffer D of a run.", args)
    log = setup_logging("replay")
    events.configure(cfg.run_path(), "replay")
    stop = stop_event()
    try:
        session = open_session(cfg, hub=True, role="replay")
    except TransportError as exc:
        fail(str(exc), EXIT_TRANSPORT)
    watchdog = ExitWatchdog(stop, log)
    from replay.server import ReplayServer

    server = ReplayServer(cfg, session)
    try:
        code = server.serve(stop)
        if stop.is_set():
            with watchdog.paused():
                server.snapshots.final()  # a run stopped by a signal resumes with D as it is now (--resume)
    finally:
        server.close(watchdog.paused)
        close_session(session)
    if stop.is_set():
        log.info("stopped by signal")
        return EXIT_INTERRUPTED
    return code


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as exc:  # fail(): its message is out, its code stands
        code = exc.code if isinstance(exc.code, int) else 1
    exit_now(code)
